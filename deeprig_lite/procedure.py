"""Procedure A (Fig. 3-12): Network A on the bind image, Network B on the whole stack, the Eq. 3.2
renderer (Fig. 3-11) — and the loss of one training iteration with the regularisation of §3.3.5
(Fig. 3-13), Eq. 3.3.

The data path, top to bottom, is `procedure_a`. With a mask head (§3.3.2) the bind image is split
into a character layer (bind · mask), which is skinned, and a background; the skinned layer is
composited over a background estimate (the per-pixel median of the input stack, our choice: the
thesis does not say how a masked output meets a target that has a background).

Regularisation, selectable (`regularizer`):
- "thesis": as written — run Procedure A on the input stack (Stack A, Weights A) and on n+1 copies
  of the bind image (Stack B, Weights B), append Weights A to Stack A and Weights B to the reference
  stack, L2. Network A sees only the bind image in both runs, so for a deterministic Network A,
  Weights A == Weights B and the term is **exactly zero** (and Stack B never enters the loss).
- "identity": reading (a) — Stack B must reproduce the bind copies, which ties Network B's output
  to the identity when nothing moved.
- "equivariance": reading (b) — Network A's weights of a slightly moved bind image must equal the
  moved weights of the bind image.
- "none".
"""

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from . import skinning, transforms

REGULARIZERS = ("none", "thesis", "identity", "equivariance")


@dataclass
class ProcedureOutput:
    output: torch.Tensor  # (B, n, C, S, S) the output stack
    weights: torch.Tensor  # (B, m, S, S) attachment weights
    tinv: torch.Tensor  # (B, n, m, 2, 3) inverse transforms (pixels)
    mask: torch.Tensor | None = None  # (B, 1, S, S) when Network A has a mask head
    tinv_net: torch.Tensor | None = None  # (B, n, m, 2, 3) Network B's own transforms when `tinv` was refined


def _check_stack(stack: torch.Tensor) -> None:
    if stack.ndim != 5:
        raise ValueError(f"input stack must be (B, n+1, C, S, S) with the bind image first, got {tuple(stack.shape)}")
    if not torch.isfinite(stack).all():
        raise ValueError("input stack contains non-finite values")


def labels(weights: torch.Tensor) -> torch.Tensor:
    """Each pixel's largest channel (the first of ties): `(B, m, S, S)` -> `(B, S, S)`. The same as `weights.argmax(1)`, which took
    26 ms against 5 ms on the CPU at (32, 15, 64, 64) (torch 2.13, two threads)."""
    return weights.max(1).indices


def hard_weights(weights: torch.Tensor) -> torch.Tensor:
    """One-hot of each pixel's largest channel: `(B, m, S, S)` -> `(B, m, S, S)` of 0 and 1."""
    return F.one_hot(labels(weights), weights.shape[1]).permute(0, 3, 1, 2).to(weights.dtype)


def channel_centres(weights: torch.Tensor) -> torch.Tensor:
    """The weighted centre of each channel `(B, m, S, S)` -> `(B, m, 2)` pixel (x, y)."""
    H, W = weights.shape[-2:]
    grid = transforms.pixel_grid(H, W, dtype=weights.dtype, device=weights.device)  # (S, S, 2)
    return torch.einsum("bmhw,hwc->bmc", weights, grid) / weights.sum((2, 3))[..., None].clamp_min(1e-6)


