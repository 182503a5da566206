"""Parts from motion (our addition): which channel's transforms explain each pixel of a character's bind image across its
target poses, the relabelling of one character's weights that follows from it, and the event after training that keeps
the relabelled rig where it fits the character's motion better than the rig trained.

What moves together belongs together (the thesis's premise). Under channel j's transform for target t, bind pixel p lands
at `T_tj p`; where j is p's part, the target shows there what the bind image shows at p. So each pose votes, at each
pixel, for the channels whose transforms bring the target's colour back best (`votes`). Inside a region of one colour
every transform that stays inside it fits as well as the true one (the aperture problem): those pixels' votes tie and the
edges, the textures and the silhouette decide, spread over a pixel's neighbourhood (`smooth`). Relabelling every pixel by
its votes and refitting each channel's transforms to the new labels (`procedure.refine_transforms`) is an EM of motion
layers (Wang & Adelson 1994) started from the trained rig's labels (`relabel`). It compares each pixel only with where each
transform takes it: unlike the superpixels and the band's re-cut, it never assumes that colours bound the parts.

The EM can only move pixels between the channels the rig has, with their transforms: a channel that holds two parts (a
sleeve over the upper arm and the forearm) has one transform for both. `motion_splits` gives the rig's dead channels the
far halves of the channels whose split most reduces the reconstruction error, and lets the EM refit both halves and move
their boundary to where the motion changes (split-and-merge EM's split move, judged by the motion: round 28).

`after_training` runs it on one character's file (the per-character regime, where hundreds of poses vote; on a streamed
character's four targets, with Network B's transforms, the per-pixel fit alone scores part mIoU 0.28-0.40: results
round 25).
The split labels replace the rig's only where, with each labelling's transforms refitted, they explain poses they were not
made on better than the relabelled labels and the rig's own: each pixel judged in the bind image by where its own
channel's transform takes it (`motion_fit`), not by the rendered picture, whose error at overlapping joints favours the
rig's own labels over the true parts (round 30). Then Network A is taught them pixel by pixel, Network B moves each
split channel as its source, and the superpixels and the band's re-cut (which read colour) are off in that rig
(`KEPT_SETTINGS`).
"""

import time

import torch
import torch.nn.functional as F

from . import procedure, reseeding, skinning, transforms

ITERATIONS = 4  # EM rounds of `relabel` (on held-out poses the labels' part mIoU settles after 3-4)
REFINE_STEPS = 10  # Adam steps of `procedure.refine_transforms` per round (from the last round's transforms)
KERNEL = 3  # the side of the neighbourhood whose votes a pixel adds up (`smooth`)
PRIOR = 0.05  # a pixel keeps its label unless another channel wins this much more of the votes around it
TIE = 1e-3  # a channel within this squared error of a pixel's best one ties with it (`votes`)
SAMPLES = 32  # training samples (each with the file's n targets) whose poses vote
CHECK_SAMPLES = 16  # other training samples on which the labellings' fit is compared (`motion_fit`)
CHECK_STEPS = 60  # refine_transforms steps per labelling in that comparison (20 left a parts-paint rig's labels behind: round 30)
MARGIN = 0.03  # the split labels are kept where their fit's error is at least this fraction below the rig's (kept ones: 4-52 %)
TEACH_STEPS = 100  # Adam steps teaching Network A the kept labels (agreement 0.97 with labels unlike its own, 64²)
TEACH_LR = 3e-3
B_STEPS = 100  # Adam steps of Network B on the kept labels' reconstruction afterwards (`refit_network_b`; round 28)
B_LR = 1e-3
SPLIT_ROUNDS = 6  # rounds of `motion_splits` after the relabelling (each splits as many channels as are dead)
SPLIT_ITERATIONS = 2  # EM rounds of `relabel` after each round of splits
GAIN_SAMPLES = 8  # samples whose reconstruction ranks the splits (`reseeding.split_gains`) ...
GAIN_STEPS = 10  # ... with this many refinement steps
MIN_SHARE = 0.01  # a channel winning less than this share of the character's pixels is dead: a split may take it
SECONDS = 80.0  # a time budget ends training this much earlier with the event on (72-82 s in round 30, two runs at once)
CLOSING_SECONDS = 15.0  # what the splits leave for teaching Network A and refitting Network B (1.0 + 11.4 s, a mocap character)
KEPT_SETTINGS = {"a_segments": 0.0, "a_band": 0}  # what the rig kept by the event is made with


