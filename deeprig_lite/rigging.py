"""Rigging with generated weights (thesis §4.3, Fig. 4-8, Algorithm 3, Appendix A): joints from a
weights block, a hierarchical skeleton from the channels' neighbourhoods, the weights a rig moves
its pixels with (extended from the opaque pixels outwards), posing by forward kinematics, and
animations (GIF/MP4, and "dissected" ones that draw each channel separately).

Weights are `(m, H, W)` tensors (one character); positions are pixel (x, y).
"""

from dataclasses import dataclass

import numpy as np
import torch

from . import skeleton, skinning


# --------------------------------------------------------------------------------------------------
# joints


def algorithm3_as_written(weights: np.ndarray) -> np.ndarray:
    """Algorithm 3 exactly as the thesis prints it (weights of shape (width, height, channels)).

    It never divides by the channel's total weight, so it returns the *sum* of weighted indices,
    and `weighted_positions[:, :, 0]` indexes the broadcast (2, width, height) array on the wrong
    axes: it sums only the first column of both index planes. Kept to show what it returns."""
    joint_positions = []
    for i in range(weights.shape[2]):
        weight_channel = weights[:, :, i]
        indices_grid = np.indices(weight_channel.shape)
        weighted_positions = weight_channel * indices_grid
        pos_x = np.sum(weighted_positions[:, :, 0])
        pos_y = np.sum(weighted_positions[:, :, 1])
        joint_positions.append((pos_x, pos_y))
    return np.array(joint_positions)


def weighted_centroids(weights: torch.Tensor, alpha: torch.Tensor | None = None) -> torch.Tensor:
    """Algorithm 3 corrected: each channel's weighted mean position Σ w p / Σ w. `(m, 2)` (x, y)."""
    m, H, W = weights.shape
    w = weights * (alpha[None] if alpha is not None else 1)
    ys, xs = torch.meshgrid(torch.arange(H, dtype=w.dtype), torch.arange(W, dtype=w.dtype), indexing="ij")
    tot = w.sum((1, 2)).clamp_min(1e-9)
    return torch.stack([(w * xs).sum((1, 2)) / tot, (w * ys).sum((1, 2)) / tot], -1)


