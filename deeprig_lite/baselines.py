"""Classical attachment weights given the true skeleton, to compare learned weights against:
bone heat (Pinocchio, Baran & Popović 2007), nearest bone (rigid) and inverse distance.

Bones: part j's bone runs from its pivot to the mean of its children's pivots; a leaf's bone runs
from its pivot through its part's centroid to as far again. All on the character's pixels
(alpha > 0.5); outside the character every method gives the nearest bone's weight, so the weights
are a partition of unity over the whole canvas.
"""

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch


def bones_from_skeleton(joints: np.ndarray, parents, parts: np.ndarray | None = None) -> np.ndarray:
    """Bone segments `(P, 2, 2)` (start, end) in pixel (x, y) from pivots `(P, 2)` and parents."""
    joints = np.asarray(joints, dtype=np.float64)
    parents = np.asarray(parents)
    P = len(parents)
    bones = np.zeros((P, 2, 2))
    for j in range(P):
        kids = np.flatnonzero(parents == j)
        start = joints[j]
        if len(kids):
            end = joints[kids].mean(0)
        elif parts is not None and (parts == j).any():
            ys, xs = np.nonzero(parts == j)
            end = start + 2 * (np.array([xs.mean(), ys.mean()]) - start)
        else:
            end = start
        bones[j] = (start, end)
    return bones


def bone_distances(bones: np.ndarray, H: int, W: int) -> np.ndarray:
    """`(P, H, W)` distance of every pixel centre to every bone segment."""
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    p = np.stack([xs, ys], -1)[None]  # (1, H, W, 2)
    a, b = bones[:, None, None, 0], bones[:, None, None, 1]  # (P, 1, 1, 2)
    ab = b - a
    t = np.clip(((p - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-9), 0, 1)
    return np.linalg.norm(p - a - t[..., None] * ab, axis=-1)


def nearest_bone_weights(dist: np.ndarray) -> np.ndarray:
    """Rigid weights: 1 for the nearest bone. dist `(P, H, W)` -> `(P, H, W)`."""
    return (dist == dist.min(0, keepdims=True)).astype(np.float64) / (dist == dist.min(0, keepdims=True)).sum(0)


def inverse_distance_weights(dist: np.ndarray, power: float = 2.0, eps: float = 0.5) -> np.ndarray:
    """w_j ∝ 1 / d_j^power, normalised. `(P, H, W)`."""
    w = 1.0 / np.maximum(dist, eps) ** power
    return w / w.sum(0, keepdims=True)


def bone_heat_weights(dist: np.ndarray, mask: np.ndarray, c: float = 1.0) -> np.ndarray:
    """Bone heat (Pinocchio): for every bone j solve (−Δ + H) w_j = H p_j on the character's pixels,
    with the 5-point Laplacian (neighbours outside the character left out: a free boundary),
    H_i = c / d_i² for the distance d_i to the nearest bone, p_ij = 1 where bone j is nearest;
    clip to [0, 1] and normalise. One sparse factorisation serves all bones.
    dist `(P, H, W)`, mask `(H, W)` bool -> `(P, H, W)` (outside the mask: nearest bone)."""
    P, H, W = dist.shape
    near = nearest_bone_weights(dist)
    idx = -np.ones((H, W), dtype=np.int64)
    ys, xs = np.nonzero(mask)
    K = len(ys)
    if K == 0:
        return near
    idx[ys, xs] = np.arange(K)
    rows, cols = [], []
    for dy, dx in ((0, 1), (1, 0), (0, -1), (-1, 0)):
        y2, x2 = ys + dy, xs + dx
        ok = (y2 >= 0) & (y2 < H) & (x2 >= 0) & (x2 < W)
        ok[ok] = mask[y2[ok], x2[ok]]
        rows.append(np.arange(K)[ok])
        cols.append(idx[y2[ok], x2[ok]])
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    adj = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(K, K)).tocsr()
    lap = sp.diags(np.asarray(adj.sum(1)).ravel()) - adj  # −Δ (graph Laplacian)
    d = np.maximum(dist.min(0)[ys, xs], 0.5)
    heat = c / d**2
    A = (lap + sp.diags(heat)).tocsc()
    rhs = heat[:, None] * near[:, ys, xs].T  # (K, P)
    sol = spla.splu(A).solve(rhs)  # (K, P)
    sol = np.clip(sol, 0, 1)
    sol /= np.maximum(sol.sum(1, keepdims=True), 1e-12)
    out = near.copy()
    out[:, ys, xs] = sol.T
    return out


def baseline_weights(method: str, joints, parents, parts, alpha=None) -> torch.Tensor:
    """`(P, H, W)` float32 weights of one character by `method` in bone_heat / nearest_bone / inverse_distance.

    joints `(P, 2)`, parents `(P,)`, parts `(H, W)` ground-truth labels (to place the leaf bones),
    alpha `(H, W)` the silhouette (default: parts >= 0)."""
    parts = np.asarray(parts)
    H, W = parts.shape
    mask = (np.asarray(alpha) > 0.5) if alpha is not None else parts >= 0
    bones = bones_from_skeleton(np.asarray(joints), parents, parts)
    dist = bone_distances(bones, H, W)
    if method == "bone_heat":
        w = bone_heat_weights(dist, mask)
    elif method == "nearest_bone":
        w = nearest_bone_weights(dist)
    elif method == "inverse_distance":
        w = inverse_distance_weights(dist)
    else:
        raise ValueError(f"method must be bone_heat, nearest_bone or inverse_distance, got {method!r}")
    return torch.as_tensor(w, dtype=torch.float32)
