"""Batched 2D affine transforms and the one place where pixel and normalised coordinates meet.

Conventions used everywhere in deeprig-lite:

- **Pixel coordinates** `(x, y)`: x to the right, y down, the centre of pixel `[row, col]` at
  `(x, y) = (col, row)`. Every transform the library passes around (ground truth, forward
  kinematics, Network B's output, the renderers' inputs) is a pixel-space affine map.
- A transform is a `(..., 2, 3)` tensor `T = [R | t]` acting on column vectors: `p' = R p + t`.
  `T` maps bind-pose points to posed points; its inverse `tinv` maps posed points back to the bind
  pose (that is what Eq. 3.2 samples with).
- Rotations by `theta` (radians) use `R = [[cos, -sin], [sin, cos]]`. With y pointing down, a
  positive angle turns clockwise on screen.
- **Normalised coordinates** are those of `torch.nn.functional.affine_grid` / `grid_sample` with
  `align_corners=False`: `u = (2x + 1) / W - 1`, `v = (2y + 1) / H - 1`, so the image's outer
  edges sit at -1 and +1. `to_normalized` / `to_pixel` convert transforms between the two.
"""

import torch


def _check_affine(T: torch.Tensor, name: str = "T") -> None:
    if not isinstance(T, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(T).__name__}")
    if T.ndim < 2 or T.shape[-2:] != (2, 3):
        raise ValueError(f"{name} must have shape (..., 2, 3), got {tuple(T.shape)}")


def rigid(theta: torch.Tensor, dx: torch.Tensor, dy: torch.Tensor) -> torch.Tensor:
    """Rigid transforms from angle and translation, all of shape `(...)` -> `(..., 2, 3)`.

    Built with differentiable trigonometry, so gradients flow to `theta`, `dx` and `dy`."""
    theta, dx, dy = torch.broadcast_tensors(torch.as_tensor(theta), torch.as_tensor(dx), torch.as_tensor(dy))
    c, s = torch.cos(theta), torch.sin(theta)
    row0 = torch.stack([c, -s, dx], dim=-1)  # (..., 3)
    row1 = torch.stack([s, c, dy], dim=-1)  # (..., 3)
    return torch.stack([row0, row1], dim=-2)  # (..., 2, 3)


def rotation_about(theta: torch.Tensor, pivot: torch.Tensor) -> torch.Tensor:
    """Rotation by `theta (...)` about pixel point `pivot (..., 2)`: `p' = R (p - c) + c`."""
    theta = torch.as_tensor(theta, dtype=pivot.dtype, device=pivot.device)
    c, s = torch.cos(theta), torch.sin(theta)
    px, py = pivot[..., 0], pivot[..., 1]
    tx = px - (c * px - s * py)
    ty = py - (s * px + c * py)
    return torch.stack([torch.stack([c, -s, tx], -1), torch.stack([s, c, ty], -1)], -2)  # (..., 2, 3)


def identity(*batch: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """Identity transforms of shape `(*batch, 2, 3)`."""
    eye = torch.eye(2, 3, dtype=dtype, device=device)
    return eye.expand(*batch, 2, 3).clone()


def to_homogeneous(T: torch.Tensor) -> torch.Tensor:
    """`(..., 2, 3)` -> `(..., 3, 3)` with last row `[0, 0, 1]`."""
    _check_affine(T)
    last = torch.zeros(*T.shape[:-2], 1, 3, dtype=T.dtype, device=T.device)
    last[..., 0, 2] = 1
    return torch.cat([T, last], dim=-2)


def compose(A: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
    """`A ∘ B` (apply B first, then A), broadcasting over leading dims: `(..., 2, 3)`."""
    _check_affine(A, "A")
    _check_affine(B, "B")
    R = A[..., :2] @ B[..., :2]  # (..., 2, 2)
    t = (A[..., :2] @ B[..., 2:]).squeeze(-1) + A[..., 2]  # (..., 2)
    return torch.cat([R, t.unsqueeze(-1)], dim=-1)


def invert(T: torch.Tensor) -> torch.Tensor:
    """Inverse of affine transforms `(..., 2, 3)` (general 2x2 part, not only rotations).

    Raises ValueError for a singular (or non-finite) transform."""
    _check_affine(T)
    a, b, c, d = T[..., 0, 0], T[..., 0, 1], T[..., 1, 0], T[..., 1, 1]
    det = a * d - b * c
    if not torch.isfinite(T).all():
        raise ValueError("cannot invert transforms with non-finite entries")
    if (det.abs() < 1e-12).any():
        raise ValueError(f"cannot invert a singular transform (|det| = {det.abs().min().item():.3g})")
    Rinv = torch.stack([torch.stack([d, -b], -1), torch.stack([-c, a], -1)], -2) / det[..., None, None]
    tinv = -(Rinv @ T[..., 2:]).squeeze(-1)  # (..., 2)
    return torch.cat([Rinv, tinv.unsqueeze(-1)], dim=-1)


def apply(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply transforms `(..., 2, 3)` to points `(..., N, 2)` -> `(..., N, 2)` (broadcasting)."""
    _check_affine(T)
    if points.shape[-1] != 2:
        raise ValueError(f"points must have shape (..., N, 2), got {tuple(points.shape)}")
    return points @ T[..., :2].transpose(-1, -2) + T[..., None, :, 2]


def _pixel_to_norm_matrix(H: int, W: int, dtype, device) -> torch.Tensor:
    # u = (2x + 1) / W - 1, v = (2y + 1) / H - 1
    return torch.tensor([[2.0 / W, 0.0, 1.0 / W - 1.0], [0.0, 2.0 / H, 1.0 / H - 1.0]], dtype=dtype, device=device)


def to_normalized(T: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """Pixel-space transforms `(..., 2, 3)` -> the same maps in `affine_grid`'s normalised space.

    `T_norm = N ∘ T ∘ N⁻¹` with `N` the pixel -> normalised map of an H x W image."""
    _check_affine(T)
    N = _pixel_to_norm_matrix(H, W, T.dtype, T.device)
    return compose(N, compose(T, invert(N)))


def to_pixel(T_norm: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """Inverse of `to_normalized`."""
    _check_affine(T_norm)
    N = _pixel_to_norm_matrix(H, W, T_norm.dtype, T_norm.device)
    return compose(invert(N), compose(T_norm, N))


def pixel_grid(H: int, W: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """Pixel-centre coordinates `(H, W, 2)`, last axis `(x, y)`."""
    ys, xs = torch.meshgrid(
        torch.arange(H, dtype=dtype, device=device), torch.arange(W, dtype=dtype, device=device), indexing="ij"
    )
    return torch.stack([xs, ys], dim=-1)