def argmax_positions(weights: torch.Tensor) -> torch.Tensor:
    """Position of each channel's maximum weight. `(m, 2)` (x, y)."""
    m, H, W = weights.shape
    idx = weights.reshape(m, -1).argmax(1)
    return torch.stack([(idx % W).float(), (idx // W).float()], -1)


def _labels(weights: torch.Tensor, alpha: torch.Tensor | None) -> np.ndarray:
    lab = weights.argmax(0).cpu().numpy()
    if alpha is not None:
        lab = np.where(alpha.cpu().numpy() > 0.5, lab, -1)
    return lab


def extend_weights(weights: torch.Tensor, alpha: torch.Tensor, opaque: float = 0.5) -> torch.Tensor:
    """The weights a rig moves its pixels with: every pixel with alpha <= `opaque` takes the weights of the
    nearest pixel above it. `(..., m, H, W)`, alpha `(..., H, W)` -> `(..., m, H, W)`.

    Network A learns its weights through the alpha-premultiplied bind image (Eq. 3.2), so on the
    silhouette's soft edge and on the canvas they are barely constrained; yet the exact renderer
    moves the edge's pixels with them and, supersampling, blends them into the opaque pixels beside
    (`skinning.render_skinned`). Extending the interior's weights outwards gives every edge pixel
    the motion of the part it borders, as the idealised weights do. An image with no opaque pixel is
    left as it is."""
    from scipy import ndimage

    if alpha.shape != weights.shape[:-3] + weights.shape[-2:]:
        raise ValueError(f"alpha {tuple(alpha.shape)} does not match weights {tuple(weights.shape)}")
    m, H, W = weights.shape[-3:]
    w = weights.reshape(-1, m, H, W)
    out = w.clone()
    inside = (alpha.reshape(-1, H, W) > opaque).cpu().numpy()
    for i in range(w.shape[0]):  # one distance transform per image (scipy works per array)
        if inside[i].any() and not inside[i].all():
            _, (iy, ix) = ndimage.distance_transform_edt(~inside[i], return_indices=True)
            out[i] = w[i][:, torch.as_tensor(iy, device=w.device), torch.as_tensor(ix, device=w.device)]
    return out.reshape(weights.shape)


def boundary_pixels(lab: np.ndarray, i: int, j: int) -> np.ndarray:
    """Pixel-edge midpoints between regions i and j of a label map: `(K, 2)` (x, y)."""
    pts = []
    a, b = lab[:, :-1], lab[:, 1:]
    ys, xs = np.nonzero(((a == i) & (b == j)) | ((a == j) & (b == i)))
    pts.append(np.stack([xs + 0.5, ys], -1))
    a, b = lab[:-1], lab[1:]
    ys, xs = np.nonzero(((a == i) & (b == j)) | ((a == j) & (b == i)))
    pts.append(np.stack([xs, ys + 0.5], -1))
    return np.concatenate(pts).astype(np.float64)


def boundary_lengths(weights: torch.Tensor, alpha: torch.Tensor | None = None) -> np.ndarray:
    """`(m, m)` number of shared pixel edges between the argmax regions of every pair of channels."""
    lab = _labels(weights, alpha)
    m = weights.shape[0]
    L = np.zeros((m, m))
    for a, b in ((lab[:, :-1], lab[:, 1:]), (lab[:-1], lab[1:])):
        ok = (a != b) & (a >= 0) & (b >= 0)
        np.add.at(L, (a[ok], b[ok]), 1)
    return L + L.T


def joint_between(lab: np.ndarray, child: int, parent: int) -> np.ndarray | None:
    """The joint of `child` on its boundary with `parent`: the midpoint of the boundary's chord (its
    two extreme points along the boundary's main direction). For a round cap centred on the pivot
    and for a straight edge alike, that is the pivot."""
    pts = boundary_pixels(lab, child, parent)
    if len(pts) == 0:
        return None
    c = pts.mean(0)
    if len(pts) < 3:
        return c
    u = np.linalg.svd(pts - c, full_matrices=False)[2][0]  # main direction of the boundary
    t = (pts - c) @ u
    return (pts[t.argmin()] + pts[t.argmax()]) / 2


def joints_from_weights(weights: torch.Tensor, parents=None, alpha: torch.Tensor | None = None,
                        method: str = "boundary") -> torch.Tensor:
    """Joint positions `(m, 2)` from a weights block `(m, H, W)`.

    method:
      "boundary"  (default) each channel's pivot on its boundary with its parent channel (see
                  `joint_between`); the root, and channels that touch no parent, use the centroid;
      "centroid"  Algorithm 3 corrected (weighted mean position);
      "argmax"    the position of the maximum weight.
    """
    if weights.ndim != 3:
        raise ValueError(f"weights must be (m, H, W), got {tuple(weights.shape)}")
    if method == "centroid":
        return weighted_centroids(weights, alpha)
    if method == "argmax":
        return argmax_positions(weights)
    if method != "boundary":
        raise ValueError(f"method must be 'boundary', 'centroid' or 'argmax', got {method!r}")
    if parents is None:
        parents = hierarchy_from_weights(weights, alpha)
    cent = weighted_centroids(weights, alpha)
    lab = _labels(weights, alpha)
    out = cent.clone()
    for j, p in enumerate(np.asarray(parents)):
        if p >= 0:
            q = joint_between(lab, j, int(p))
            if q is not None:
                out[j] = torch.as_tensor(q, dtype=out.dtype)
    return out


def pivots_from_transforms(tinv: torch.Tensor, parents) -> torch.Tensor:
    """Pivots from a trained Network B: for each child and its parent, the point that both joints'
    transforms move alike, in the least-squares sense over all targets (the fixed point of
    T_parent⁻¹ ∘ T_child in each target). tinv `(n, m, 2, 3)` pixel inverse transforms -> `(m, 2)`;
    the root's entry is NaN."""
    n, m = tinv.shape[:2]
    out = torch.full((m, 2), float("nan"), dtype=tinv.dtype)
    for j, p in enumerate(np.asarray(parents)):
        if p < 0:
            continue
        # T_j⁻¹ x = T_p⁻¹ x  <=>  (A_j - A_p) x = t_p - t_j, stacked over the n targets
        A = (tinv[:, j, :, :2] - tinv[:, p, :, :2]).reshape(-1, 2)
        b = (tinv[:, p, :, 2] - tinv[:, j, :, 2]).reshape(-1, 1)
        out[j] = torch.linalg.lstsq(A, b).solution[:, 0]
    return out


# --------------------------------------------------------------------------------------------------
# hierarchy


def hierarchy_from_weights(weights: torch.Tensor, alpha: torch.Tensor | None = None, root: int | None = None) -> np.ndarray:
    """Parents `(m,)` of a skeleton read from the weights: channels that share a boundary are
    neighbours; the maximum spanning tree of boundary lengths, rooted at `root` (default: the
    channel whose farthest channel is fewest hops away — the centre of the figure — ties going to
    the larger channel), gives the parents (-1 for the root; channels touching nothing hang from
    the root). Parents are in the channels' own order, not necessarily topological; see
    `topological_order`."""
    L = boundary_lengths(weights, alpha)
    m = L.shape[0]
    mass = (weights * (alpha[None] if alpha is not None else 1)).sum((1, 2)).cpu().numpy()
    present = mass > 1e-6 * max(mass.max(), 1e-12)
    if root is None:
        hops = _hops(L > 0)
        ecc = np.where(np.isinf(hops), m, hops).max(1) + np.where(present, 0, 2 * m)
        cands = np.flatnonzero(ecc == ecc.min())
        root = int(cands[np.argmax(mass[cands])])
    parents = np.full(m, -1, dtype=np.int64)
    inside = {root}
    while len(inside) < m:  # Prim's algorithm, maximum spanning tree
        best, pair = 0.0, None
        for i in inside:
            for j in range(m):
                if j not in inside and L[i, j] > best:
                    best, pair = L[i, j], (i, j)
        if pair is None:  # the rest touch nothing we have: attach them to the root
            for j in range(m):
                if j not in inside:
                    parents[j] = root
                    inside.add(j)
            break
        parents[pair[1]] = pair[0]
        inside.add(pair[1])
    return parents


def _hops(adj: np.ndarray) -> np.ndarray:
    m = adj.shape[0]
    d = np.full((m, m), np.inf)
    for s in range(m):
        d[s, s], frontier, k = 0, [s], 0
        while frontier:
            k += 1
            nxt = [j for i in frontier for j in np.flatnonzero(adj[i]) if d[s, j] == np.inf]
            for j in nxt:
                d[s, j] = k
            frontier = list(dict.fromkeys(nxt))
    return d


def topological_order(parents) -> np.ndarray:
    """A permutation listing every parent before its children (breadth first from the root)."""
    parents = np.asarray(parents)
    roots = list(np.flatnonzero(parents < 0))
    order = []
    while roots:
        j = roots.pop(0)
        order.append(int(j))
        roots.extend(int(c) for c in np.flatnonzero(parents == j))
    if len(order) != len(parents):
        raise ValueError(f"parents {parents.tolist()} do not form a tree")
    return np.array(order)


# --------------------------------------------------------------------------------------------------
# a rig: bind image + weights + skeleton, posed by FK


@dataclass
class Rig:
    """A posable character: bind image `(C, H, W)` premultiplied, weights `(m, H, W)`, and a skeleton
    whose joint j drives weight channel j (channels in topological order)."""

    bind: torch.Tensor
    weights: torch.Tensor
    skeleton: skeleton.Skeleton

    @classmethod
    def from_weights(cls, bind: torch.Tensor, weights: torch.Tensor, root: int | None = None, names=None,
                     parents=None, joints=None, extend: bool = True):
        """Build a rig from generated weights: hierarchy and joints read off the weights (or given);
        with `extend` (and an RGBA bind image) the rig moves its pixels with `extend_weights`."""
        alpha = bind[3] if bind.shape[0] == 4 else None
        if parents is None:
            parents = hierarchy_from_weights(weights, alpha, root)
        if joints is None:
            joints = joints_from_weights(weights, parents, alpha)
        if extend and alpha is not None:
            weights = extend_weights(weights, alpha)
        order = topological_order(parents)
        inv = np.empty_like(order)
        inv[order] = np.arange(len(order))
        new_parents = np.array([inv[parents[j]] if parents[j] >= 0 else -1 for j in order])
        names = [names[j] for j in order] if names is not None else [f"channel{j}" for j in order]
        skel = skeleton.Skeleton(parents=new_parents, joints=torch.as_tensor(joints)[order].numpy(), names=names)
        return cls(bind, weights[order], skel)

    def pose(self, angles: torch.Tensor, root_translation=None) -> torch.Tensor:
        """World transforms `(..., m, 2, 3)` for local angles `(..., m)` (radians)."""
        return self.skeleton.pose(angles, root_translation)

    def render(self, angles: torch.Tensor, root_translation=None, method: str = "lbs") -> torch.Tensor:
        """Posed images for angles `(k, m)` -> `(k, C, H, W)`; method "lbs" (exact), "dqs" or "eq32"."""
        angles = torch.as_tensor(angles, dtype=torch.float32).reshape(-1, self.skeleton.P)
        T = self.pose(angles, root_translation)[None]  # (1, k, m, 2, 3)
        b, w = self.bind[None], self.weights[None]
        if method == "eq32":
            from . import transforms

            return skinning.render_eq32(b, w, transforms.invert(T))[0]
        if method not in ("lbs", "dqs"):
            raise ValueError(f"method must be 'lbs', 'dqs' or 'eq32', got {method!r}")
        return skinning.render_skinned(b, w, T, method=method)[0]

    def render_dissected(self, angles: torch.Tensor, root_translation=None, spread: float = 0.0) -> torch.Tensor:
        """Appendix A-4/A-5: every channel's layer drawn separately, tinted by its colour, each moved
        by its own joint's transform (Eq. 3.2 per layer). `(k, m, C, H, W)`."""
        from . import transforms, viz

        angles = torch.as_tensor(angles, dtype=torch.float32).reshape(-1, self.skeleton.P)
        T = self.pose(angles, root_translation)  # (k, m, 2, 3)
        tinv = transforms.invert(T)
        k, m = tinv.shape[:2]
        pal = torch.as_tensor(viz.palette(m))
        layers = []
        for j in range(m):
            tint = self.bind.clone()
            tint[:3] = 0.5 * tint[:3] + 0.5 * pal[j][:, None, None] * tint[3:4]
            layers.append(skinning.render_eq32(tint[None], self.weights[None, j:j + 1], tinv[None, :, j:j + 1])[0])
        return torch.stack(layers, 1)


def walk_cycle(names, frames: int = 24, amplitude: float = 0.5) -> torch.Tensor:
    """Local angles `(frames, P)` of a simple in-plane dance for a Dataset A skeleton with these part
    names: the legs open and close in opposition, the arms swing against them, knees and elbows bend,
    the chest sways."""
    t = torch.linspace(0, 2 * np.pi, frames + 1)[:-1]
    a = torch.zeros(frames, len(names))
    s = torch.sin(t)
    swing = {"l_thigh": s, "r_thigh": -s, "l_shin": -0.6 * s.clamp_min(0), "r_shin": 0.6 * s.clamp_min(0),
             "l_upper_arm": -0.8 * s, "r_upper_arm": 0.8 * s, "l_forearm": -0.4 * s, "r_forearm": 0.4 * s,
             "chest": 0.15 * torch.sin(2 * t), "head": -0.1 * torch.sin(2 * t)}
    for j, name in enumerate(names):
        if name in swing:
            a[:, j] = amplitude * swing[name]
    return a


def write_animation(frames: torch.Tensor, path, fps: int = 12, background=(1.0, 1.0, 1.0), scale: int = 2):
    """Frames `(k, C, H, W)` premultiplied -> GIF or MP4 (by the file's suffix), composited over
    `background` and upscaled `scale` times (nearest). Returns the path."""
    import imageio.v3 as iio

    from . import viz

    imgs = []
    for f in frames:
        rgb = viz.to_display(f, background=background) if f.shape[0] == 4 else viz.to_display(f)
        rgb = np.repeat(np.repeat(rgb, scale, 0), scale, 1)
        imgs.append((rgb * 255 + 0.5).astype(np.uint8))
    imgs = np.stack(imgs)
    path = str(path)
    if path.endswith(".gif"):
        iio.imwrite(path, imgs, duration=1000 / fps, loop=0)
    elif path.endswith(".mp4"):
        h, w = imgs.shape[1:3]
        imgs = np.pad(imgs, ((0, 0), (0, (-h) % 16), (0, (-w) % 16), (0, 0)), mode="edge")  # codec-friendly size
        iio.imwrite(path, imgs, fps=fps, codec="libx264", plugin="pyav") if _has_pyav() else \
            _write_mp4_ffmpeg(imgs, path, fps)
    else:
        raise ValueError(f"animation path must end in .gif or .mp4, got {path}")
    return path


def _has_pyav() -> bool:
    try:
        import av  # noqa: F401

        return True
    except ImportError:
        return False


def _write_mp4_ffmpeg(imgs: np.ndarray, path: str, fps: int):
    import imageio_ffmpeg

    h, w = imgs.shape[1:3]
    writer = imageio_ffmpeg.write_frames(path, (w, h), fps=fps, codec="libx264", pix_fmt_out="yuv420p", macro_block_size=16)
    writer.send(None)
    for im in imgs:
        writer.send(np.ascontiguousarray(im))
    writer.close()


def wave_motion(P: int, frames: int = 24, amplitude: float = 0.35) -> torch.Tensor:
    """Generic local angles `(frames, P)` for any skeleton: every non-root joint swings sinusoidally,
    each with its own phase, the root stays still."""
    t = torch.linspace(0, 2 * np.pi, frames + 1)[:-1, None]
    phase = torch.arange(P, dtype=torch.float32)[None] * 1.3
    a = amplitude * torch.sin(t + phase)
    a[:, 0] = 0
    return a