def residuals(bind: torch.Tensor, targets: torch.Tensor, tinv: torch.Tensor) -> torch.Tensor:
    """How badly each channel's transform explains each bind pixel in each target: `|bind(p) - target_t(T_tj p)|²` summed
    over the colour channels. bind `(B, C, S, S)` (B or 1: one character for all), targets `(B, n, C, S, S)`, tinv
    `(B, n, m, 2, 3)` pixel-space inverse transforms (as Network B gives them) -> `(B, n, m, S, S)`."""
    B, n, m = tinv.shape[:3]
    C, H, W = targets.shape[2:]
    theta = transforms.to_normalized(transforms.invert(tinv), H, W)  # (B, n, m, 2, 3) forward maps T, normalised
    grid = skinning.sampling_grid(theta.reshape(-1, 2, 3), H, W).view(B * n, m * H, W, 2)  # each channel's map, stacked in height
    pulled = F.grid_sample(targets.reshape(B * n, C, H, W), grid, align_corners=False)  # (B*n, C, m*H, W) target_t(T_tj p)
    pulled = pulled.view(B, n, C, m, H, W)
    return (pulled - bind[:, None, :, None]).square().sum(2)  # (B, n, m, S, S)


def votes(bind: torch.Tensor, targets: torch.Tensor, tinv: torch.Tensor, tie: float = TIE, chunk: int = 32) -> torch.Tensor:
    """One character's votes: the share of its poses in which each channel explains each pixel best (every channel within
    `tie` of the best counts). bind `(1, C, S, S)`, targets `(P, C, S, S)` its posed images, tinv `(P, m, 2, 3)` -> `(m, S, S)`
    (a pixel's shares add up to 1 or more: ties count for each channel in them)."""
    if bind.ndim != 4 or bind.shape[0] != 1:
        raise ValueError(f"bind must be one character's (1, C, S, S), got {tuple(bind.shape)}")
    if targets.ndim != 4 or tinv.ndim != 4 or len(targets) != len(tinv):
        raise ValueError(f"targets (P, C, S, S) and tinv (P, m, 2, 3) must give the same P poses, got "
                         f"{tuple(targets.shape)} and {tuple(tinv.shape)}")
    total = 0
    for k in range(0, len(targets), chunk):
        e = residuals(bind, targets[None, k:k + chunk], tinv[None, k:k + chunk])[0]  # (p, m, S, S)
        total = total + (e <= e.min(1, keepdim=True).values + tie).sum(0)
    return total.to(bind.dtype) / len(targets)  # (m, S, S)