def refine_transforms(bind: torch.Tensor, weights: torch.Tensor, tinv: torch.Tensor, targets: torch.Tensor, steps: int,
                      lr: float = 0.02, composite: str = "sum", free: torch.Tensor | None = None) -> torch.Tensor:
    """Analysis by synthesis (our addition): correct Network B's inverse transforms per sample by
    `steps` Adam steps on the reconstruction error, the weights held fixed.

    Each joint's correction is a small rigid motion in the bind image, a turn δθ about the centre of
    the channel's weights and a shift δt (normalised units, so `lr` is in radians and half-images):
    `T⁻¹_ref = C(δ) ∘ T⁻¹`. bind `(B, C, S, S)`, weights `(B, m, S, S)`, tinv `(B, n, m, 2, 3)`,
    targets `(B, n, C, S, S)` -> `(B, n, m, 2, 3)`: the correction carries no gradient, `tinv`'s
    own gradient passes through (the loss at the refined transforms trains both networks). bind and
    weights may have a batch of 1, shared by all B samples (`skinning.render_eq32`).
    free `(B, m)` bool: only these joints are corrected (None: all)."""
    if steps < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    if steps == 0:
        return tinv
    B, (H, W) = tinv.shape[0], weights.shape[-2:]
    w, t0 = weights.detach(), tinv.detach()
    centre = channel_centres(w)[:, None].expand(*tinv.shape[:3], 2)  # (B, n, m, 2)
    half = torch.tensor([W / 2, H / 2], dtype=w.dtype, device=w.device)

    def correction(d):  # d (B, n, m, 3) -> (B, n, m, 2, 3) pixels
        if free is not None:
            d = d * free[:, None, :, None].to(d.dtype)
        shift = d[..., 1:] * half
        return transforms.compose(transforms.rigid(torch.zeros_like(d[..., 0]), shift[..., 0], shift[..., 1]),
                                  transforms.rotation_about(d[..., 0], centre))

    delta = torch.zeros(*tinv.shape[:3], 3, dtype=w.dtype, device=w.device, requires_grad=True)
    opt = torch.optim.Adam([delta], lr=lr)
    with torch.enable_grad():
        for _ in range(steps):
            out = skinning.render_eq32(bind.detach(), w, transforms.compose(correction(delta), t0), check=False, composite=composite)
            err = (out - targets).square().sum() / B  # a sum, so that Adam's epsilon stays far below the gradients
            opt.zero_grad()
            err.backward()
            opt.step()
    return transforms.compose(correction(delta.detach()), tinv)


def gumbel_sample(weights: torch.Tensor, tau: float, generator=None) -> torch.Tensor:
    """A Gumbel-softmax sample `(B, m, S, S)` of per-pixel channel probabilities `weights (B, m, S, S)`
    at temperature `tau`, drawn independently at every pixel (differentiable in the weights)."""
    u = torch.rand(weights.shape, generator=generator).to(weights) if generator is not None else torch.rand_like(weights)
    gumbel = -torch.log(-torch.log(u.clamp(1e-9, 1 - 1e-9)))  # (B, m, S, S)
    return torch.softmax((weights.clamp_min(1e-9).log() + gumbel) / tau, 1)


def procedure_a(net_a, net_b, stack: torch.Tensor, hints: torch.Tensor | None = None, layout: str = "stacked",
                composite: str = "sum", hard: bool = False, refine: int = 0, refine_lr: float = 0.02,
                refine_detach: bool = False, sample: float = 0.0, generator=None) -> ProcedureOutput:
    """Procedure A (Fig. 3-12): `stack (B, n+1, C, S, S)` (bind image first, premultiplied) ->
    output stack `(B, n, C, S, S)`, weights `(B, m, S, S)`, tinv, and the mask if any.
    composite: how the moved layers combine (`skinning.render_eq32`: "sum" is Eq. 3.2).
    hard: render with each pixel wholly in its largest channel (one-hot argmax), with the soft
    weights' gradient (straight-through estimator); the returned weights stay soft (our addition).
    sample > 0: render with a Gumbel-softmax sample of the weights at that temperature, drawn per
    pixel (Jang et al. 2017): two channels sharing pixels at half weight each render as a random
    speckle of their two transforms instead of their average, so sharing no longer averages Network
    B's errors away; the returned weights stay as Network A gave them (our addition).
    refine: correct Network B's transforms by that many steps through the renderer first
    (`refine_transforms`; the returned tinv is the corrected one, `tinv_net` Network B's own; with
    `refine_detach` the output carries no gradient to Network B; our addition)."""
    _check_stack(stack)
    bind = stack[:, 0]  # (B, C, S, S)
    B = bind.shape[0]
    shared = hints is None and B > 1 and torch.equal(bind, bind[:1].expand_as(bind))
    if shared:
        # one character's bind image in every sample (the per-character regime): Network A runs once, and the
        # renderer masks and samples its layers once (skinning.render_eq32 with a batch of 1); the expanded
        # weights carry the same values and the same gradient (the sum over the batch) as B runs would
        a = net_a(bind[:1])
    else:
        a = net_a(bind, hints) if hints is not None else net_a(bind)  # Network A: the attachment weights
    weights, mask = a if isinstance(a, tuple) else (a, None)
    tinv = net_b(stack)  # Network B: (B, n, m, 2, 3)
    w = hard_weights(weights) + weights - weights.detach() if hard else weights  # straight-through
    if sample > 0:  # (a sample per sample of the batch)
        w = gumbel_sample(w.expand(B, *w.shape[1:]), sample, generator)
    src = bind[:1] if shared else bind  # (B or 1, C, S, S): the renderer takes one character's bind image once
    if refine:
        if mask is not None:
            raise ValueError("refine does not support Network A's mask head")
        tinv_net, tinv = tinv, refine_transforms(src, w, tinv, stack[:, 1:], refine, refine_lr, composite)
        if refine_detach:
            tinv = tinv.detach()
    if mask is None:
        output = skinning.render_eq32(src, w, tinv, layout=layout, check=False, composite=composite)  # Eq. 3.2
    else:
        layer = torch.cat([src[:, :3] * mask, mask], 1)  # the character: colour and coverage
        moved = skinning.render_eq32(layer, w, tinv, layout=layout, check=False, composite=composite)  # (B, n, 4, S, S)
        background = stack.median(dim=1).values[:, None]  # (B, 1, C, S, S) static-background estimate
        colour = moved[:, :, :3] + (1 - moved[:, :, 3:4]) * background[:, :, :3]
        output = torch.cat([colour, background[:, :, 3:].expand_as(moved[:, :, 3:])], 2) if stack.shape[2] == 4 else colour
    if shared:
        weights, mask = weights.expand(B, *weights.shape[1:]), mask.expand(B, *mask.shape[1:]) if mask is not None else None
    return ProcedureOutput(output, weights, tinv, mask, tinv_net if refine else None)


