"""Channel moves during training (our addition to §3.4): re-seeding dead channels as splits of a live one, and undoing
the splits that do not hold.

A channel that wins no pixels gets no gradient and stays dead. Every `Reseeding.every` steps a dead channel is restarted as
a noisy copy of a live channel (a k-means "split" move): the one whose moved layer is blamed for the most error
(`channel_fit`), or in the stream the one whose far half gains most from a transform of its own (`split_gains`, the gain
split-and-merge EM ranks splits by, Ueda et al. 2000). The copy is taught the far half of its source's region
(`split_targets`, `teach_split`: only its row of Network A's output layer learns), so that the two do not share it.
From `Reseeding.trial_from` of the run on, an event's splits are a trial: a split whose copy or source wins less than
`Reseeding.share` a little later is undone (`restore_channels`), and its source is not split again until a split holds.
`Reseeder` keeps that state for the trainer, which calls it after every optimiser step.
"""

import copy
import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from . import networks, procedure, skinning, transforms


def channel_shares(weights: torch.Tensor, fg: torch.Tensor) -> torch.Tensor:
    """Each channel's share of the characters' pixels that it wins (argmax) `(m,)`, the mean over the batch of weights
    `(B, m, S, S)` inside the characters' coverage `fg (B, 1, S, S)` (a channel can hold a thin spread of weight and win
    no pixel: it is dead all the same)."""
    held = procedure.hard_weights(weights)  # (B, m, S, S)
    mass = (held * fg).sum((2, 3))  # (B, m)
    return (mass / mass.sum(1, keepdim=True).clamp_min(1e-9)).mean(0)


def channel_fit(out: procedure.ProcedureOutput, stack: torch.Tensor) -> tuple:
    """Per channel: its share of the characters' pixels (`channel_shares`) `(m,)`, and the squared reconstruction error
    its moved layer is responsible for `(m,)` (the error map weighted by the channel's weights warped into each target
    by its T⁻¹): the blame of a channel."""
    w, tinv = out.weights, out.tinv  # (B, m, S, S), (B, n, m, 2, 3)
    B, m, H, W = w.shape
    n = tinv.shape[1]
    fg = procedure.bind_foreground(stack)  # (B, 1, S, S)
    share = channel_shares(w, fg)
    err = (out.output - stack[:, 1:]).square().sum(2)  # (B, n, S, S)
    theta = transforms.to_normalized(tinv, H, W).reshape(B * n * m, 2, 3).to(w.dtype)
    grid = skinning.sampling_grid(theta, H, W)  # (B*n*m, H, W, 2)
    layer = (w * fg)[:, None].expand(B, n, m, H, W).reshape(B * n * m, 1, H, W)
    moved = F.grid_sample(layer, grid, align_corners=False).view(B, n, m, H, W)  # w_j(T_j⁻¹ v)
    return share, (moved * err[:, :, None]).sum((0, 1, 3, 4))


def copy_rows(param: torch.Tensor, opt, dst: list, src: list, noise: float, generator) -> None:
    """param[dst] = param[src] (+ noise · std of the row), the optimiser's moments likewise."""
    with torch.no_grad():
        rows = param[src].clone()
        if noise > 0 and rows.ndim > 1:
            std = rows.flatten(1).std(1).clamp_min(1e-6).view(-1, *[1] * (rows.ndim - 1))
            rows = rows + noise * std * torch.randn(rows.shape, generator=generator).to(rows)
        param[dst] = rows
        state = opt.state.get(param, {}) if opt is not None else {}
        for key in ("exp_avg", "exp_avg_sq"):
            if key in state:
                state[key][dst] = state[key][src].clone()


def joint_rows(net_b, joints: list) -> tuple:
    """Network B's output layer and the rows of it that belong to `joints`: the keypoint design's heatmap, cos and
    sin rows (`r · m + j`), or the regressing design's n · k numbers per joint (`(t · m + j) · k + p`)."""
    m = net_b.config.m
    if isinstance(net_b, networks.KeypointNetworkB):
        return net_b.out, [r * m + j for r in range(3) for j in joints]
    return net_b.fc[-1], [(t * m + j) * net_b.k + p for t in range(net_b.config.n) for j in joints for p in range(net_b.k)]


