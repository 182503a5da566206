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

Both start from the rig's channels and their transforms, and a channel's one transform is a compromise of the parts it
holds. `motion_clusters` groups from the bottom up instead: each channel is cut into fragments of a few dozen pixels by
position alone (`fragments`), each fragment's motion in every pose is fitted on its own through the renderer (so a
fragment of one colour is held by the holes and overlaps its moves would make), and the fragments are merged back into
m channels by how much worse each fits under the other's motion (`fragment_costs`, Ward's criterion over touching
fragments: `agglomerate`). With the true transforms that cost tells the fragments of one part from those of two
perfectly; from a trained rig's transforms the fragments' own fits are what separate them (round 34).

`after_training` runs it on one character's file (the per-character regime, where hundreds of poses vote; on a streamed
character's four targets, with Network B's transforms, the per-pixel fit alone scores part mIoU 0.28-0.40: results
round 25).
The split labels replace the rig's only where, with each labelling's transforms refitted, they explain poses they were not
made on better than the relabelled labels and the rig's own: each pixel judged in the bind image by where its own
channel's transform takes it (`motion_fit`), not by the rendered picture, whose error at overlapping joints favours the
rig's own labels over the true parts (round 30). Then Network A is taught them pixel by pixel, Network B moves each
split channel as its source, and the superpixels and the band's re-cut (which read colour) are off in that rig
(`KEPT_SETTINGS`). With `clusters`, a last stage regroups the rig so made (or left) by `motion_clusters` and keeps that
where it fits the judging samples better, taught and refitted the same way.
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
CELL = 18.0  # pixels per fragment of `motion_clusters` (64²: 30-45 fragments a character)
CLUSTER_STEPS = 30  # refine_transforms steps fitting each fragment's motion
CLUSTER_SAMPLES = 16  # the event's samples whose poses fit the fragments' motions
CLUSTER_ROUNDS = 3  # rounds of `motion_clusters`, each from the last one's channels (ten trained rigs: 0.675, 0.692, 0.706)
CLUSTER_SECONDS = 75.0  # a time budget ends training this much earlier with the clusters on (one thread: ~15 s a round,
# two judging fits, the teaching and Network B's refit)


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
                    cell: float = CELL, steps: int = CLUSTER_STEPS, composite: str = "normalized", generator=None) -> tuple:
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
                   clusters: bool = False, b_steps: int | None = None, time_left=None, say=None) -> dict:
    """The motion event on the rig a per-character run keeps (`model.RigModel`, changed in place where the event keeps its
    labels), in `iterations` rounds of `relabel`, then `splits` rounds of `motion_splits` (0: none; with both 0 only the
    last stage, `clusters`, runs, on the rig's own labels). `batch_stack(k)` gives
    training batch k as an input stack `(B, n+1, C, S, S)` of the one character; the event reads batches `first`,
    `first + 1`, ... until it has `SAMPLES` samples to relabel on and `CHECK_SAMPLES` more to judge on (a file with fewer
    repeats some). The split labels replace the rig's where they fit the judging samples (`motion_fit`) better than the
    relabelled ones and `MARGIN` better than the rig's own (with `splits` 0, the relabelled labels where they fit better):
    Network A is taught them, Network B's rows of each split channel become its source's, then Network B is refitted
    (`refit_network_b`, `b_steps` steps; None: `B_STEPS`). `time_left()`: the seconds the event may still take (None: no
    limit); the rounds of splits end early enough to leave time for the split's judging (as long as the rig's took) and
    for the teaching and the refit (`CLOSING_SECONDS`), and with `clusters` for the last stage (`CLUSTER_SECONDS`): the
    rig as the stages before left it regrouped from fragments by their motions (`_cluster_stage`). Returns what to log:
    each labelling's fit, whether one was kept (`motion_kept`), the splits kept (`motion_splits`, (channel, source)
    pairs), how many pixels changed, the taught agreement, the seconds, with `clusters` the last stage's
    (`motion_clusters_*`), and with `time_left` the seconds it left (`motion_time_left`)."""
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
    t_fit = time.perf_counter()
    fit_before = motion_fit(bind, before, tinv[check], stack[check, 1:], m, composite=rig.composite)
    t_fit = time.perf_counter() - t_fit  # one labelling's judging: the split's comes after the splits
    if not (iterations or splits):  # the last stage alone, from the rig's labels and their fit
        out = {"motion_fit_before": round(fit_before, 7), "motion_kept": False, "motion_splits": []}
        if clusters:
            out.update(_cluster_stage(rig, batch_stack, k, stack, b_steps, say, time_left, t_fit, (before, tinv, fit_before)))
        return _closed(rig, was_training, out, t0, time_left)
    labels, t = relabel(bind, before, tinv[fit_on], stack[fit_on, 1:], iterations, composite=rig.composite, say=say)
    fit_after = motion_fit(bind, labels, tinv[check], stack[check, 1:], m, composite=rig.composite)
    out = {"motion_fit_before": round(fit_before, 7), "motion_fit_relabelled": round(fit_after, 7)}
    origin = torch.arange(m)
    if splits:  # from the better fitting of the two; the splits' channels start from their sources' transforms
        start = (labels, t) if fit_after < fit_before else (before, tinv[fit_on])
        until = None if time_left is None else time.perf_counter() + time_left() - t_fit - CLOSING_SECONDS - CLUSTER_SECONDS * clusters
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
        out.update(_keep(rig, batch_stack, k, bind, labels, origin, b_steps))
    if say is not None:
        say(f"  motion relabelling: fit {fit_before:.6f} -> {fit_after:.6f} on {len(stack) - SAMPLES} other samples, "
            f"{'kept' if out['motion_kept'] else 'not kept'}; {time.perf_counter() - t0:.0f} s")
    if clusters:
        found = None if kept else (before, tinv, fit_before)  # the rig as the event found it: its start and fit stand
        out.update(_cluster_stage(rig, batch_stack, k, stack, b_steps, say, time_left, t_fit, found))
    return _closed(rig, was_training, out, t0, time_left)


