"""Skinning: exact linear blend skinning (Eq. 2.1), the thesis's differentiable approximation (Eq. 3.2,
Fig. 3-11) and 2D dual-quaternion (dual complex number) skinning (§5.2), for points and for images.

Images are float tensors `(B, C, H, W)` in [0, 1] with **premultiplied** alpha when C = 4 (colour
already multiplied by alpha), so that every linear operation here — masking, bilinear sampling,
splatting, summing layers — is correct at soft edges; `viz` converts back for display.
Transforms are pixel-space `(…, 2, 3)` maps (see `transforms`): `T` maps bind pixels to posed
pixels, `tinv = T⁻¹` maps posed pixels back to the bind pose.

Names follow the thesis: `bind (B, C, H, W)` the bind image, `weights (B, m, H, W)` the attachment
weights (one channel per joint, defined on the bind image), `T`/`tinv (B, n, m, 2, 3)` one transform
per target pose and joint, the output stack `(B, n, C, H, W)`.
"""

import functools
import math

import torch
import torch.nn.functional as F

from . import transforms

# --------------------------------------------------------------------------------------------------
# input checks: errors name the offending shape or value


def _check_image(bind: torch.Tensor, name: str = "bind") -> None:
    if not isinstance(bind, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(bind).__name__}")
    if bind.ndim != 4:
        raise ValueError(f"{name} must be (B, C, H, W), got shape {tuple(bind.shape)}")


def _check_inputs(bind: torch.Tensor, weights: torch.Tensor, T: torch.Tensor, tname: str, shared: bool = False) -> None:
    """`shared`: bind and weights may also have a batch of 1, shared by all of T's samples."""
    _check_image(bind)
    if not isinstance(weights, torch.Tensor) or weights.ndim != 4:
        shape = tuple(weights.shape) if isinstance(weights, torch.Tensor) else type(weights).__name__
        raise ValueError(f"weights must be (B, m, H, W), got {shape}")
    if not isinstance(T, torch.Tensor) or T.ndim != 5 or T.shape[-2:] != (2, 3):
        shape = tuple(T.shape) if isinstance(T, torch.Tensor) else type(T).__name__
        raise ValueError(f"{tname} must be (B, n, m, 2, 3), got {shape}")
    B, C, H, W = bind.shape
    same = weights.shape[0] == B and T.shape[0] == B
    if not (same or (shared and {B, weights.shape[0]} <= {1, T.shape[0]})):
        one = " (bind and weights may also have a batch of 1, shared by all of them)" if shared else ""
        raise ValueError(f"batch sizes differ: bind {B}, weights {weights.shape[0]}, {tname} {T.shape[0]}{one}")
    if weights.shape[-2:] != (H, W):
        raise ValueError(f"weights are {tuple(weights.shape[-2:])} pixels but bind is {(H, W)}")
    if T.shape[2] != weights.shape[1]:
        raise ValueError(f"{tname} has m = {T.shape[2]} joints but weights have m = {weights.shape[1]} channels")
    for name, t in (("bind", bind), ("weights", weights), (tname, T)):
        if not torch.isfinite(t).all():
            raise ValueError(f"{name} contains non-finite values (NaN or inf)")


# --------------------------------------------------------------------------------------------------
# points