def restore_channels(rig, opt, state: tuple, channels: list) -> None:
    """Put the rows of `channels` in Network A's output layer and Network B's per-joint outputs (and the
    keypoints' prior centres), and their Adam moments, back to `state`, a copy of `(rig.state_dict(),
    opt.state_dict())`; every other parameter keeps its value. A split whose trial failed is undone
    this way while the other splits of its event live on."""
    model, optim = state
    names = {id(p): n for n, p in rig.named_parameters()}
    index = {id(p): i for i, p in enumerate(p for group in opt.param_groups for p in group["params"])}  # as state_dict numbers them
    channels = [int(j) for j in channels]
    a = rig.net_a.weights_out
    last, rows = joint_rows(rig.net_b, channels)
    with torch.no_grad():
        for param, r in ((a.weight, channels), (a.bias, channels), (last.weight, rows), (last.bias, rows)):
            param[r] = model[names[id(param)]][r].to(param)
            now, then = opt.state.get(param, {}), optim["state"].get(index[id(param)], {})
            for key in ("exp_avg", "exp_avg_sq"):
                if key in now and key in then:
                    now[key][r] = then[key][r].to(now[key])
        if isinstance(rig.net_b, networks.KeypointNetworkB):
            rig.net_b.prior_centres[channels] = model["net_b.prior_centres"][channels].to(rig.net_b.prior_centres)


def reseed_dead_channels(rig, opt, share: torch.Tensor, blame, min_share: float = 0.01, max_new: int = 2,
                         noise: float = 0.05, seed: int = 0, freed: list = (), avoid: list = ()) -> list:
    """Restart up to `max_new` dead channels (share < `min_share`, then the `freed` ones) as noisy copies of the live
    channels with the largest `blame` `(m,)` (the blamed error of `channel_fit`, or any score: the split gains, the colour
    contrast; or a function returning one, called only when a channel is to be re-seeded), in Network A's output layer
    and Network B's per-joint outputs; `avoid` are not copied while another live channel can be. `opt`'s Adam moments
    are copied too (None: no optimiser). Returns the `(dead, source)` pairs."""
    dead = [int(j) for j in torch.argsort(share) if share[j] < min_share]
    dead = (dead + [int(j) for j in freed if int(j) not in dead])[:max_new]
    if not dead:
        return []
    if callable(blame):  # a score that costs something (split_gains): computed only now that a split is due
        blame = blame()
    order = torch.argsort(blame, descending=True)
    alive = [int(j) for j in order if share[j] >= min_share and int(j) not in dead]
    alive = [j for j in alive if j not in avoid] or alive  # (every live channel avoided: none is, or nothing would be split again)
    pairs = list(zip(dead, alive))
    if not pairs:
        return []
    g = torch.Generator().manual_seed(seed)
    dst, src = [d for d, _ in pairs], [k for _, k in pairs]
    a = rig.net_a.weights_out
    copy_rows(a.weight, opt, dst, src, noise, g)
    copy_rows(a.bias, opt, dst, src, 0.0, g)
    copy_joints(rig.net_b, opt, dst, src, noise, g)
    return pairs


def copy_joints(net_b, opt, dst: list, src: list, noise: float = 0.0, generator=None) -> None:
    """Network B moves joints `dst` as it moves `src`: their rows of its output layer (`joint_rows`) and, in the keypoint
    design, their keypoints' prior centres are copied (+ `noise` as `copy_rows` adds it), `opt`'s Adam moments too."""
    last, rows_d = joint_rows(net_b, dst)
    _, rows_s = joint_rows(net_b, src)
    copy_rows(last.weight, opt, rows_d, rows_s, noise, generator)
    copy_rows(last.bias, opt, rows_d, rows_s, 0.0, generator)
    if isinstance(net_b, networks.KeypointNetworkB):
        with torch.no_grad():
            centres = net_b.prior_centres[src]
            net_b.prior_centres[dst] = centres + noise * torch.randn(len(dst), 2, generator=generator) if noise > 0 else centres