def _closed(rig, was_training: bool, out: dict, t0: float, time_left) -> dict:
    """The motion event's log `out` with its seconds (since `t0`) and the seconds it left, `rig` back in its mode."""
    out["motion_seconds"] = round(time.perf_counter() - t0, 2)
    if time_left is not None:
        out["motion_time_left"] = round(time_left(), 2)
    rig.train(was_training)
    return out


def _keep(rig, batch_stack, first: int, bind: torch.Tensor, labels: torch.Tensor, origin: torch.Tensor, b_steps) -> dict:
    """Make `rig` the rig of `labels (1, S, S)`: its kept settings, Network A taught the labels, Network B moving each
    channel whose `origin (m,)` is another as that one did (the transforms it started from), then refitted on batches
    `first`, ... Returns what to log."""
    use_kept_settings(rig)
    out = {"motion_taught": round(teach(rig.net_a, bind, labels), 4)}
    moved = (origin != torch.arange(len(origin))).nonzero()[:, 0].tolist()
    if moved:
        reseeding.copy_joints(rig.net_b, None, moved, origin[moved].tolist())
    b_steps = B_STEPS if b_steps is None else b_steps
    if b_steps:
        out["motion_b_loss"] = round(refit_network_b(rig, batch_stack, first, b_steps), 7)
    return out


def _cluster_stage(rig, batch_stack, first: int, stack: torch.Tensor, b_steps, say, time_left=None, judging: float = 0.0,
                   start: tuple | None = None) -> dict:
    """The motion event's last stage: the rig as the event left it, its channels cut into fragments and regrouped by the
    fragments' own motions (`motion_clusters`, on the first `CLUSTER_SAMPLES` of the event's samples `stack (N, n+1, C, S,
    S)`), `CLUSTER_ROUNDS` times, each round from the last one's channels (a round's fragments are cut anew, so the
    boundaries move); kept where the new labels fit the event's judging samples better (`motion_fit`). `time_left()`: the
    seconds the stage may still take; a round starts only where one as long as the last still leaves `judging` seconds
    for each of the two fits and `CLOSING_SECONDS` for the teaching and the refit. `start`: `(labels, tinv, fit)` of the rig
    now where the stages before already have them (they kept nothing); None: read from the rig. Returns what to log
    (`motion_clusters_*`)."""
    t0 = time.perf_counter()
    bind = stack[:1, 0]
    fit_on, check = slice(0, CLUSTER_SAMPLES), slice(SAMPLES, None)
    if start is None:  # the rig now, the first stages' labels taught and Network B refitted
        w, tinv = rig_start(rig, stack)  # (1, m, S, S), (N, n, m, 2, 3)
        now, fit_now = procedure.labels(w), None
    else:
        now, tinv, fit_now = start
    m = tinv.shape[2]
    new, t, origin, last, rounds = now, tinv, torch.arange(m), 0.0, 0
    for k in range(CLUSTER_ROUNDS):
        if time_left is not None and k and time_left() < last + 2 * judging + CLOSING_SECONDS:
            break
        t_round = time.perf_counter()
        generator = torch.Generator(device=bind.device).manual_seed(first + k)
        new, moved = motion_clusters(bind, new, t[fit_on], stack[fit_on, 1:], m, composite=rig.composite, generator=generator)
        t, origin = t[:, :, moved], origin[moved]  # each channel's motion starts from the old channel it came from
        last, rounds = time.perf_counter() - t_round, k + 1
    if fit_now is None:
        fit_now = motion_fit(bind, now, tinv[check], stack[check, 1:], m, composite=rig.composite)
    fit_new = motion_fit(bind, new, t[check], stack[check, 1:], m, composite=rig.composite)
    fg = _inside(bind)[0]
    out = {"motion_clusters_fit_before": round(fit_now, 7), "motion_clusters_fit": round(fit_new, 7), "motion_clusters_rounds": rounds,
           "motion_clusters_changed": round(float((new[0] != now[0])[fg].float().mean()), 4),
           "motion_clusters_kept": fit_new < fit_now}
    if out["motion_clusters_kept"]:
        closing = _keep(rig, batch_stack, first, bind, new, origin, b_steps)  # motion_taught, motion_b_loss
        out.update({k.replace("motion_", "motion_clusters_", 1): v for k, v in closing.items()})
    out["motion_clusters_seconds"] = round(time.perf_counter() - t0, 2)
    if say is not None:
        say(f"  motion clusters: fit {fit_now:.6f} -> {fit_new:.6f}, {'kept' if out['motion_clusters_kept'] else 'not kept'}; "
            f"{out['motion_clusters_seconds']:.0f} s")
    return out
