"""Parts from motion (our addition): the event after a per-character run that regroups the rig's weights by how the
character's pixels move across its target poses, kept where the regrouped labels fit the character's motion better than
the rig trained.

What moves together belongs together (the thesis's premise). Under channel j's transform for target t, bind pixel p lands
at `T_tj p`; where j is p's part, the target shows there what the bind image shows at p (`residuals`). A rig's channel
that holds two parts (a sleeve over the upper arm and the forearm) has one compromise transform for both, so the rig's
own transforms cannot say where its parts end. `motion_clusters` groups from the bottom up instead: each channel is cut
into fragments of a few dozen pixels by position alone (`fragments`), each fragment's motion in every pose is fitted on
its own through the renderer (so a fragment of one colour is held by the holes and overlaps its moves would make), and
the fragments are merged back into m channels by how much worse each fits under the other's motion (`fragment_costs`,
Ward's criterion over touching fragments: `agglomerate`). With the true transforms that cost tells the fragments of one
part from those of two perfectly; from a trained rig's transforms the fragments' own fits are what separate them
(results/rig_quality.md, round 34). It never assumes that colours bound the parts.

`after_training` runs it on one character's file (the per-character regime, where hundreds of poses move the character;
on a streamed character's four targets, with Network B's transforms, the per-pixel fit alone scored part mIoU 0.28-0.40:
round 25), `ROUNDS` times, each round's fragments cut anew from the last one's channels. The regrouped labels replace the
rig's only where, with each labelling's transforms refitted, they explain poses they were not made on better: each pixel
judged in the bind image by where its own channel's transform takes it (`motion_fit`), not by the rendered picture, whose
error at overlapping joints favours the rig's own labels over the true parts (round 30). Then Network A is taught them
pixel by pixel, Network B moves each new channel as the old one it came from, refitted, and the superpixels and the
band's re-cut (which read colour) are off in that rig (`KEPT_SETTINGS`).

The colour events after it (`refinement`, the stream's splits and re-cuts) run only where the bind image shows that its
colours name the rig's parts (`refinement.colour_names_parts`). This judge cannot pick them: with Network B refitted for
their labels it kept about half of their gain in the parts paint (round 42), as it ranks a +0.15 gain with a −0.14 loss.
"""

import itertools
import time

import torch
import torch.nn.functional as F

from . import procedure, reseeding, skinning, transforms

SAMPLES = 16  # training samples (each with the file's n targets) whose poses fit the fragments' motions
CHECK_SAMPLES = 16  # other training samples on which the labellings' fit is compared (`motion_fit`)
CHECK_STEPS = 60  # refine_transforms steps per labelling in that comparison (20 left a parts-paint rig's labels behind: round 30)
TEACH_STEPS = 100  # Adam steps teaching Network A the kept labels (agreement 0.97 with labels unlike its own, 64²)
TEACH_LR = 3e-3
B_STEPS = 400  # Adam steps of Network B on the kept labels' reconstruction afterwards (`refit_network_b`), at most: 400
# against 100 lowered the held-out L2 of six finished rigs by 1.6-7.4 % and the real footage's by 8.0 % (round 40); with a
# time budget it stops where the event's time runs out (the three rounds left 35-44 s of their 90: round 39's runs)
B_LR = 1e-3
KEPT_SETTINGS = {"a_segments": 0.0, "a_band": 0}  # what the rig kept by the event is made with
CELL = 18.0  # pixels per fragment of `motion_clusters` (64²: 30-45 fragments a character)
STEPS = 30  # refine_transforms steps fitting each fragment's motion
ROUNDS = 3  # rounds of `motion_clusters`, each from the last one's channels (ten trained rigs: 0.675, 0.692, 0.706)
CLOSING_SECONDS = 15.0  # what the rounds leave for teaching Network A and refitting Network B (1.0 + 11.4 s, a mocap character)
SECONDS = 90.0  # a time budget ends training this much earlier with the event on (one thread, two runs at once: 79 s for
# the three rounds, two judging fits, the teaching and Network B's refit; 75 s left room for two rounds: round 35)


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


def use_kept_settings(rig) -> None:
    """Make `rig` (`model.RigModel`) the rig the event keeps: no superpixel pooling, no band re-cut (`KEPT_SETTINGS`)."""
    rig.net_a.config.segments = KEPT_SETTINGS["a_segments"]
    rig.band = KEPT_SETTINGS["a_band"]