def principal_axis(weights: torch.Tensor, fg: torch.Tensor, j: int, lab: torch.Tensor | None = None) -> tuple:
    """Channel `j`'s argmax region inside the character `(B, S, S)` and each pixel's distance past the region's
    centroid along its principal axis, the axis pointing away from the character's centre `(B, S, S)`."""
    B, m, H, W = weights.shape
    lab = procedure.labels(weights) if lab is None else lab  # (B, S, S)
    inside = fg[:, 0] > 0.5
    xy = transforms.pixel_grid(H, W, weights.dtype, weights.device)  # (S, S, 2)
    body = (inside[..., None] * xy).sum((1, 2)) / inside.sum((1, 2)).clamp_min(1)[:, None]  # (B, 2) the character's centre
    sel = (lab == j) & inside  # (B, S, S)
    cnt = sel.sum((1, 2)).clamp_min(1)[:, None]  # (B, 1)
    c = (sel[..., None] * xy).sum((1, 2)) / cnt  # (B, 2) the region's centroid
    d = (xy[None] - c[:, None, None]) * sel[..., None]  # (B, S, S, 2)
    cov = torch.einsum("bhwi,bhwj->bij", d, d) / cnt[..., None] + 1e-3 * torch.eye(2, dtype=d.dtype, device=d.device)
    axis = torch.linalg.eigh(cov)[1][..., -1]  # (B, 2) the principal direction
    axis = axis * torch.where(((c - body) * axis).sum(-1, keepdim=True) < 0, -1.0, 1.0)  # pointing away from the centre
    return sel, ((xy[None] - c[:, None, None]) * axis[:, None, None]).sum(-1)


def split_targets(weights: torch.Tensor, fg: torch.Tensor, pairs: list, cuts: dict | None = None) -> tuple:
    """Where each re-seeded pair `(new, source)` should start: the source's pixels (its argmax region,
    inside the character) cut across their principal axis at their centroid, the half farther from
    the character's centre going to the new channel — a limb's region splits at its middle, between
    its proximal and distal parts (principal-direction divisive partitioning, Boley 1998). With
    `cuts[new]` = f the cut is where the far side holds the fraction f of the region's pixels instead
    (a hand is less than half of a forearm + hand).
    weights `(B, m, S, S)`, fg `(B, 1, S, S)` -> target labels `(B, S, S)` and the mask of the pixels
    they constrain `(B, S, S)`."""
    lab = procedure.labels(weights)  # (B, S, S)
    inside = fg[:, 0] > 0.5
    target, mask = lab.clone(), torch.zeros_like(inside)
    for new, src in pairs:  # a short loop over the (at most a few) re-seeded channels
        sel, along = principal_axis(weights, fg, src, lab)  # (B, S, S) the region, (B, S, S) distance past its centroid
        f = (cuts or {}).get(new)
        if f is None:
            far = along > 0
        else:  # the far fraction f (a number, or one per sample) of the region's pixels: past the k-th largest distance
            k = (torch.as_tensor(f, dtype=weights.dtype, device=weights.device) * sel.sum((1, 2))).round().long().clamp_min(1)  # (B,)
            ranked = along.masked_fill(~sel, -math.inf).flatten(1).sort(1, descending=True)[0]  # (B, S·S)
            far = along >= ranked.gather(1, (k - 1)[:, None])[:, :, None]
        target[sel & far] = new
        mask |= sel
    return target, mask


def split_gains(out: procedure.ProcedureOutput, stack: torch.Tensor, steps: int = 5, lr: float = 0.01, samples: int = 4,
                composite: str = "sum") -> torch.Tensor:
    """Per channel `(m,)`: how much the reconstruction error of the first `samples` samples falls when
    the channel is split as `split_targets` would split it — its far half a layer of its own — with
    the transforms of the channel and of its far half refined per sample by `steps` Adam steps through
    the renderer (`procedure.refine_transforms`), against the channel refined alone: the gain of the
    split move, which split-and-merge EM ranks candidates by (Ueda et al. 2000). A channel that holds
    two parts moving apart (a shin and its foot) gains; one whose pixels all move alike (a part, or one
    of two channels sharing a part) gains nothing. All m candidates are refined in one batch of m · samples, each rendering
    only its own channel (or its two halves) over the other channels' moved layers, which stay put (`rest` of
    `procedure.refine_transforms`): the same refinement as rendering every channel at every step, 5.6x faster at 64²."""
    w, tinv = out.weights[:samples].detach(), out.tinv[:samples].detach()  # (b, m, S, S), (b, n, m, 2, 3)
    stack = stack[:samples]
    b, m = w.shape[:2]
    bind, targets = stack[:, 0].repeat(m, 1, 1, 1), stack[:, 1:].repeat(m, 1, 1, 1, 1)  # candidate-major: (m·b, ...)
    fg = procedure.bind_foreground(stack)
    own = w.transpose(0, 1).reshape(m * b, 1, *w.shape[2:])  # (m·b, 1, S, S): channel j of each sample in candidate j
    t_own = tinv.permute(2, 0, 1, 3, 4).reshape(m * b, tinv.shape[1], 1, 2, 3)  # (m·b, n, 1, 2, 3) its transforms
    with torch.no_grad():  # every other channel's moved layers, Eq. 3.2's sum: all of them less candidate j's own
        rest = skinning.render_eq32(stack[:, 0], w, tinv, check=False).repeat(m, 1, 1, 1, 1) \
            - skinning.render_eq32(bind, own, t_own, check=False)  # (m·b, n, C, S, S)

    def refined_error(w, tinv):  # (m·b,) the error per sample after refining the given joints over the rest
        t = procedure.refine_transforms(bind, w, tinv, targets, steps, lr, composite, rest=rest)
        with torch.no_grad():
            return (skinning.render_eq32(bind, w, t, check=False, composite=composite, rest=rest) - targets).square().sum((1, 2, 3, 4))

    one = refined_error(own, t_own)  # the channel refined alone
    far = torch.stack([split_targets(w, fg, [(m, j)])[0] == m for j in range(m)])  # (m, b, S, S)
    far = far.to(w.dtype).reshape(m * b, 1, *w.shape[2:])
    two = refined_error(torch.cat([own * (1 - far), own * far], 1), t_own.expand(-1, -1, 2, -1, -1))  # its far half apart
    return (one - two).view(m, b).sum(1)