def smooth(x: torch.Tensor, kernel: int = KERNEL) -> torch.Tensor:
    """The mean of `x (B, k, S, S)` over each pixel's `kernel`² neighbourhood (inside the image). The background's votes
    count: a pixel just outside a limb that the limb's transform keeps on background is evidence for that limb too."""
    return F.avg_pool2d(x, kernel, 1, kernel // 2, count_include_pad=False) if kernel > 1 else x


def use_kept_settings(rig) -> None:
    """Make `rig` (`model.RigModel`) the rig the event keeps: no superpixel pooling, no band re-cut (`KEPT_SETTINGS`)."""
    rig.net_a.config.segments = KEPT_SETTINGS["a_segments"]
    rig.band = KEPT_SETTINGS["a_band"]


def _inside(bind: torch.Tensor) -> torch.Tensor:
    """The character's pixels of bind images `(B, C, S, S)` -> `(B, S, S)` bool (`procedure.bind_foreground` over 0.5)."""
    return procedure.bind_foreground(bind[:, None])[:, 0] > 0.5


def relabel(bind: torch.Tensor, labels: torch.Tensor, tinv: torch.Tensor, targets: torch.Tensor, iterations: int = ITERATIONS,
            steps: int = REFINE_STEPS, composite: str = "normalized", kernel: int = KERNEL, prior: float = PRIOR,
            say=None) -> tuple:
    """The EM of motion layers on one character: with the hard weights of `labels`, refit every pose's transforms
    (`procedure.refine_transforms`, from `tinv`), then give each foreground pixel the channel with the most votes around it
    (`votes`, `smooth`) unless its own channel has within `prior` of that; `iterations` times. bind `(1, C, S, S)`,
    labels `(1, S, S)`, tinv `(N, n, m, 2, 3)`, targets
    `(N, n, C, S, S)` (N samples of the character) -> `(labels (1, S, S), tinv (N, n, m, 2, 3))`. Background pixels keep
    their labels."""
    m = tinv.shape[2]
    inside = _inside(bind)  # (1, S, S)
    for k in range(iterations):
        hard = procedure.one_hot(labels, m)  # (1, m, S, S)
        tinv = procedure.refine_transforms(bind, hard, tinv, targets, steps, composite=composite)
        with torch.no_grad():
            v = votes(bind, targets.flatten(0, 1), tinv.flatten(0, 1))[None]  # (1, m, S, S)
            labels = torch.where(inside, procedure.labels(smooth(v, kernel) + prior * hard), labels)
        if say is not None:
            say(f"  motion relabelling, round {k + 1} of {iterations}")
    return labels, tinv


def motion_splits(bind: torch.Tensor, labels: torch.Tensor, tinv: torch.Tensor, targets: torch.Tensor, m: int,
                  rounds: int = SPLIT_ROUNDS, iterations: int = SPLIT_ITERATIONS, composite: str = "normalized",
                  until: float | None = None, say=None) -> tuple:
    """Splits judged by motion: a channel that holds two parts has one transform for both, so the relabelling alone cannot
    separate them (its far part has no transform of its own to vote for). Each round gives every dead channel (winning
    < `MIN_SHARE` of the pixels) the far half of the live channel whose split gains most (`reseeding.split_gains`: the
    reconstruction error that a transform of its own for the far half takes away, with the hard weights of `labels`),
    starts its transforms as its source's, and runs `iterations` rounds of `relabel` so that both halves' transforms are
    refitted to their pixels and the boundary moves to where the motion changes. A source whose split leaves either half
    dead is not split again. bind `(1, C, S, S)`, labels `(1, S, S)`, tinv `(N, n, m, 2, 3)`, targets `(N, n, C, S, S)` ->
    `(labels, tinv, origin)`, `origin (m,)` the channel whose transforms each channel started from (itself where it was
    not split off): Network B's rows to give a split channel. until: a `time.perf_counter()` time by which the splits must
    end: a round starts only where one as long as the last still ends by then (None: no limit)."""
    inside = _inside(bind)  # (1, S, S)
    N = len(targets)
    stack = torch.cat([bind.expand(N, -1, -1, -1)[:, None], targets], 1)  # (N, n+1, C, S, S)
    fg = procedure.bind_foreground(stack[:1])  # (1, 1, S, S)
    origin, tried = torch.arange(m), set()
    shares = lambda lab: torch.bincount(lab[inside], minlength=m).to(bind.dtype) / inside.sum()  # (m,) pixels won
    share = shares(labels)
    last = 0.0  # the last round's seconds
    for k in range(rounds):
        dead = [int(j) for j in torch.argsort(share) if share[j] < MIN_SHARE]
        if not dead:
            break
        if until is not None and time.perf_counter() + last > until:
            if say is not None:
                say(f"  motion splits: out of time after {k} of {rounds} rounds")
            break
        t_round = time.perf_counter()
        b = min(GAIN_SAMPLES, N)
        hard = procedure.one_hot(labels, m, bind.dtype).expand(b, -1, -1, -1)  # (b, m, S, S)
        gains = reseeding.split_gains(procedure.ProcedureOutput(None, hard, tinv[:b]), stack[:b], GAIN_STEPS, samples=b,
                                       composite=composite)
        gains[share < 2 * MIN_SHARE] = -torch.inf
        gains[sorted(tried)] = -torch.inf
        sources = [int(j) for j in torch.argsort(gains, descending=True)[:len(dead)] if gains[j] > 0]
        if not sources:
            break
        pairs = list(zip(dead, sources))
        target, _ = reseeding.split_targets(procedure.one_hot(labels, m, bind.dtype), fg, pairs)  # (1, S, S)
        labels = torch.where(inside, target, labels)
        new, src = [d for d, _ in pairs], [s for _, s in pairs]
        tinv = tinv.clone()
        tinv[:, :, new] = tinv[:, :, src]
        origin[new] = origin[src]
        labels, tinv = relabel(bind, labels, tinv, targets, iterations, composite=composite)
        share = shares(labels)
        tried |= {s for d, s in pairs if min(share[d], share[s]) < MIN_SHARE}
        last = time.perf_counter() - t_round
        if say is not None:
            say(f"  motion splits, round {k + 1} of {rounds}: (new, source) {pairs}")
    return labels, tinv, origin


def motion_fit(bind: torch.Tensor, labels: torch.Tensor, tinv: torch.Tensor, targets: torch.Tensor, m: int,
               steps: int = CHECK_STEPS, composite: str = "normalized") -> float:
    """How well the motion of the layers `labels (1, S, S)` explains `targets (N, n, C, S, S)`: with each pose's transforms
    refitted to the labels' hard weights (`steps` of `procedure.refine_transforms` from `tinv (N, n, m, 2, 3)`), the mean
    over the character's pixels and the poses of `residuals` under each pixel's own channel, whether its channel's
    transform carries it to where the target shows its colour. Judged in the bind image, not on the rendered picture: the
    renderer's error at joints, where layers overlap, favours labels that hide it (Dataset A's true parts with their true
    transforms render its targets worse than trained rigs' own labels), while a pixel the target hides costs every
    labelling alike (round 30)."""
    t = procedure.refine_transforms(bind, procedure.one_hot(labels, m), tinv, targets, steps, composite=composite)
    with torch.no_grad():
        r = residuals(bind, targets, t)  # (N, n, m, S, S)
        own = r.gather(2, labels[None, None].expand(*r.shape[:2], 1, -1, -1))[:, :, 0]  # (N, n, S, S) each pixel's own channel's
        return float(own[:, :, _inside(bind)[0]].mean())


def teach(net_a, bind: torch.Tensor, labels: torch.Tensor, steps: int = TEACH_STEPS, lr: float = TEACH_LR) -> float:
    """Adam steps on all of Network A (an optimiser of its own) towards `labels (1, S, S)` on the foreground of
    `bind (1, C, S, S)`: cross-entropy through its softmax. Returns the share of foreground pixels whose largest weight is
    their label afterwards."""
    fg = _inside(bind)[0]  # (S, S)
    opt = torch.optim.Adam(net_a.parameters(), lr=lr)
    target = labels[0][fg]
    weight_logits = lambda: net_a.weight_logits(net_a.logits(bind)[:, :net_a.config.m], bind)  # (1, m, S, S) what the softmax reads
    with torch.enable_grad():
        for _ in range(steps):
            loss = F.cross_entropy(weight_logits()[0].permute(1, 2, 0)[fg], target)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    with torch.no_grad():
        got = procedure.labels(weight_logits())[0]
    return float((got[fg] == target).float().mean())


def refit_network_b(rig, batch_stack, first: int, steps: int = B_STEPS, lr: float = B_LR) -> float:
    """`steps` Adam steps (an optimiser of its own) on Network B alone, on training batches `first`, `first + 1`, ... of
    one character (`batch_stack(k)` -> `(B, n+1, C, S, S)`), towards the reconstruction (Eq. 3.3) with the weights the rig
    now gives held fixed: the kept labels' channels, a split one's among them, get motions fitted to their pixels.
    Returns the last batch's loss."""
    net_b = rig.net_b
    opt = torch.optim.Adam(net_b.parameters(), lr=lr)
    loss = torch.zeros(())
    stack = batch_stack(first)
    w = rig_weights(rig, stack[:1, 0])  # (1, m, S, S) the rig's weights, one character's
    with torch.enable_grad():
        for k in range(steps):
            stack = batch_stack(first + k) if k else stack
            out = skinning.render_eq32(stack[:1, 0], w, net_b(stack), check=False, composite=rig.composite)  # (B, n, C, S, S)
            loss = procedure.l2(out, stack[:, 1:])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    return float(loss.detach())


def rig_weights(rig, bind: torch.Tensor) -> torch.Tensor:
    """The weights `rig` (`model.RigModel`) gives one character's bind image `bind (1, C, S, S)` now (band included, without
    the mask head's mask), `(1, m, S, S)`, without gradients."""
    with torch.no_grad():
        w = rig.attachment_weights(bind)
    return w[0] if isinstance(w, tuple) else w


def rig_start(rig, stack: torch.Tensor) -> tuple:
    """What the motion event starts from: the weights `rig` (`model.RigModel`) gives the bind image of one character's
    samples `stack (N, n+1, C, S, S)` now (`rig_weights`), `(1, m, S, S)`, and Network B's inverse transforms of each
    sample, 32 at a time, `(N, n, m, 2, 3)`."""
    with torch.no_grad():
        return rig_weights(rig, stack[:1, 0]), torch.cat([rig.net_b(stack[i:i + 32]) for i in range(0, len(stack), 32)])


def after_training(rig, batch_stack, first: int, *, iterations: int = ITERATIONS, splits: int = SPLIT_ROUNDS,
                   b_steps: int | None = None, time_left=None, say=None) -> dict:
    """The motion event on the rig a per-character run keeps (`model.RigModel`, changed in place where the event keeps its
    labels), in `iterations` rounds of `relabel`, then `splits` rounds of `motion_splits` (0: none). `batch_stack(k)` gives
    training batch k as an input stack `(B, n+1, C, S, S)` of the one character; the event reads batches `first`,
    `first + 1`, ... until it has `SAMPLES` samples to relabel on and `CHECK_SAMPLES` more to judge on (a file with fewer
    repeats some). The split labels replace the rig's where they fit the judging samples (`motion_fit`) better than the
    relabelled ones and `MARGIN` better than the rig's own (with `splits` 0, the relabelled labels where they fit better):
    Network A is taught them, Network B's rows of each split channel become its source's, then Network B is refitted
    (`refit_network_b`, `b_steps` steps; None: `B_STEPS`). `time_left()`: the seconds the event may still take (None: no
    limit); the rounds of splits end early enough to leave time for the split's judging (as long as the rig's took) and
    for the teaching and the refit (`CLOSING_SECONDS`). Returns what to log: each labelling's fit, whether one was kept
    (`motion_kept`), the splits kept (`motion_splits`, (channel, source) pairs), how many pixels changed, the taught
    agreement, the seconds, and with `time_left` the seconds it left (`motion_time_left`)."""
    t0 = time.perf_counter()
    stacks, k = [], first
    while sum(len(s) for s in stacks) < SAMPLES + CHECK_SAMPLES:
        stacks.append(batch_stack(k))
        k += 1
    stack = torch.cat(stacks)[:SAMPLES + CHECK_SAMPLES]  # (N, n+1, C, S, S)
    bind = stack[:1, 0]
    if not torch.equal(stack[:, 0], bind.expand_as(stack[:, 0])):
        raise ValueError("the motion event relabels one character: the batches' bind images differ")
    was_training = rig.training
    rig.eval()
    w, tinv = rig_start(rig, stack)  # (1, m, S, S), (N, n, m, 2, 3)
    m = w.shape[1]
    fit_on, check = slice(0, SAMPLES), slice(SAMPLES, None)
    before = procedure.labels(w)  # (1, S, S)
    labels, t = relabel(bind, before, tinv[fit_on], stack[fit_on, 1:], iterations, composite=rig.composite, say=say)
    t_fit = time.perf_counter()
    fit_before = motion_fit(bind, before, tinv[check], stack[check, 1:], m, composite=rig.composite)
    t_fit = time.perf_counter() - t_fit  # one labelling's judging: the split's comes after the splits
    fit_after = motion_fit(bind, labels, tinv[check], stack[check, 1:], m, composite=rig.composite)
    out = {"motion_fit_before": round(fit_before, 7), "motion_fit_relabelled": round(fit_after, 7)}
    origin = torch.arange(m)
    if splits:  # from the better fitting of the two; the splits' channels start from their sources' transforms
        start = (labels, t) if fit_after < fit_before else (before, tinv[fit_on])
        until = None if time_left is None else time.perf_counter() + time_left() - t_fit - CLOSING_SECONDS
        split, _, split_origin = motion_splits(bind, *start, stack[fit_on, 1:], m, splits, composite=rig.composite, until=until,
                                               say=say)
        if (split_origin != torch.arange(m)).any():  # no split made (none dead, none gaining, or no time): nothing to judge
            fit_split = motion_fit(bind, split, tinv[check][:, :, split_origin], stack[check, 1:], m, composite=rig.composite)
            out["motion_fit_split"] = round(fit_split, 7)
            if fit_split < fit_after:
                labels, fit_after, origin = split, fit_split, split_origin
    fg = _inside(bind)[0]
    moved = (origin != torch.arange(m)).nonzero()[:, 0].tolist()  # channels split off another's transforms
    # with splits, only a split is kept: the relabelled labels alone are the EM's optimum of the very residuals the fit
    # reads, so against the rig's labels they win by construction (round 30: kept on parts paint, they lost 0.02-0.07)
    kept = fit_after < (1 - MARGIN) * fit_before and bool(moved or not splits)
    out.update({"motion_fit_after": round(fit_after, 7), "motion_changed": round(float((labels[0] != before[0])[fg].float().mean()), 4),
                "motion_kept": kept, "motion_splits": [(j, int(origin[j])) for j in moved] if kept else []})
    if kept:
        use_kept_settings(rig)
        out["motion_taught"] = round(teach(rig.net_a, bind, labels), 4)
        if moved:  # Network B moves each split channel as its source did (the transforms its split started from)
            reseeding.copy_joints(rig.net_b, None, moved, origin[moved].tolist())
        b_steps = B_STEPS if b_steps is None else b_steps
        if b_steps:
            out["motion_b_loss"] = round(refit_network_b(rig, batch_stack, k, b_steps), 7)
    if say is not None:
        say(f"  motion relabelling: fit {fit_before:.6f} -> {fit_after:.6f} on {len(stack) - SAMPLES} other samples, "
            f"{'kept' if out['motion_kept'] else 'not kept'}; {time.perf_counter() - t0:.0f} s")
    out["motion_seconds"] = round(time.perf_counter() - t0, 2)
    if time_left is not None:
        out["motion_time_left"] = round(time_left(), 2)
    rig.train(was_training)
    return out