def _inside(bind: torch.Tensor) -> torch.Tensor:
    """The character's pixels of bind images `(B, C, S, S)` -> `(B, S, S)` bool (`procedure.bind_foreground` over 0.5)."""
    return procedure.bind_foreground(bind[:, None])[:, 0] > 0.5


def fragments(labels: torch.Tensor, inside: torch.Tensor, m: int, cell: float = CELL, iterations: int = 15,
              generator: torch.Generator | None = None) -> tuple:
    """Cut each channel's region of `labels (S, S)` inside the character `inside (S, S)` into compact fragments of about
    `cell` pixels (k-means of the pixels' positions, `iterations` rounds; never their colour) -> `(fragment (S, S)` long,
    -1 outside the character, `parent (K,)` the channel each of the K fragments was cut from)."""
    S = labels.shape[-1]
    xy = transforms.pixel_grid(S, S, torch.float32, labels.device)  # (S, S, 2)
    frag = torch.full_like(labels, -1)
    parent, K = [], 0
    for j in range(m):
        sel = inside & (labels == j)  # (S, S)
        pts = xy[sel]  # (p, 2)
        if len(pts) == 0:
            continue
        k = max(1, round(len(pts) / cell))
        centres = pts[torch.randperm(len(pts), generator=generator, device=pts.device)[:k]]  # (k, 2)
        for _ in range(iterations):
            near = torch.cdist(pts, centres).argmin(1)  # (p,)
            count = torch.bincount(near, minlength=k).to(pts.dtype)[:, None]  # (k, 1)
            summed = torch.zeros_like(centres).index_add_(0, near, pts)
            centres = torch.where(count > 0, summed / count.clamp_min(1), centres)
        near = torch.cdist(pts, centres).argmin(1)
        used, near = torch.unique(near, return_inverse=True)  # the cells that kept pixels, numbered from 0
        frag[sel] = near + K
        parent += [j] * len(used)
        K += len(used)
    return frag, torch.tensor(parent, dtype=torch.long, device=labels.device)


def fragment_costs(bind: torch.Tensor, frag: torch.Tensor, tinv: torch.Tensor, targets: torch.Tensor, chunk: int = 8) -> tuple:
    """How much worse each fragment's pixels fit the targets under another fragment's motion than under their own:
    `cost[a, b]` = the mean over a's pixels and the poses of `residuals` under b's transforms less under a's, plus the
    same for b's pixels under a's (0 for two fragments with one motion; a fragment of one colour, whose motion the image
    hardly fixes, costs little against either neighbour). bind `(1, C, S, S)`, frag `(S, S)` (-1 outside), tinv
    `(N, n, K, 2, 3)` the fragments' transforms, targets `(N, n, C, S, S)` -> `(cost (K, K), size (K,)` pixels)."""
    K = tinv.shape[2]
    total = 0
    for k in range(0, len(targets), chunk):
        total = total + residuals(bind, targets[k:k + chunk], tinv[k:k + chunk]).sum((0, 1))  # (K, S, S)
    r = (total / (targets.shape[0] * targets.shape[1])).flatten(1)  # (K, S·S) each fragment's motion at every pixel
    member = (procedure.one_hot(frag.clamp_min(0)[None], K, r.dtype)[0] * (frag >= 0)).flatten(1)  # (K, S·S)
    size = member.sum(1)  # (K,)
    under = r @ member.T  # (K, K): [b, a] the residual of a's pixels under b's motion
    extra = (under - under.diagonal()[None]) / size[None].clamp_min(1)  # [b, a] a's pixels under b's motion less their own
    return extra + extra.T, size


def touching(frag: torch.Tensor, K: int) -> torch.Tensor:
    """`(K, K)` bool: fragments of `frag (S, S)` (-1 outside) with 4-neighbouring pixels."""
    adj = torch.zeros(K, K, dtype=torch.bool, device=frag.device)
    for a, b in ((frag[:, 1:], frag[:, :-1]), (frag[1:], frag[:-1])):
        ok = (a >= 0) & (b >= 0) & (a != b)
        adj[a[ok], b[ok]] = True
        adj[b[ok], a[ok]] = True
    return adj