def teach_split(net_a, bind: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, channels: list, steps: int = 10,
                lr: float = 1e-2) -> float:
    """A few Adam steps (an optimiser of its own) on the rows of Network A's output layer that give
    the re-seeded `channels`, towards `target` labels on `mask` (cross-entropy through the softmax
    Network A uses, pooled where it pools): each copy starts on its half of the source's pixels
    instead of sharing them, and no other channel's weights change. (Taught through the whole of
    Network A instead, 10 steps at 1e-3 re-labelled 67 % of the other channels' pixels: a fresh Adam
    moves every parameter by about lr per step.) The output layer is a 1x1 convolution and what follows it up to the softmax
    (resizing, superpixel pooling) is linear and keeps constants, so the steps run on what its rows read at the `mask` pixels
    (`NetworkA.row_inputs`), with the other rows' logits found once (9x faster than resizing and pooling the logits every
    step, with the same steps). Returns the last cross-entropy."""
    m, rows = net_a.config.m, list(channels)
    layer = net_a.weights_out
    if not mask.any():
        return 0.0
    with torch.no_grad():
        x = net_a.row_inputs(net_a.features(bind), bind).permute(0, 2, 3, 1)[mask]  # (P, c) at the pixels taught
        fixed = x @ layer.weight[:m, :, 0, 0].T + layer.bias[:m]  # (P, m) every row's logits
    index = torch.tensor(rows, device=x.device)
    labels = target[mask]  # (P,)

    def loss():  # only the taught rows' logits are computed again
        z = fixed.index_copy(1, index, x @ layer.weight[rows, :, 0, 0].T + layer.bias[rows])  # (P, m)
        return F.cross_entropy(z, labels)

    return train_rows(layer, rows, loss, steps, lr)


def train_rows(layer: nn.Module, rows: list, loss_fn, steps: int, lr: float) -> float:
    """`steps` Adam steps (an optimiser of its own) on `loss_fn()` that change only the output `rows` of
    `layer`'s weight and bias (Adam leaves a row with zero gradients where it is). Returns the last loss."""
    learn = torch.zeros(layer.weight.shape[0], dtype=torch.bool, device=layer.weight.device)
    learn[list(rows)] = True
    opt = torch.optim.Adam([layer.weight, layer.bias], lr=lr)
    loss = torch.zeros(())
    for _ in range(steps):
        loss = loss_fn()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        layer.weight.grad[~learn] = 0
        layer.bias.grad[~learn] = 0
        opt.step()
    opt.zero_grad(set_to_none=True)
    return float(loss.detach())