def lbs_points(points: torch.Tensor, weights: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    """Eq. 2.1 on points: `v' = (Σ_j w_ij T_j) v`.

    points `(..., N, 2)` pixels, weights `(..., N, m)`, T `(..., m, 2, 3)` -> `(..., N, 2)`."""
    if points.shape[-1] != 2 or weights.shape[-2] != points.shape[-2]:
        raise ValueError(f"points (..., N, 2) and weights (..., N, m) disagree: {tuple(points.shape)}, {tuple(weights.shape)}")
    if T.shape[-3] != weights.shape[-1] or T.shape[-2:] != (2, 3):
        raise ValueError(f"T must be (..., m={weights.shape[-1]}, 2, 3), got {tuple(T.shape)}")
    M = torch.einsum("...nm,...mij->...nij", weights, T)  # (..., N, 2, 3) blended matrices
    return (M[..., :2] @ points.unsqueeze(-1)).squeeze(-1) + M[..., 2]


def _dual_complex(T: torch.Tensor):
    """Rigid `(…, 2, 3)` -> unit dual complex numbers: real part r = e^{iθ/2} as (cos, sin) and dual
    part d = ½ t r̄, both `(…, 2)`, so that the motion is z ↦ r² z + 2 d r (complex numbers).
    Scale and skew in T are dropped (DQS is for rigid transforms)."""
    theta = torch.atan2(T[..., 1, 0], T[..., 0, 0])
    r = torch.stack([torch.cos(theta / 2), torch.sin(theta / 2)], -1)
    tx, ty = T[..., 0, 2], T[..., 1, 2]
    d = 0.5 * torch.stack([tx * r[..., 0] + ty * r[..., 1], ty * r[..., 0] - tx * r[..., 1]], -1)
    return r, d


def _dqs_apply(points: torch.Tensor, r: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """Apply blended (unnormalised) dual complex numbers `r, d (..., N, 2)` to `points (..., N, 2)`."""
    n2 = (r * r).sum(-1).clamp_min(1e-12)  # |r|²
    cos = (r[..., 0] ** 2 - r[..., 1] ** 2) / n2  # rotation = r² / |r|²
    sin = 2 * r[..., 0] * r[..., 1] / n2
    tx = 2 * (d[..., 0] * r[..., 0] - d[..., 1] * r[..., 1]) / n2  # t = 2 d r / |r|²
    ty = 2 * (d[..., 0] * r[..., 1] + d[..., 1] * r[..., 0]) / n2
    x, y = points[..., 0], points[..., 1]
    return torch.stack([cos * x - sin * y + tx, sin * x + cos * y + ty], -1)


def dqs_points(points: torch.Tensor, weights: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    """2D dual-quaternion skinning (dual complex numbers; thesis §5.2, Kavan et al.) on points.

    Blends the joints' unit dual complex numbers with the weights (each flipped into the hemisphere
    of the point's dominant joint), normalises, and applies the resulting rigid motion, so a bent
    limb keeps its width where LBS collapses it (Fig. 2-1).
    points `(..., N, 2)`, weights `(..., N, m)`, rigid T `(..., m, 2, 3)` -> `(..., N, 2)`."""
    if T.shape[-3] != weights.shape[-1] or T.shape[-2:] != (2, 3):
        raise ValueError(f"T must be (..., m={weights.shape[-1]}, 2, 3), got {tuple(T.shape)}")
    r, d = _dual_complex(T)  # (..., m, 2)
    dom = weights.argmax(-1)  # (..., N) dominant joint per point
    rdom = torch.gather(r.unsqueeze(-3).expand(*weights.shape, 2), -2, dom[..., None, None].expand(*dom.shape, 1, 2))
    sign = torch.where((r.unsqueeze(-3) * rdom).sum(-1) < 0, -1.0, 1.0).to(weights.dtype)  # (..., N, m)
    ws = weights * sign
    rb = torch.einsum("...nm,...mk->...nk", ws, r)  # (..., N, 2)
    db = torch.einsum("...nm,...mk->...nk", ws, d)
    return _dqs_apply(points, rb, db)


# --------------------------------------------------------------------------------------------------
# Eq. 3.2: the differentiable approximation used for training (Fig. 3-11)

COMPOSITES = ("sum", "normalized")
EQ32_LAYOUTS = ("loop", "stacked", "replicated", "sparse")
SPARSE_BELOW = 1e-3  # the "sparse" layout skips a layer where none of its pixels near a sample exceeds this
SPARSE_MAX_FILL = 0.3  # ... and renders "stacked" where more of the layers' pixels than this exceed it (as fast there)


@functools.lru_cache(maxsize=16)
def _base_grid(H: int, W: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """`(H·W, 3)`: every pixel centre's `(x, y, 1)` in `affine_grid`'s normalised space (align_corners=False)."""
    x = (2 * torch.arange(W, dtype=dtype, device=device) + 1) / W - 1
    y = (2 * torch.arange(H, dtype=dtype, device=device) + 1) / H - 1
    return torch.stack([x.expand(H, W), y[:, None].expand(H, W), torch.ones(H, W, dtype=dtype, device=device)], -1).reshape(H * W, 3)


def sampling_grid(theta: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """`F.affine_grid(theta, (N, ·, H, W), align_corners=False)` as one matrix product with a cached base
    grid: normalised `theta (N, 2, 3)` -> `(N, H, W, 2)`. (affine_grid builds its base grid anew at every
    call: with its batched products, ~17 % of a 64² training step, results/rig_quality.md round 13.) One
    `(2N, 3) @ (3, H·W)` product, not N batched `(H·W, 3) @ (3, 2)` ones: forward and backward 9.8 against
    16.4 ms at N = 480, 64² (the stacked renderer's grid of a batch of 8), 1.6 against 3.5 ms at 32²
    (benchmarks/bench_skinning.py)."""
    N = theta.shape[0]
    grid = torch.mm(theta.reshape(N * 2, 3), _base_grid(H, W, theta.dtype, theta.device).T)  # (2N, H·W)
    return grid.view(N, 2, H * W).transpose(1, 2).contiguous().view(N, H, W, 2)


def render_eq32(
    bind: torch.Tensor,
    weights: torch.Tensor,
    tinv: torch.Tensor,
    layout: str = "stacked",
    weights_at: str = "source",
    check: bool = True,
    composite: str = "sum",
    rest: torch.Tensor | None = None,
    sparse_below: float = SPARSE_BELOW,
) -> torch.Tensor:
    """Eq. 3.2 as the pipeline of Fig. 3-11 computes it: mask the bind image by each weight channel,
    warp each masked layer by `T_j⁻¹` with `grid_sample` (bilinear, zero outside), sum the layers.

        out_n(v) = Σ_j (A · w_j)(T_nj⁻¹ v)

    bind `(B, C, H, W)`, weights `(B, m, H, W)`, tinv `(B, n, m, 2, 3)` pixel-space inverse
    transforms -> output stack `(B, n, C, H, W)`. Differentiable in all three. bind and weights may
    have a batch of 1, shared by the B samples of tinv (one character in every sample, the
    per-character regime): the m layers are then masked and sampled from once, as one batch of 1
    with B·n poses.

    layout (same result, different speed; see benchmarks/bench_skinning.py):
      "stacked"    (default) one grid_sample over the B·m layers, poses stacked along the grid's height
                   (a training step at 64², 2 threads: 193-221 ms against 244-246 ms with "loop" on
                   a stream of characters, 139-146 ms against 160-186 ms per character);
      "loop"       a Python loop over the m joints, one grid_sample of B layers each (the leanest: in two
                   one-thread processes at once, per character, 146-156 ms against 185-194 ms with "stacked");
      "replicated" one grid_sample over B·n·m replicated layers (the most memory);
      "sparse"     each layer sampled only at the output pixels whose bilinear footprint in it holds a pixel of
                   |layer| > `sparse_below` (`_eq32_sparse`): with `sparse_below` 0 the same picture, the same
                   gradient for tinv, and for the weights wherever they are not 0 (softmax weights never are);
                   otherwise less the skipped layer values, each below `sparse_below`. Its gradient for bind
                   would be incomplete: a bind image that requires one is rendered "stacked".
    weights_at:
      "source"     (default, Fig. 3-11) the weights mask the bind image before warping, so each
                   weight channel moves with its part;
      "target"     Eq. 3.2 read literally, `Σ_j A(T_j⁻¹ v) · w_j(v)`: the weights stay at the output
                   pixel. Kept as the thesis variant; it blends parts with weights of the wrong place.
    composite:
      "sum"        (default) Eq. 3.2: the moved layers add up, so where two parts overlap after the
                   move their colours and coverages add (coverage 2, colour too bright);
      "normalized" (our variant, RGBA premultiplied input only) where the moved layers' coverages add
                   up to more than 1 the sum is divided by it: overlapping parts average instead of
                   adding, as a renderer that does not know their depth order best can. Elsewhere
                   it is the sum. See results/rig_quality.md: it makes the true parts a clearly
                   better fit than a wrong partition.
    rest `(B, n, C, H, W)`: other layers' moved sum (Eq. 3.2's, rendered elsewhere), added before the composite: the
    render of those layers and these together (`procedure.refine_transforms` moves a few layers over fixed others).
    """
    if check:
        _check_inputs(bind, weights, tinv, "tinv", shared=True)
    if layout not in EQ32_LAYOUTS:
        raise ValueError(f"layout must be one of {EQ32_LAYOUTS}, got {layout!r}")
    if weights_at not in ("source", "target"):
        raise ValueError(f"weights_at must be 'source' or 'target', got {weights_at!r}")
    if composite not in COMPOSITES:
        raise ValueError(f"composite must be one of {COMPOSITES}, got {composite!r}")
    if composite == "normalized" and bind.shape[1] != 4:
        raise ValueError(f"composite='normalized' needs premultiplied RGBA images (4 channels), got {bind.shape[1]}")
    B, n, m = tinv.shape[:3]
    C, H, W = bind.shape[1:]
    if layout == "sparse" and (weights_at == "target" or bind.requires_grad):
        layout = "stacked"
    render = functools.partial(_eq32_sparse, below=sparse_below) if layout == "sparse" else \
        functools.partial(_eq32_sum, layout=layout, weights_at=weights_at)
    if bind.shape[0] == 1 and weights.shape[0] == 1:  # one character for all B samples: a batch of 1 with B·n poses
        out = render(bind, weights, tinv.reshape(1, B * n, m, 2, 3)).view(B, n, C, H, W)
    else:
        out = render(bind.expand(B, C, H, W), weights.expand(B, m, H, W), tinv)  # (B, n, C, H, W)
    if rest is not None:
        out = out + rest
    if composite == "normalized":
        out = out / out[:, :, 3:4].clamp_min(1.0)
    return out


def _eq32_sum(bind, weights, tinv, layout, weights_at):
    # (the layers must be in the standard layout: grid_sample on channels-last layers, which a channels-last
    # Network A's weights would give, was 4x slower here)
    bind, weights = bind.contiguous(), weights.contiguous()
    B, C, H, W = bind.shape
    n, m = tinv.shape[1], tinv.shape[2]
    theta = transforms.to_normalized(tinv.to(bind.dtype), H, W)  # (B, n, m, 2, 3)

    if weights_at == "target":
        # warp the plain bind image per joint, weight at the output pixel
        grid = sampling_grid(theta.reshape(-1, 2, 3), H, W)  # (B*n*m, H, W, 2)
        src = bind[:, None, None].expand(B, n, m, C, H, W).reshape(B * n * m, C, H, W)
        warped = F.grid_sample(src, grid, align_corners=False).view(B, n, m, C, H, W)
        return (warped * weights[:, None, :, None]).sum(2)  # (B, n, C, H, W)

    if layout == "replicated":
        grid = sampling_grid(theta.reshape(-1, 2, 3), H, W)
        layers = bind[:, None] * weights[:, :, None]  # (B, m, C, H, W)
        src = layers[:, None].expand(B, n, m, C, H, W).reshape(B * n * m, C, H, W)
        warped = F.grid_sample(src, grid, align_corners=False).view(B, n, m, C, H, W)
        return warped.sum(2)

    # poses stacked along the grid's height: one grid per (B, m) covering n images
    if layout == "stacked":
        grid = sampling_grid(theta.transpose(1, 2).reshape(B * m * n, 2, 3), H, W).view(B * m, n * H, W, 2)  # joints outer
        layers = (bind[:, None] * weights[:, :, None]).reshape(B * m, C, H, W)  # (B*m, C, H, W)
        warped = F.grid_sample(layers, grid, align_corners=False)  # (B*m, C, n*H, W)
        out = warped.view(B, m, C, n, H, W).sum(1)  # (B, C, n, H, W)
    else:  # loop over joints
        grids = sampling_grid(theta.permute(2, 0, 1, 3, 4).reshape(m * B * n, 2, 3), H, W).view(m, B, n * H, W, 2)
        out = None
        for j, grid in enumerate(grids.unbind(0)):  # (unbind: one backward for all joints' grids, not one per joint)
            layer = bind * weights[:, j : j + 1]  # (B, C, H, W)
            warped = F.grid_sample(layer, grid, align_corners=False)  # (B, C, n*H, W)
            out = warped if out is None else out + warped
        out = out.view(B, C, n, H, W)
    return out.permute(0, 2, 1, 3, 4)  # (B, n, C, H, W)


_GAP = 2  # zero pixels about each layer in the sparse renderer's atlas: a sample that touches a layer reads no other


@functools.lru_cache(maxsize=16)
def _pixel_base(H: int, W: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """`(3, H·W)`: every pixel centre's `(x, y, 1)` in pixel coordinates (`transforms.pixel_grid`)."""
    xy = transforms.pixel_grid(H, W, dtype=dtype, device=device).reshape(H * W, 2).T  # (2, H·W)
    return torch.cat([xy, torch.ones(1, H * W, dtype=dtype, device=device)])


def sparse_support(bind: torch.Tensor, weights: torch.Tensor, below: float = SPARSE_BELOW) -> torch.Tensor:
    """Where the "sparse" layout's layers count: bind `(B, C, H, W)`, weights `(B, m, H, W)` -> bool `(B, m, H, W)`, the
    layer-pixels with |bind · w_j| > `below` in some channel (|w_j| · max_c |bind_c|: no layer is formed). Its mean is
    the share of the dense layouts' samples the sparse one can keep."""
    with torch.no_grad():
        return weights.abs() * bind.abs().amax(1, keepdim=True) > below


def _eq32_sparse(bind, weights, tinv, below):
    """Eq. 3.2's sum over the layers, each layer sampled only where it can add something: bind `(B, C, H, W)`, weights
    `(B, m, H, W)`, tinv `(B, n, m, 2, 3)` -> `(B, n, C, H, W)`.

    Late in training most of a layer is ~0 (a pixel holds one or two channels): the dense layouts sample all B·m·n·H·W
    layer-pixels, here only the K whose bilinear footprint (the 2x2 pixels about the sample) holds a pixel of
    |layer| > `below`. Which they are is found without gradients by a nearest-pixel lookup in each layer's support,
    dilated by one pixel (a footprint lies within one pixel of its nearest pixel). The layers are laid out as tiles of one
    atlas image, with a zero gap of `_GAP` pixels between tiles, so that one `grid_sample` takes all K samples (split into
    as many batch rows as torch has threads: as one row they ran on one core, 86 against 69 ms at two threads); `index_add`
    sums them into their output pixels (in float32 a sample's place in the atlas rounds to ~1e-5 px for one character at
    64², ~1e-4 px for eight at 128²). Where more than `SPARSE_MAX_FILL` of the layers' pixels exceed `below` it renders
    "stacked": at a quarter of them (a Dataset A character's share of its image, early in training) both take as long."""
    bind, weights = bind.contiguous(), weights.contiguous()
    B, C, H, W = bind.shape
    n, m = tinv.shape[1], tinv.shape[2]
    tinv = tinv.to(bind.dtype)
    support = sparse_support(bind, weights, below)  # (B, m, H, W)
    if support.float().mean() > SPARSE_MAX_FILL:  # (opaque images, early weights on a large character)
        return _eq32_sum(bind, weights, tinv, "stacked", "source")
    base = _pixel_base(H, W, bind.dtype, bind.device)  # (3, H·W)
    layers = bind[:, None] * weights[:, :, None]  # (B, m, C, H, W)
    L = B * m
    cols = math.ceil(math.sqrt(L))
    rows = math.ceil(L / cols)
    Ht, Wt = H + 2 * _GAP, W + 2 * _GAP
    Ha, Wa = rows * Ht, cols * Wt
    tinv_jn = tinv.transpose(1, 2).reshape(L * n, 2, 3)  # (B·m·n, 2, 3): joints outer, each layer's n poses together
    with torch.no_grad():
        near = F.max_pool2d(F.pad(support.to(bind.dtype), (2, 2, 2, 2)), 3, 1).view(L, 1, H + 2, W + 2)  # pixel -1..H
        s = torch.tensor([2 / (W + 2), 2 / (H + 2)], dtype=bind.dtype, device=bind.device)
        th = tinv_jn * s[:, None]  # pixel -> the padded support's normalised coordinates
        th[..., 2] += 1.5 * s - 1
        grid = torch.mm(th.view(-1, 3), base).view(L, n, 2, H * W).transpose(2, 3).reshape(L, n * H, W, 2)
        hit = F.grid_sample(near, grid, mode="nearest", align_corners=False)  # (B·m, 1, n·H, W): 1 where a sample adds
        idx = hit.view(-1).nonzero().squeeze(1)  # (K,) over (B, m, n, H·W)
        v = idx % (H * W)
        ljn = idx // (H * W)  # (b·m + j)·n + pose
        out_at = (ljn // (m * n) * n + ljn % n) * (H * W) + v  # the output pixel, over (B, n, H·W)
        x, y = base[0, v], base[1, v]
        tile = torch.arange(L * n, device=bind.device) // n
        origin = torch.stack([tile % cols * Wt + _GAP, tile // cols * Ht + _GAP], 1).to(bind.dtype)  # (B·m·n, 2)
    sc = torch.tensor([2 / Wa, 2 / Ha], dtype=bind.dtype, device=bind.device)
    A = tinv_jn * sc[:, None]  # pixel -> the atlas's normalised coordinates (align_corners=False), with gradient
    A = torch.cat([A[..., :2], (A[..., 2] + origin * sc + sc / 2 - 1)[..., None]], -1)  # (B·m·n, 2, 3)
    a = A.view(-1, 6).T.index_select(1, ljn)  # (6, K): one contiguous row per coefficient
    gx = torch.addcmul(torch.addcmul(a[2], a[0], x), a[1], y)  # (K,)
    gy = torch.addcmul(torch.addcmul(a[5], a[3], x), a[4], y)
    atlas = F.pad(layers.reshape(L, C, H, W), (_GAP,) * 4)  # (B·m, C, Ht, Wt)
    if rows * cols > L:
        atlas = torch.cat([atlas, atlas.new_zeros(rows * cols - L, C, Ht, Wt)])
    atlas = atlas.view(rows, cols, C, Ht, Wt).permute(2, 0, 3, 1, 4).reshape(1, C, Ha, Wa)
    K, r = idx.numel(), max(1, torch.get_num_threads())
    k = -(-K // r)
    g = torch.stack([gx, gy], -1)  # (K, 2)
    if k * r > K:
        g = torch.cat([g, g.new_full((k * r - K, 2), -2.0)])  # outside the atlas: zero
    samples = F.grid_sample(atlas.expand(r, -1, -1, -1), g.view(r, 1, k, 2), align_corners=False)  # (r, C, 1, k)
    samples = samples.permute(1, 0, 2, 3).reshape(C, r * k)[:, :K]  # (C, K)
    out = samples.new_zeros(C, B * n * H * W).index_add(1, out_at, samples)
    return out.view(C, B, n, H, W).permute(1, 2, 0, 3, 4)  # (B, n, C, H, W)


# --------------------------------------------------------------------------------------------------
# exact skinning of images by forward splatting (Eq. 2.1 / DQS on every pixel of the bind image)


def forward_map(
    weights: torch.Tensor, T: torch.Tensor, method: str = "lbs", points: torch.Tensor | None = None
) -> torch.Tensor:
    """Where each bind pixel goes: `(B, n, H, W, 2)` posed pixel positions.

    weights `(B, m, H, W)`, T `(B, n, m, 2, 3)`; method "lbs" (Eq. 2.1) or "dqs";
    points `(H, W, 2)` source positions (default: the pixel centres)."""
    B, m, H, W = weights.shape
    if points is None:
        points = transforms.pixel_grid(H, W, dtype=weights.dtype, device=weights.device)
    w = weights.permute(0, 2, 3, 1).reshape(B, 1, H * W, m)  # (B, 1, N, m)
    p = points.reshape(1, 1, H * W, 2)
    if method == "lbs":
        M = w @ T.reshape(B, T.shape[1], m, 6)  # (B, n, N, 6) blended matrices, row-major
        x, y = p[..., 0], p[..., 1]
        out = torch.stack([M[..., 0] * x + M[..., 1] * y + M[..., 2], M[..., 3] * x + M[..., 4] * y + M[..., 5]], -1)
    elif method == "dqs":
        out = dqs_points(p.expand(B, T.shape[1], H * W, 2), w.expand(B, T.shape[1], H * W, m), T)
    else:
        raise ValueError(f"method must be 'lbs' or 'dqs', got {method!r}")
    return out.view(B, T.shape[1], H, W, 2)


def max_stretch(pos: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    """Largest distance, in output pixels, between the images of two neighbouring bind pixels.

    pos `(B, n, H, W, 2)` from `forward_map`; mask `(B, H, W)` bool restricts it to pairs where a
    pixel is foreground. A value above 1 means plain splatting would leave holes."""
    dx = (pos[:, :, :, 1:] - pos[:, :, :, :-1]).norm(dim=-1)  # (B, n, H, W-1)
    dy = (pos[:, :, 1:] - pos[:, :, :-1]).norm(dim=-1)  # (B, n, H-1, W)
    if mask is not None:
        mx = (mask[:, :, 1:] | mask[:, :, :-1])[:, None]
        my = (mask[:, 1:] | mask[:, :-1])[:, None]
        dx, dy = dx * mx, dy * my
    return float(torch.maximum(dx.amax(), dy.amax()))


def splat(
    values: torch.Tensor, pos: torch.Tensor, H: int, W: int, priority: torch.Tensor | None = None, eps: float = 1e-6,
    normalise: bool = True,
) -> tuple:
    """Normalised bilinear forward splatting.

    values `(B, C, h, w)` (the same for every pose), pos `(B, n, h, w, 2)` pixel positions in an
    H x W output -> `(out (B, n, C, H, W), coverage (B, n, H, W))`. Each sample adds its value, and
    its bilinear weight to the coverage, at the 4 pixels around its position; `out = Σ value / Σ weight`
    where the coverage exceeds `eps`, else 0. Samples no more than 1 px apart leave no holes.
    priority `(B, h, w)`: optional per-sample factor on the splat weight (e.g. alpha + ε, so that
    the transparent canvas around one part never dilutes another part that lands on it).
    normalise=False returns the raw sums `(Σ value·weight (B, n, C, H, W), Σ weight (B, n, H, W))`."""
    B, C, h, w = values.shape
    n = pos.shape[1]
    # offsets below 1e-4 px are float noise of the blend Σ w_j T_j: snap them, or a transparent
    # neighbour would get a sliver of a sample whose priority is 1000x its own
    pos = torch.where((pos - pos.round()).abs() < 1e-4, pos.round(), pos)
    x, y = pos[..., 0], pos[..., 1]  # (B, n, h, w)
    x0, y0 = torch.floor(x), torch.floor(y)
    fx, fy = x - x0, y - y0
    x0, y0 = x0.long(), y0.long()
    xs = torch.stack([x0, x0 + 1, x0, x0 + 1], -1)  # (B, n, h, w, 4) the 4 neighbours
    ys = torch.stack([y0, y0, y0 + 1, y0 + 1], -1)
    wk = torch.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], -1)  # bilinear weights
    wk = wk * ((xs >= 0) & (xs < W) & (ys >= 0) & (ys < H))
    if priority is not None:
        wk = wk * priority[:, None, :, :, None]
    base = (torch.arange(B * n, device=pos.device) * (H * W)).view(B, n, 1, 1, 1)
    idx = (base + ys.clamp(0, H - 1) * W + xs.clamp(0, W - 1)).reshape(-1)  # flat output index
    size = B * n * H * W
    # one bincount per channel was 2x faster than index_add_/scatter_add_ over all channels here
    cov = torch.bincount(idx, weights=wk.reshape(-1), minlength=size)
    acc = [
        torch.bincount(idx, weights=(values[:, None, c, :, :, None] * wk).reshape(-1), minlength=size)
        for c in range(C)
    ]
    acc = torch.stack(acc, 0).view(C, B, n, H, W).permute(1, 2, 0, 3, 4)  # (B, n, C, H, W)
    cov = cov.view(B, n, H, W).to(values.dtype)
    acc = acc.to(values.dtype)
    if not normalise:
        return acc, cov
    out = torch.where(cov[:, :, None] > eps, acc / cov.clamp_min(eps)[:, :, None], torch.zeros_like(acc))
    return out, cov


def render_skinned(
    bind: torch.Tensor,
    weights: torch.Tensor,
    T: torch.Tensor,
    method: str = "lbs",
    supersample: int | str = "auto",
    max_supersample: int = 8,
    return_coverage: bool = False,
):
    """Exact skinning of an image (Eq. 2.1 for method "lbs", dual complex numbers for "dqs").

    Every bind pixel is moved by its own blended transform and splatted bilinearly into the output
    (normalised by the splat weights). To leave no holes or cracks where the deformation stretches,
    the bind image and weights are bilinearly supersampled k times per axis before splatting
    (k = ceil(largest stretch between neighbouring foreground pixels) with "auto", capped at
    `max_supersample`): the samples then behave like a pixel-grid mesh, so a gap between two parts
    that move apart is bridged by the interpolated weights, as a skinned mesh would be.
    With RGBA input each sample's splat weight is scaled by its alpha (+1e-3): the transparent
    canvas of one part never dilutes another part that lands on it, and where two opaque parts
    overlap their colours are averaged (there is no draw order in LBS). At a fractional shift the
    silhouette can grow by up to half a pixel. Not differentiable (train with `render_eq32`).

    bind `(B, C, H, W)` premultiplied, weights `(B, m, H, W)`, T `(B, n, m, 2, 3)` pixel-space
    forward transforms (bind -> pose) -> `(B, n, C, H, W)` (and coverage `(B, n, H, W)` on request).
    """
    _check_inputs(bind, weights, T, "T")
    B, C, H, W = bind.shape
    T = T.to(bind.dtype)
    # weights that do not sum to one (e.g. zero on the background) would pull pixels towards the
    # origin: normalise them, and drop the pixels that no joint owns
    wsum = weights.sum(1, keepdim=True)
    owned = (wsum > 1e-3).to(bind.dtype)
    weights = weights / wsum.clamp_min(1e-6)
    pos = forward_map(weights, T, method)  # (B, n, H, W, 2) where every bind pixel goes
    if supersample == "auto":
        mask = bind[:, 3] > 0 if C == 4 else None
        k = int(min(max(math.ceil(max_stretch(pos, mask) - 1e-3), 1), max_supersample))
    else:
        k = int(supersample)
        if k < 1:
            raise ValueError(f"supersample must be 'auto' or an integer >= 1, got {supersample!r}")
    if k > 1:
        # samples carry their own pixel's colour (nearest) but move with bilinearly interpolated
        # weights (mesh-like geometry); they are splatted onto a k-times finer grid and averaged
        # back over k x k blocks, which reproduces the bind image exactly at the identity
        owned = F.interpolate(owned, scale_factor=k, mode="bilinear", align_corners=False)
        src = bind.repeat_interleave(k, 2).repeat_interleave(k, 3)  # (B, C, kH, kW)
        w = F.interpolate(weights, scale_factor=k, mode="bilinear", align_corners=False)
        oy = (torch.arange(k * H, dtype=bind.dtype, device=bind.device) + 0.5) / k - 0.5
        ox = (torch.arange(k * W, dtype=bind.dtype, device=bind.device) + 0.5) / k - 0.5
        gy, gx = torch.meshgrid(oy, ox, indexing="ij")
        pos = forward_map(w, T, method, torch.stack([gx, gy], -1))  # (B, n, kH, kW, 2) output pixels
        pos = (pos + 0.5) * k - 0.5  # on the fine grid
        priority = (src[:, 3] + 1e-3 if C == 4 else torch.ones_like(src[:, 0])) * (owned[:, 0] > 0.999)
        acc, cov = splat(src, pos, k * H, k * W, priority, normalise=False)
        n = T.shape[1]
        acc = F.avg_pool2d(acc.reshape(B * n, C, k * H, k * W), k).view(B, n, C, H, W)
        cov = F.avg_pool2d(cov.reshape(B * n, 1, k * H, k * W), k).view(B, n, H, W)
        out = torch.where(cov[:, :, None] > 1e-6, acc / cov.clamp_min(1e-6)[:, :, None], torch.zeros_like(acc))
    else:
        # the bind canvas moves as a rubber sheet, but its transparent part yields to any foreground
        priority = (bind[:, 3] + 1e-3 if C == 4 else torch.ones_like(bind[:, 0])) * (owned[:, 0] > 0.999)
        out, cov = splat(bind, pos, H, W, priority)
    return (out, cov) if return_coverage else out


def render_lbs(bind, weights, T, **kw):
    """Exact LBS (Eq. 2.1) of an image; see `render_skinned`."""
    return render_skinned(bind, weights, T, method="lbs", **kw)


def render_dqs(bind, weights, T, **kw):
    """Dual-quaternion (dual complex number) skinning of an image (§5.2); see `render_skinned`."""
    return render_skinned(bind, weights, T, method="dqs", **kw)