def agglomerate(cost: torch.Tensor, size: torch.Tensor, adjacent: torch.Tensor, clusters: int) -> torch.Tensor:
    """Ward's clustering of K touching fragments down to `clusters`: merge the two touching clusters whose merge adds least
    to the total cost, their fragments' `cost (K, K)` weighted by `|A||B| / (|A| + |B|)` of their pixels (`size (K,)`;
    updated by the Lance-Williams formula), until `clusters` are left or none touch. Against the mean cost per pixel
    (average linkage), Ward's weight lets a small fragment across a joint, whose motion is neither part's, join one of
    them before two whole parts merge: on ten trained rigs, part mIoU 0.631 -> 0.675 (round 34). -> `(K,)` each
    fragment's cluster, numbered from 0."""
    K = len(cost)
    size, adjacent = size.double().clone(), adjacent.clone()
    d = cost.double() * (size[:, None] * size[None] / (size[:, None] + size[None]).clamp_min(1e-12))  # (K, K)
    alive = torch.ones(K, dtype=torch.bool, device=cost.device)
    cluster = torch.arange(K, device=cost.device)
    for _ in range(K - clusters):
        c = torch.where(adjacent & alive[None] & alive[:, None], d, torch.inf)
        c.fill_diagonal_(torch.inf)
        a, b = divmod(int(c.argmin()), K)
        if not torch.isfinite(c[a, b]):
            break
        na, nb = size[a], size[b]
        d[a] = ((na + size) * d[a] + (nb + size) * d[b] - size * d[a, b]) / (na + nb + size)  # Lance-Williams, Ward
        d[:, a] = d[a]
        adjacent[a] |= adjacent[b]
        adjacent[:, a] = adjacent[a]
        adjacent[a, a] = False
        size[a] += nb
        alive[b] = False
        cluster[cluster == b] = a
    return torch.unique(cluster, return_inverse=True)[1]


def motion_clusters(bind: torch.Tensor, labels: torch.Tensor, tinv: torch.Tensor, targets: torch.Tensor, m: int,
                    cell: float = CELL, steps: int = STEPS, composite: str = "normalized", generator=None) -> tuple:
    """Parts grouped by motion from fragments up: the rig's channels of `labels (1, S, S)` are cut into fragments of about
    `cell` pixels (`fragments`), each fragment's motion in every pose is fitted on its own (`steps` of
    `procedure.refine_transforms` on the fragments' hard weights, each starting from its channel's transforms, so the
    rendered picture, holes and overlaps included, fixes even a fragment of one colour), and the fragments are merged
    into m channels by how alike their motions are (`fragment_costs`, `agglomerate`): a channel that held two parts with
    one compromise motion comes apart where its fragments' own motions differ. bind `(1, C, S, S)`, tinv `(N, n, m, 2, 3)`,
    targets `(N, n, C, S, S)` -> `(labels (1, S, S)`, `origin (m,)` the channel each new channel's motion starts from:
    the old channel holding most of its pixels, its own number where that is free). Background pixels keep their labels."""
    inside = _inside(bind)[0]  # (S, S)
    frag, parent = fragments(labels[0], inside, m, cell, generator=generator)  # (S, S), (K,)
    K = len(parent)
    hard = procedure.one_hot(frag.clamp_min(0)[None], K, bind.dtype) * inside  # (1, K, S, S)
    t = procedure.refine_transforms(bind, hard, tinv[:, :, parent], targets, steps, composite=composite)  # (N, n, K, 2, 3)
    with torch.no_grad():
        cost, size = fragment_costs(bind, frag, t.detach(), targets)
        cluster = agglomerate(cost, size, touching(frag, K), m)  # (K,)
        C = int(cluster.max()) + 1
        pixels = torch.zeros(C, m, dtype=size.dtype, device=size.device).index_put_((cluster, parent), size, accumulate=True)
        channel, origin, free = torch.full((C,), -1, dtype=torch.long), torch.arange(m), set(range(m))
        for c in torch.argsort(pixels.sum(1), descending=True).tolist():  # the largest cluster claims its old channel first
            source = int(pixels[c].argmax())
            channel[c] = source if source in free else min(free)
            free.discard(int(channel[c]))
            origin[channel[c]] = source
        new = torch.where(inside, channel.to(frag.device)[cluster[frag.clamp_min(0)]], labels[0])[None]  # (1, S, S)
    return new, origin