def l2(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Eq. 3.3: mean squared error."""
    return (x - y).square().mean()


def random_small_motion(B: int, S: int, max_angle: float = 0.15, max_shift: float = 0.06, generator=None, device=None):
    """Small random rigid motions about the image centre `(B, 2, 3)` in pixels (for equivariance)."""
    u = lambda: 2 * torch.rand(B, generator=generator) - 1
    theta, dx, dy = max_angle * u(), max_shift * S * u(), max_shift * S * u()
    centre = torch.full((B, 2), (S - 1) / 2)
    T = transforms.compose(transforms.rigid(torch.zeros(B), dx, dy), transforms.rotation_about(theta, centre))
    return T.to(device) if device is not None else T


def warp_image(img: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    """Move image content by pixel transforms `T (B, 2, 3)`: out(v) = img(T⁻¹ v). `(B, C, S, S)`."""
    B, C, H, W = img.shape
    theta = transforms.to_normalized(transforms.invert(T), H, W).to(img.dtype)
    grid = F.affine_grid(theta, [B, C, H, W], align_corners=False)
    return F.grid_sample(img, grid, align_corners=False)


def gaussian_blur(x: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian blur of `(..., C, H, W)` images (zero padding); identity for sigma <= 0.3."""
    if sigma <= 0.3:
        return x
    r = max(1, int(math.ceil(2.5 * sigma)))
    k = torch.exp(-torch.arange(-r, r + 1, dtype=x.dtype, device=x.device).square() / (2 * sigma**2))
    k = k / k.sum()
    shape = x.shape
    y = x.reshape(-1, 1, *shape[-2:])
    y = F.conv2d(F.pad(y, (r, r, 0, 0)), k.view(1, 1, 1, -1))
    y = F.conv2d(F.pad(y, (0, 0, r, r)), k.view(1, 1, -1, 1))
    return y.reshape(shape)


def straight_colours(bind: torch.Tensor) -> torch.Tensor:
    """The straight (not premultiplied) colours of bind images `(B, 4, S, S)` -> `(B, 3, S, S)`."""
    return bind[:, :3] / bind[:, 3:4].clamp_min(1e-3)


def bind_foreground(stack: torch.Tensor) -> torch.Tensor:
    """The bind image's coverage `(B, 1, S, S)`: its alpha for RGBA stacks, ones for opaque ones."""
    return stack[:, 0, 3:4] if stack.shape[2] == 4 else torch.ones_like(stack[:, 0, :1])


def weight_entropy(weights: torch.Tensor, fg: torch.Tensor) -> torch.Tensor:
    """Mean per-pixel entropy −Σ_j w_j log w_j of `weights (B, m, S, S)` over the foreground `fg (B, 1, S, S)`:
    0 where every pixel belongs to one channel, log m where it is shared by all."""
    h = -(weights * weights.clamp_min(1e-8).log()).sum(1, keepdim=True)  # (B, 1, S, S)
    return (h * fg).sum() / fg.sum().clamp_min(1.0)


def edge_aware_smoothness(weights: torch.Tensor, image: torch.Tensor, sigma: float = 0.1) -> torch.Tensor:
    """Σ over neighbouring pixel pairs p, q inside the character of exp(−|I_p − I_q|² / 2σ²) · |w_p − w_q|²,
    per character pixel: the weights may change where the bind image changes (a part's edge) and
    are pushed to stay constant where it does not (the pairwise term of CRF losses for weakly
    supervised segmentation, Tang et al. 2018; our addition). weights `(B, m, S, S)`, image
    `(B, C, S, S)` (RGBA premultiplied: coverage is part of the colour distance)."""
    fg = bind_foreground(image[:, None])[:, 0] > 0.5  # (B, S, S)
    total = weights.new_zeros(())
    for dy, dx in ((0, 1), (1, 0)):
        H, W = image.shape[-2] - dy, image.shape[-1] - dx
        d_img = (image[..., dy:, dx:] - image[..., :H, :W]).square().sum(1)  # (B, H, W)
        d_w = (weights[..., dy:, dx:] - weights[..., :H, :W]).square().sum(1)
        both = fg[..., dy:, dx:] & fg[..., :H, :W]
        total = total + (torch.exp(-d_img / (2 * sigma**2)) * d_w * both).sum()
    return total / fg.sum().clamp_min(1)


def keypoint_equivariance(net_b, images: torch.Tensor, generator=None) -> torch.Tensor:
    """FOMM's equivariance constraint for the keypoint design of Network B (our addition): move each
    image by a small random rigid motion T; its keypoints must move by T and its orientations turn
    by T's angle. images `(N, C, S, S)` -> `mean |kp(T·I) − T(kp(I))|² + mean (1 − cos(φ(T·I) − φ(I) − θ_T))`
    (keypoints in normalised units; Network B's keypoint grid is wider than them by 1 / (1 − 1/h), so
    the constraint holds up to that scale)."""
    if not hasattr(net_b, "keypoints"):
        raise ValueError("keypoint equivariance needs the keypoint design of Network B (b_design='keypoints')")
    N, C, H, W = images.shape
    T = random_small_motion(N, H, generator=generator, device=images.device)  # (N, 2, 3) pixels
    kp, ang, _ = net_b.keypoints(images)  # (N, m, 2), (N, m)
    kp_m, ang_m, _ = net_b.keypoints(warp_image(images, T))
    Tn = transforms.to_normalized(T, H, W).to(images.dtype)  # (N, 2, 3)
    moved = torch.einsum("nij,nmj->nmi", Tn[:, :, :2], kp) + Tn[:, None, :, 2]  # (N, m, 2) where the keypoints went
    theta = torch.atan2(T[:, 1, 0], T[:, 0, 0]).to(images.dtype)[:, None]  # (N, 1)
    return (kp_m - moved).square().sum(-1).mean() + (1 - torch.cos(ang_m - ang - theta)).mean()


def keypoint_pivot_tie(net_b, bind: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Keypoints on their channels (our addition, after motion co-segmentation, Siarohin et al. 2020,
    where a part moves about its segment's centre): the mean squared distance, in normalised units,
    between each joint's keypoint in the bind image `(B, C, S, S)` and the centre of its channel of
    `weights (B, m, S, S)` (detached: only Network B is pulled), weighted by the channels' shares.
    The keypoint design turns each part about its keypoint, so a keypoint off its part turns the
    part's pixels through a longer arm: an angle error costs more."""
    if not hasattr(net_b, "keypoints"):
        raise ValueError("the keypoint-pivot tie needs the keypoint design of Network B (b_design='keypoints')")
    w = weights.detach() * bind_foreground(bind[:, None])  # (B, m, S, S)
    B, m, H, W = w.shape
    kp, _, _ = net_b.keypoints(bind)  # (B, m, 2)
    size = torch.tensor([W, H], dtype=w.dtype, device=w.device)
    centre = (2 * channel_centres(w) + 1) / size - 1  # (B, m, 2) normalised (align_corners=False)
    mass = w.sum((2, 3))  # (B, m)
    share = mass / mass.sum(1, keepdim=True).clamp_min(1e-6)
    return ((kp - centre).square().sum(-1) * share).sum(1).mean()


def forward_warp_error(bind: torch.Tensor, weights: torch.Tensor, tinv: torch.Tensor, targets: torch.Tensor,
                       size: int = 0) -> torch.Tensor:
    """Each bind pixel carried forward by each joint's transform, compared with the target there:
    `mean over (B, n, C, S, S) of Σ_j w_j(p) · |target(T_j p) − bind(p)|²`, inside the character.

    A mixture-of-experts loss (Jacobs et al. 1991) beside Eq. 3.2's mixture: the renderer's L2 lets
    channels cooperate (a blend of transforms can stand in for a missing part), this term makes them
    compete — a pixel lowers it only by moving its weight to the one transform that carries it onto
    the matching colour and coverage, and each transform is pulled to register its own pixels.
    bind `(B, C, S, S)`, weights `(B, m, S, S)`, tinv `(B, n, m, 2, 3)` (target -> bind, pixels),
    targets `(B, n, C, S, S)` -> scalar. `size` > 0 and < S: computed on images average-pooled to
    that side (the transforms in normalised units carry over; 6x cheaper at 64² -> 32²) (our addition)."""
    B, m, H, W = weights.shape
    n, C = targets.shape[1], targets.shape[2]
    theta = transforms.to_normalized(transforms.invert(tinv), H, W).reshape(B * n * m, 2, 3).to(bind.dtype)  # bind -> target
    if 0 < size < H:
        k = H // size
        bind, weights = F.avg_pool2d(bind, k), F.avg_pool2d(weights, k)  # (B, C, s, s), (B, m, s, s)
        targets = F.avg_pool2d(targets.flatten(0, 1), k).unflatten(0, (B, n))  # (B, n, C, s, s)
        H, W = bind.shape[-2:]
    # the joints stacked along the grid's height: each target is read once for all m (skinning's "stacked" layout)
    grid = F.affine_grid(theta, [B * n * m, C, H, W], align_corners=False).view(B * n, m * H, W, 2)
    landed = F.grid_sample(targets.reshape(B * n, C, H, W), grid, align_corners=False)  # (B*n, C, m*s, s): target(T_j p)
    landed = landed.view(B, n, C, m, H, W).transpose(2, 3)  # (B, n, m, C, s, s)
    cost = (landed - bind[:, None, None]).square().sum(3)  # (B, n, m, s, s)
    fg = bind_foreground(bind[:, None])  # (B, 1, s, s)
    return (cost * (weights * fg)[:, None]).sum(2).mean() / C


def channel_adjacency(weights: torch.Tensor, fg: torch.Tensor) -> torch.Tensor:
    """Which channels share a boundary: `(B, m, S, S)`, fg `(B, 1, S, S)` -> `(B, m, m)`, a_ij the
    number of pixels that channel i wins (argmax, inside the character: fg > 0.5) next to one that j
    wins (3×3 neighbourhood), symmetrised, zero on the diagonal, divided by its total per sample.
    Read off the argmax, so a channel's small weight spread over the character joins nothing; no gradient."""
    with torch.no_grad():
        hard = hard_weights(weights) * (fg > 0.5)  # (B, m, S, S)
        a = torch.einsum("bihw,bjhw->bij", hard, F.max_pool2d(hard, 3, stride=1, padding=1))  # (B, m, m)
        a = (a + a.transpose(1, 2)) * (1 - torch.eye(a.shape[1], dtype=a.dtype, device=a.device))
        return a / a.sum((1, 2), keepdim=True).clamp_min(1e-12)


def articulation_error(tinv: torch.Tensor, adjacency: torch.Tensor, size: int, eps: float = 1e-2) -> torch.Tensor:
    """How far neighbouring channels' motions are from turning about a shared joint (our addition).

    Two rigid parts joined at a joint c (a bind-pose point) carry it to the same place in every
    target: `T_i c = T_j c` for all n targets, so their relative motion turns about a fixed point that
    is the same in every pose. For every pair (i, j), c is solved in closed form by least squares over
    the targets (`Σ_t |(A_i − A_j) c + (b_i − b_j)|²`, A, b the forward transforms in normalised
    units, `eps` a ridge for pairs that barely turn), and the residual left is the pair's error; the
    pairs are weighted by `adjacency (B, m, m)` (`channel_adjacency`: the channels that share a
    boundary). A transform that is a compromise between two parts (a channel straddling a joint) does
    not articulate with its neighbours; the true parts' transforms do (zero). Measured (results/rig_quality.md,
    round 8): Network B's learned transforms are nearly articulated already, and as a training term it lost.
    tinv `(B, n, m, 2, 3)` (target -> bind, pixels) of `size`² images -> scalar, in squared half-images."""
    fwd = transforms.to_normalized(transforms.invert(tinv), size, size)  # (B, n, m, 2, 3) bind -> target
    A, b = fwd[..., :2], fwd[..., 2]  # (B, n, m, 2, 2), (B, n, m, 2)
    dA = A[:, :, :, None] - A[:, :, None, :]  # (B, n, m, m, 2, 2)
    db = b[:, :, :, None] - b[:, :, None, :]  # (B, n, m, m, 2)
    M = (dA.transpose(-1, -2) @ dA).sum(1) + eps * torch.eye(2, dtype=tinv.dtype, device=tinv.device)  # (B, m, m, 2, 2)
    v = (dA.transpose(-1, -2) @ db[..., None]).sum(1)  # (B, m, m, 2, 1)
    c = -torch.linalg.solve(M, v)  # (B, m, m, 2, 1) the joint each pair turns about
    r = ((dA @ c[:, None]).squeeze(-1) + db).square().sum(-1).mean(1)  # (B, m, m)
    return (r * adjacency).sum((1, 2)).mean()


def training_loss(net_a, net_b, stack: torch.Tensor, regularizer: str = "none", reg_weight: float = 1.0,
                  hints=None, generator=None, blur: float = 0.0, usage: float = 0.0, usage_floor: float = 0.0, sharpen: float = 0.0,
                  composite: str = "sum", hard: bool = False, edge_smooth: float = 0.0, edge_sigma: float = 0.1,
                  b_equivariance: float = 0.0, refine: int = 0, refine_lr: float = 0.02, distill: float = 0.0,
                  refine_b: str = "refined", b_pivot: float = 0.0, forward_fit: float = 0.0,
                  forward_size: int = 0, articulate: float = 0.0, sample: float = 0.0) -> tuple:
    """The loss of one training iteration (Fig. 3-13, Eq. 3.3).

    `blur` > 0 compares output and targets after a Gaussian blur of that sigma (pixels): a
    coarse-to-fine loss that still has a gradient when a part landed far from its target.
    `usage` > 0 adds `usage · Σ_j relu(f − share_j)`, share_j being channel j's share of the
    character's weight mass and f `usage_floor` (0: 1/(2m)): a floor that keeps channels from dying
    (our addition).
    `sharpen` > 0 adds `sharpen · weight_entropy`: pixels are pushed to belong to one channel, so a
    smooth blend can no longer stand in for a missing part (our addition).
    `refine` > 0 renders with Network B's transforms corrected per sample by that many steps
    through the renderer (`refine_transforms`), and `distill` > 0 adds `distill · |T⁻¹_B − T⁻¹_ref|²`
    (normalised units, the refined side detached), so Network B learns to predict what refinement
    finds (analysis by synthesis; our addition). `refine_b` says what trains Network B then:
    "refined" (the loss at the refined transforms, through the correction) or "own" (Network A
    learns from the refined render, Network B from a second render with its own transforms and the
    weights detached). `b_pivot` > 0 adds `b_pivot · keypoint_pivot_tie`. `forward_fit` > 0 adds
    `forward_fit · forward_warp_error` on images pooled to `forward_size` (a competitive term).
    `articulate` > 0 adds `articulate · articulation_error` of Network B's transforms, the channels'
    adjacency read off the (detached) weights: neighbours must turn about a shared joint.
    `sample` > 0 renders a Gumbel-softmax sample of the weights (`procedure_a`).

    Returns `(loss, terms, out)`: the scalar to backpropagate, a dict of float terms
    (`recon`, `reg`), and the ProcedureOutput of the input stack."""
    if regularizer not in REGULARIZERS:
        raise ValueError(f"regularizer must be one of {REGULARIZERS}, got {regularizer!r}")
    if refine_b not in ("refined", "own"):
        raise ValueError(f"refine_b must be 'refined' or 'own', got {refine_b!r}")
    own = bool(refine) and refine_b == "own"
    out = procedure_a(net_a, net_b, stack, hints, composite=composite, hard=hard, refine=refine, refine_lr=refine_lr, refine_detach=own,
                      sample=sample, generator=generator)
    targets = stack[:, 1:]
    recon = l2(out.output, targets)
    fit = l2(gaussian_blur(out.output, blur), gaussian_blur(targets, blur)) if blur > 0.3 else recon
    if own:  # Network B's term: its own transforms, the weights fixed
        fit = fit + l2(skinning.render_eq32(stack[:, 0], out.weights.detach(), out.tinv_net, check=False, composite=composite), targets)
    reg = torch.zeros((), device=stack.device)
    loss = fit
    if regularizer == "thesis":
        copies = stack[:, :1].expand_as(stack)  # n+1 copies of the bind image
        out_b = procedure_a(net_a, net_b, copies, hints, composite=composite, hard=hard)
        reg = l2(out.weights, out_b.weights)  # Weights A against Weights B
        # Stack A ⊕ Weights A against the reference stack ⊕ Weights B, one L2, as Fig. 3-13 draws it
        loss = l2(torch.cat([out.output.flatten(1), out.weights.flatten(1)], 1),
                  torch.cat([targets.flatten(1), out_b.weights.flatten(1)], 1))
    elif regularizer == "identity":
        copies = stack[:, :1].expand_as(stack)
        out_b = procedure_a(net_a, net_b, copies, hints, composite=composite, hard=hard)
        reg = l2(out_b.output, copies[:, 1:])
    elif regularizer == "equivariance":
        S = stack.shape[-1]
        T = random_small_motion(stack.shape[0], S, generator=generator, device=stack.device)
        moved_bind = warp_image(stack[:, 0], T)
        a = net_a(moved_bind)
        w_moved = a[0] if isinstance(a, tuple) else a
        inside = moved_bind[:, 3:4] if stack.shape[2] == 4 else torch.ones_like(moved_bind[:, :1])
        reg = ((w_moved - warp_image(out.weights, T)).square() * inside).mean()
    if regularizer in ("identity", "equivariance"):
        loss = fit + reg_weight * reg
    fg = bind_foreground(stack)
    if usage > 0:
        mass = (out.weights * fg).sum((2, 3))  # (B, m)
        share = mass / mass.sum(1, keepdim=True).clamp_min(1e-6)
        floor = usage_floor or 0.5 / out.weights.shape[1]
        loss = loss + usage * F.relu(floor - share).sum(1).mean()
    if sharpen > 0:
        loss = loss + sharpen * weight_entropy(out.weights, fg)
    if edge_smooth > 0:
        loss = loss + edge_smooth * edge_aware_smoothness(out.weights, stack[:, 0], edge_sigma)
    if b_equivariance > 0:
        loss = loss + b_equivariance * keypoint_equivariance(net_b, stack.flatten(0, 1), generator)
    if b_pivot > 0:
        loss = loss + b_pivot * keypoint_pivot_tie(net_b, stack[:, 0], out.weights)
    if forward_fit > 0:
        loss = loss + forward_fit * forward_warp_error(stack[:, 0], out.weights, out.tinv, targets, forward_size)
    if articulate > 0:
        tinv = out.tinv if out.tinv_net is None else out.tinv_net
        loss = loss + articulate * articulation_error(tinv, channel_adjacency(out.weights.detach(), fg), stack.shape[-1])
    if distill > 0 and out.tinv_net is not None:
        H, W = stack.shape[-2:]
        gap = transforms.to_normalized(out.tinv_net, H, W) - transforms.to_normalized(out.tinv.detach(), H, W)  # (B, n, m, 2, 3)
        loss = loss + distill * gap.square().sum((-2, -1)).mean()
    return loss, {"recon": float(recon.detach()), "reg": float(reg.detach())}, out


__all__ = ["procedure_a", "training_loss", "forward_warp_error", "articulation_error", "channel_adjacency",
           "refine_transforms", "keypoint_pivot_tie", "channel_centres",
           "hard_weights", "gumbel_sample", "bind_foreground", "straight_colours", "weight_entropy", "edge_aware_smoothness",
           "keypoint_equivariance", "l2", "ProcedureOutput", "REGULARIZERS"]
