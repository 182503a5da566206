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

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from . import skinning, transforms

REGULARIZERS = ("none", "thesis", "identity", "equivariance")
_phase = torch.profiler.record_function  # names the parts of Procedure A for torch.profiler (benchmarks/profile_step.py)


@dataclass
class ProcedureOutput:
    output: torch.Tensor  # (B, n, C, S, S) the output stack
    weights: torch.Tensor  # (B, m, S, S) attachment weights
    tinv: torch.Tensor  # (B, n, m, 2, 3) inverse transforms (pixels)
    mask: torch.Tensor | None = None  # (B, 1, S, S) when Network A has a mask head


def _check_stack(stack: torch.Tensor) -> None:
    if stack.ndim != 5:
        raise ValueError(f"input stack must be (B, n+1, C, S, S) with the bind image first, got {tuple(stack.shape)}")
    if not torch.isfinite(stack).all():
        raise ValueError("input stack contains non-finite values")


def labels(weights: torch.Tensor) -> torch.Tensor:
    """Each pixel's largest channel (the first of ties): `(B, m, S, S)` -> `(B, S, S)`. The same as `weights.argmax(1)`, which took
    26 ms against 5 ms on the CPU at (32, 15, 64, 64) (torch 2.13, two threads)."""
    return weights.max(1).indices