class Reseeder:
    """The re-seeding events of one run (`recipes.Reseeding`): `after_step` is called after every optimiser step with that
    step's batch and Procedure A's output, and returns what to log. Its state (the split on trial, the sources avoided)
    goes into the run's checkpoints (`state_dict`)."""

    def __init__(self, cfg, rig, opt, state: dict | None = None, world: int = 1):
        self.cfg, self.rig, self.opt, self.world = cfg, rig, opt, world
        state = state or {}
        self.on_trial = state.get("split_trial")  # the split on trial: its pairs, the step it is judged at, the state before it
        self.avoid = set(state.get("tabu", ()))  # sources of splits undone since the last one kept: not split again until one is

    def state_dict(self) -> dict:
        return {"split_trial": self.on_trial, "tabu": sorted(self.avoid)}

    def done(self, progress: float) -> bool:
        """Re-seeding has ended (or was never on) and no split is on trial: the moving average of the weights may start."""
        r = self.cfg.reseed
        return self.on_trial is None and (progress >= r.until or not r.every)

    def _fit(self, out, stack) -> tuple:
        """`channel_fit` of this step's batch, the share averaged and the blame summed over the ranks."""
        share, blame = channel_fit(out, stack)
        if self.world > 1:
            import torch.distributed as dist

            both = torch.cat([share, blame])
            dist.all_reduce(both)
            share, blame = both[:share.numel()] / self.world, both[share.numel():]
        return share, blame

    def _state(self) -> tuple:
        """What a failed trial goes back to: the networks' and the optimiser's states, copied."""
        return copy.deepcopy((self.rig.state_dict(), self.opt.state_dict()))

    def after_step(self, step: int, progress: float, out: procedure.ProcedureOutput, stack: torch.Tensor) -> dict:
        """Re-seed where an event is due at `step` (1-based, after its update) and judge a split whose trial ends; `out` is
        Procedure A's output of the step's batch `stack (B, n+1, C, S, S)`. Returns the terms to log (`reseeded`,
        `split_trial`)."""
        r, rig, terms = self.cfg.reseed, self.rig, {}
        if r.every and step % r.every == 0 and progress < r.until and self.on_trial is None:
            with torch.no_grad():
                share, blame = self._fit(out, stack)  # (every rank re-seeds the same channels)
                on_trial = r.trial and progress >= r.trial_from
                before = self._state() if on_trial else None
                if r.source == "gain":  # the split gains, computed only when a split is due (reseed_dead_channels calls it)
                    def score():
                        gains = split_gains(out, stack, composite=rig.composite)  # (m,)
                        if self.world > 1:
                            import torch.distributed as dist

                            dist.all_reduce(gains)
                        return gains.cpu()
                else:
                    score = blame.cpu()
                pairs = reseed_dead_channels(rig, self.opt, share.cpu(), score, r.share, seed=self.cfg.seed * 7919 + step,
                                             avoid=self.avoid)
                if on_trial and pairs:
                    self.on_trial = {"pairs": pairs, "until": step + max(1, round(r.trial * r.every)), "state": before}
            if pairs and r.teach:
                self._teach(pairs, out, stack)  # from the source's region as it was before (its copy shares it now)
            if pairs:
                terms["reseeded"] = pairs
        if self.on_trial is not None and step >= self.on_trial["until"]:
            terms["split_trial"] = self._judge(out, stack)
        return terms

    def _teach(self, pairs: list, out, stack) -> None:
        """Teach the copies of `pairs` the far half of their source's region on this step's batch."""
        with torch.no_grad():
            target, where = split_targets(out.weights, procedure.bind_foreground(stack), pairs)
        with torch.enable_grad():
            teach_split(self.rig.net_a, stack[:, 0], target, where, [d for d, _ in pairs], self.cfg.reseed.teach)
        if self.world > 1:  # each rank taught the copies on its own batch: they go on with the mean (the other rows are equal)
            import torch.distributed as dist

            with torch.no_grad():
                for param in (self.rig.net_a.weights_out.weight, self.rig.net_a.weights_out.bias):
                    dist.all_reduce(param)
                    param /= self.world

    def _judge(self, out, stack) -> dict:
        """The trial's verdict: every split whose copy and source still win `share` is kept; the failed ones' channels go
        back to before the event (the whole event, where all failed), and their sources are avoided."""
        trial, share_min = self.on_trial, self.cfg.reseed.share
        with torch.no_grad():
            share, _ = self._fit(out, stack)
        failed = [(d, k) for d, k in trial["pairs"] if min(float(share[d]), float(share[k])) < share_min]
        partial = 0 < len(failed) < len(trial["pairs"])
        if partial:  # the failed splits' channels go back, the event's other splits stay (and clear the avoided sources)
            restore_channels(self.rig, self.opt, trial["state"], [j for pair in failed for j in pair])
            self.avoid = {k for _, k in failed}
        elif failed:
            self.rig.load_state_dict(trial["state"][0])
            self.opt.load_state_dict(trial["state"][1])
            self.avoid |= {k for _, k in failed}
        else:
            self.avoid.clear()
        self.on_trial = None
        return {"pairs": trial["pairs"], "shares": [[float(share[d]), float(share[k])] for d, k in trial["pairs"]],
                "kept": not failed, "undone": [list(pair) for pair in failed] if partial else None}