def regroupings(bind: torch.Tensor, labels: torch.Tensor, tinv: torch.Tensor, targets: torch.Tensor, m: int, seed: int = 0,
                composite: str = "normalized"):
    """The motion event's rounds, one per `next`: `motion_clusters` from the last round's labels (the first from
    `labels (1, S, S)`), its fragments cut with a generator seeded `seed` + the round, fitted on `targets (N, n, C, S, S)`,
    the first N samples of `tinv (N', n, m, 2, 3)`. Yields `(labels (1, S, S), tinv (N', n, m, 2, 3), origin (m,))`: each
    channel's transforms those of the old channel it came from, `origin` that channel of `labels`."""
    origin = torch.arange(m)
    for r in itertools.count():
        generator = torch.Generator(device=bind.device).manual_seed(seed + r)
        labels, moved = motion_clusters(bind, labels, tinv[:len(targets)], targets, m, composite=composite, generator=generator)
        tinv, origin = tinv[:, :, moved], origin[moved]  # each channel's motion starts from the old channel it came from
        yield labels, tinv, origin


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


def refit_network_b(rig, batch_stack, first: int, steps: int = B_STEPS, lr: float = B_LR, time_left=None) -> tuple:
    """`steps` Adam steps (an optimiser of its own) on Network B alone, on training batches `first`, `first + 1`, ... of
    one character (`batch_stack(k)` -> `(B, n+1, C, S, S)`), towards the reconstruction (Eq. 3.3) with the weights the rig
    now gives held fixed: the kept labels' channels, a new one's among them, get motions fitted to their pixels. Rendered
    as training renders ("sparse": the weights are fixed, so 1.2-1.9x faster a step on finished rigs at two threads).
    `time_left()`: the seconds left (None: no limit); no step starts once it is <= 0. Returns `(the last batch's loss,
    the steps taken)`."""
    net_b = rig.net_b
    opt = torch.optim.Adam(net_b.parameters(), lr=lr)
    loss, done = torch.zeros(()), 0
    stack = batch_stack(first)
    w = rig_weights(rig, stack[:1, 0])  # (1, m, S, S) the rig's weights, one character's
    with torch.enable_grad():
        for k in range(steps):
            if time_left is not None and time_left() <= 0:
                break
            stack = batch_stack(first + k) if k else stack
            out = skinning.render_eq32(stack[:1, 0], w, net_b(stack), layout="sparse", check=False,
                                       composite=rig.composite)  # (B, n, C, S, S)
            loss = procedure.l2(out, stack[:, 1:])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            done += 1
    return float(loss.detach()), done


def rig_weights(rig, bind: torch.Tensor) -> torch.Tensor:
    """The weights `rig` (`model.RigModel`) gives one character's bind image `bind (1, C, S, S)` now (band included, without
    the mask head's mask), `(1, m, S, S)`, without gradients."""
    with torch.no_grad():
        w = rig.attachment_weights(bind)
    return w[0] if isinstance(w, tuple) else w


def _samples(batch_stack, first: int, count: int) -> tuple:
    """`count` samples from training batches `first`, `first + 1`, ... (`batch_stack(k)` -> `(B, n+1, C, S, S)`) as one stack
    `(count, n+1, C, S, S)`, and the first batch not read."""
    stacks, k = [], first
    while sum(len(s) for s in stacks) < count:
        stacks.append(batch_stack(k))
        k += 1
    return torch.cat(stacks)[:count], k


def rig_start(rig, stack: torch.Tensor) -> tuple:
    """What the motion event starts from: the weights `rig` (`model.RigModel`) gives the bind image of one character's
    samples `stack (N, n+1, C, S, S)` now (`rig_weights`), `(1, m, S, S)`, and Network B's inverse transforms of each
    sample, 32 at a time, `(N, n, m, 2, 3)`."""
    with torch.no_grad():
        return rig_weights(rig, stack[:1, 0]), torch.cat([rig.net_b(stack[i:i + 32]) for i in range(0, len(stack), 32)])