def one_hot(labels: torch.Tensor, m: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """The hard weights of a labelling: `(B, S, S)` channel indices -> `(B, m, S, S)` of 0 and 1."""
    return F.one_hot(labels, m).permute(0, 3, 1, 2).to(dtype)


def hard_weights(weights: torch.Tensor) -> torch.Tensor:
    """One-hot of each pixel's largest channel: `(B, m, S, S)` -> `(B, m, S, S)` of 0 and 1."""
    return one_hot(labels(weights), weights.shape[1], weights.dtype)


def channel_centres(weights: torch.Tensor) -> torch.Tensor:
    """The weighted centre of each channel `(B, m, S, S)` -> `(B, m, 2)` pixel (x, y)."""
    H, W = weights.shape[-2:]
    grid = transforms.pixel_grid(H, W, dtype=weights.dtype, device=weights.device)  # (S, S, 2)
    return torch.einsum("bmhw,hwc->bmc", weights, grid) / weights.sum((2, 3))[..., None].clamp_min(1e-6)


def refine_transforms(bind: torch.Tensor, weights: torch.Tensor, tinv: torch.Tensor, targets: torch.Tensor, steps: int,
                      lr: float = 0.02, composite: str = "sum", free: torch.Tensor | None = None,
                      rest: torch.Tensor | None = None) -> torch.Tensor:
    """Analysis by synthesis: correct Network B's inverse transforms per sample by
    `steps` Adam steps on the reconstruction error, the weights held fixed.

    Each joint's correction is a small rigid motion in the bind image, a turn δθ about the centre of
    the channel's weights and a shift δt (normalised units, so `lr` is in radians and half-images):
    `T⁻¹_ref = C(δ) ∘ T⁻¹`. bind `(B, C, S, S)`, weights `(B, m, S, S)`, tinv `(B, n, m, 2, 3)`,
    targets `(B, n, C, S, S)` -> `(B, n, m, 2, 3)`: the correction carries no gradient, `tinv`'s
    own gradient passes through (the loss at the refined transforms trains both networks). bind and
    weights may have a batch of 1, shared by all B samples (`skinning.render_eq32`).
    free `(B, m)` bool: only these joints are corrected (None: all). `reseeding.split_gains` ranks splits with it.
    rest `(B, n, C, S, S)`: the moved layers of joints held fixed that `weights` and `tinv` leave out, as Eq. 3.2's sum
    (`skinning.render_eq32`'s `rest`): the same refinement as with those joints given and not free, without rendering
    them at every step."""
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
            out = skinning.render_eq32(bind.detach(), w, transforms.compose(correction(delta), t0), check=False, composite=composite,
                                       rest=rest)
            err = (out - targets).square().sum() / B  # a sum, so that Adam's epsilon stays far below the gradients
            opt.zero_grad()
            err.backward()
            opt.step()
    return transforms.compose(correction(delta.detach()), tinv)


def procedure_a(net_a, net_b, stack: torch.Tensor, hints: torch.Tensor | None = None, layout: str = "stacked",
                composite: str = "sum") -> ProcedureOutput:
    """Procedure A (Fig. 3-12): `stack (B, n+1, C, S, S)` (bind image first, premultiplied) ->
    output stack `(B, n, C, S, S)`, weights `(B, m, S, S)`, tinv, and the mask if any.
    `net_a` is Network A, or any function of the bind images (and hints) that returns weights like it.
    composite: how the moved layers combine (`skinning.render_eq32`: "sum" is Eq. 3.2)."""
    _check_stack(stack)
    bind = stack[:, 0]  # (B, C, S, S)
    B = bind.shape[0]
    shared = hints is None and B > 1 and torch.equal(bind, bind[:1].expand_as(bind))
    with _phase("network A"):
        if shared:
            # one character's bind image in every sample (the per-character regime): Network A runs once, and the
            # renderer masks and samples its layers once (skinning.render_eq32 with a batch of 1); the expanded
            # weights carry the same values and the same gradient (the sum over the batch) as B runs would
            a = net_a(bind[:1])
        else:
            a = net_a(bind, hints) if hints is not None else net_a(bind)  # Network A: the attachment weights
    w, mask = a if isinstance(a, tuple) else (a, None)
    with _phase("network B"):
        tinv = net_b(stack)  # Network B: (B, n, m, 2, 3)
    src = bind[:1] if shared else bind  # (B or 1, C, S, S): the renderer takes one character's bind image once
    if mask is None:
        with _phase("renderer"):
            output = skinning.render_eq32(src, w, tinv, layout=layout, check=False, composite=composite)  # Eq. 3.2
    else:
        layer = torch.cat([src[:, :3] * mask, mask], 1)  # the character: colour and coverage
        moved = skinning.render_eq32(layer, w, tinv, layout=layout, check=False, composite=composite)  # (B, n, 4, S, S)
        background = stack.median(dim=1).values[:, None]  # (B, 1, C, S, S) static-background estimate
        colour = moved[:, :, :3] + (1 - moved[:, :, 3:4]) * background[:, :, :3]
        output = torch.cat([colour, background[:, :, 3:].expand_as(moved[:, :, 3:])], 2) if stack.shape[2] == 4 else colour
    weights = w
    if shared:
        weights, mask = weights.expand(B, *weights.shape[1:]), mask.expand(B, *mask.shape[1:]) if mask is not None else None
    return ProcedureOutput(output, weights, tinv, mask)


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


def straight_colours(bind: torch.Tensor) -> torch.Tensor:
    """The straight (not premultiplied) colours of bind images `(B, 4, S, S)` -> `(B, 3, S, S)`."""
    return bind[:, :3] / bind[:, 3:4].clamp_min(1e-3)


def bind_foreground(stack: torch.Tensor) -> torch.Tensor:
    """The bind image's coverage `(B, 1, S, S)`: its alpha for RGBA stacks, ones for opaque ones."""
    return stack[:, 0, 3:4] if stack.shape[2] == 4 else torch.ones_like(stack[:, 0, :1])


def training_loss(net_a, net_b, stack: torch.Tensor, regularizer: str = "none", hints=None, generator=None,
                  composite: str = "sum", layout: str = "sparse") -> tuple:
    """The loss of one training iteration (Fig. 3-13, Eq. 3.3): the L2 of Procedure A's output stack against the targets,
    with the regularisation of §3.3.5 in the reading `regularizer` (module docstring; "identity" and "equivariance" add
    their term with weight 1; `generator` draws the equivariance's small motions). `layout`: the renderer's
    (`skinning.render_eq32`); training renders "sparse", skipping layer values below `skinning.SPARSE_BELOW` (per
    character 1.8x the steps a minute at one thread, 1.3x at two; results/benchmarks.md), while evaluation and the events
    render exactly.

    Returns `(loss, terms, out)`: the scalar to backpropagate, a dict of float terms
    (`recon`, `reg`), and the ProcedureOutput of the input stack."""
    if regularizer not in REGULARIZERS:
        raise ValueError(f"regularizer must be one of {REGULARIZERS}, got {regularizer!r}")
    out = procedure_a(net_a, net_b, stack, hints, layout, composite)
    targets = stack[:, 1:]
    recon = l2(out.output, targets)
    reg = torch.zeros((), device=stack.device)
    loss = recon
    if regularizer == "thesis":
        copies = stack[:, :1].expand_as(stack)  # n+1 copies of the bind image
        out_b = procedure_a(net_a, net_b, copies, hints, layout, composite)
        reg = l2(out.weights, out_b.weights)  # Weights A against Weights B
        # Stack A ⊕ Weights A against the reference stack ⊕ Weights B, one L2, as Fig. 3-13 draws it
        loss = l2(torch.cat([out.output.flatten(1), out.weights.flatten(1)], 1),
                  torch.cat([targets.flatten(1), out_b.weights.flatten(1)], 1))
    elif regularizer == "identity":
        copies = stack[:, :1].expand_as(stack)
        out_b = procedure_a(net_a, net_b, copies, hints, layout, composite)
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
        loss = recon + reg
    return loss, {"recon": float(recon.detach()), "reg": float(reg.detach())}, out


__all__ = ["procedure_a", "training_loss", "refine_transforms", "channel_centres", "labels", "hard_weights",
           "bind_foreground", "straight_colours", "l2", "random_small_motion", "warp_image", "ProcedureOutput", "REGULARIZERS"]