def after_training(rig, batch_stack, first: int, *, rounds: int = ROUNDS, b_steps: int | None = None, time_left=None,
                   say=None) -> dict:
    """The motion event on the rig a per-character run keeps (`model.RigModel`, changed in place where the event keeps its
    labels): `rounds` rounds of `motion_clusters` from the rig's labels and Network B's transforms, each round from the
    last one's channels (its fragments cut anew, so the boundaries move). `batch_stack(k)` gives training batch k as an
    input stack `(B, n+1, C, S, S)` of the one character; the event reads batches `first`, `first + 1`, ... until it has
    `SAMPLES` samples to fit the fragments' motions on and `CHECK_SAMPLES` more to judge on (a file with fewer repeats
    some). The regrouped labels replace the rig's where they fit the judging samples better (`motion_fit`): Network A is
    taught them, Network B's rows of each new channel become those of the old channel it came from, then Network B is
    refitted (`refit_network_b`, `b_steps` steps at most, fewer where `time_left` runs out; None: `B_STEPS`).
    `time_left()`: the seconds the event may still take (None: no limit); a round starts only where one as long as the
    last still leaves time for the judging fit and for the teaching and the refit (`CLOSING_SECONDS`). Returns what to
    log: both labellings' fit, the rounds, the share of the character's pixels that changed channel, whether they were
    kept (`motion_kept`), the taught agreement and Network B's last loss and steps where kept, the seconds, and with
    `time_left` the seconds it left (`motion_time_left`)."""
    t0 = time.perf_counter()
    stack, k = _samples(batch_stack, first, SAMPLES + CHECK_SAMPLES)  # (N, n+1, C, S, S)
    bind = stack[:1, 0]
    if not torch.equal(stack[:, 0], bind.expand_as(stack[:, 0])):
        raise ValueError("the motion event regroups one character: the batches' bind images differ")
    was_training = rig.training
    rig.eval()
    w, tinv = rig_start(rig, stack)  # (1, m, S, S), (N, n, m, 2, 3)
    m = w.shape[1]
    fit_on, check = slice(0, SAMPLES), slice(SAMPLES, None)
    before = procedure.labels(w)  # (1, S, S)
    t_fit = time.perf_counter()
    fit_before = motion_fit(bind, before, tinv[check], stack[check, 1:], m, composite=rig.composite)
    t_fit = time.perf_counter() - t_fit  # one labelling's judging: the regrouped one's comes after the rounds
    new, t, origin, last, done = before, tinv, torch.arange(m), 0.0, 0
    regrouped = regroupings(bind, before, tinv, stack[fit_on, 1:], m, seed=first, composite=rig.composite)
    for r in range(rounds):
        if time_left is not None and r and time_left() < last + t_fit + CLOSING_SECONDS:
            break
        t_round = time.perf_counter()
        new, t, origin = next(regrouped)
        last, done = time.perf_counter() - t_round, r + 1
        if say is not None:
            say(f"  motion event, round {done} of {rounds}")
    fit_new = motion_fit(bind, new, t[check], stack[check, 1:], m, composite=rig.composite)
    fg = _inside(bind)[0]
    out = {"motion_fit_before": round(fit_before, 7), "motion_fit": round(fit_new, 7), "motion_rounds": done,
           "motion_changed": round(float((new[0] != before[0])[fg].float().mean()), 4), "motion_kept": fit_new < fit_before}
    if out["motion_kept"]:
        out.update(_keep(rig, batch_stack, k, bind, new, origin, b_steps, time_left))
    out["motion_seconds"] = round(time.perf_counter() - t0, 2)
    if time_left is not None:
        out["motion_time_left"] = round(time_left(), 2)
    if say is not None:
        say(f"  motion event: fit {fit_before:.6f} -> {fit_new:.6f} on {CHECK_SAMPLES} other samples, "
            f"{'kept' if out['motion_kept'] else 'not kept'}; {out['motion_seconds']:.0f} s")
    rig.train(was_training)
    return out


def _keep(rig, batch_stack, first: int, bind: torch.Tensor, labels: torch.Tensor, origin: torch.Tensor, b_steps,
          time_left=None) -> dict:
    """Make `rig` the rig of `labels (1, S, S)`: its kept settings, Network A taught the labels, Network B moving each
    channel as the channel `origin (m,)` names did (the transforms it started from), then refitted on batches `first`, ...
    Returns what to log."""
    use_kept_settings(rig)
    out = {"motion_taught": round(teach(rig.net_a, bind, labels), 4)}
    moved = (origin != torch.arange(len(origin))).nonzero()[:, 0].tolist()
    if moved:
        reseeding.copy_joints(rig.net_b, None, moved, origin[moved].tolist())
    b_steps = B_STEPS if b_steps is None else b_steps
    if b_steps:
        loss, out["motion_b_steps"] = refit_network_b(rig, batch_stack, first, b_steps, time_left=time_left)
        out["motion_b_loss"] = round(loss, 7)
    return out
