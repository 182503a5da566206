"""Dataset B (thesis §3.2, Algorithm 2, Fig. 3-5): real footage -> isolated subject -> samples.

1. frames: a video file (mp4/avi/mov via imageio-ffmpeg, gif), a folder of numbered images, or a
   sprite sheet;
2. subject isolation into RGBA: green-screen chroma keying in CIE Lab (soft alpha, spill
   suppression), or, for a static camera without a green screen, subtraction of a background plate
   (the per-pixel median over the frames where motion says the subject is away, or the plain
   median); both cleaned up morphologically, keeping the largest connected component(s);
3. one square crop box for the whole clip (the union of the subject's boxes plus a margin), so the
   relative motion between frames is kept, resized to S with anti-aliasing;
4. Algorithm 2: samples of a neutral frame and n frames drawn from [neutral − prefix, neutral + suffix],
   from frame batches `(neutral_frame, prefix, suffix, num_samples)`;
5. a `.npz` in the schema of `dataset`, written atomically, its `meta` recording the source, its
   hash, the batches, the keying settings and the seed.

Frames are uint8 `(T, H, W, 3|4)` arrays; alphas float `(T, H, W)` in [0, 1].
"""

import csv
import hashlib
import json
import re
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v")


# --------------------------------------------------------------------------------------------------
# 1. frames


def _natural_key(p: Path):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)]


def read_frames(source, max_frames: int | None = None, progress: bool = False) -> tuple:
    """Frames of a video file, a GIF, or a folder of numbered images: `(frames (T, H, W, C) uint8, info)`
    with info `{"frames", "fps", "size": (W, H), "source"}`."""
    import imageio.v2 as iio2
    import imageio.v3 as iio
    from tqdm.auto import tqdm

    src = Path(source)
    if not src.exists():
        raise FileNotFoundError(f"no video file or frame folder at {src}")
    fps = None
    if src.is_dir():
        files = sorted([p for p in src.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES], key=_natural_key)
        if not files:
            raise ValueError(f"{src} holds no images ({', '.join(IMAGE_SUFFIXES)})")
        files = files[:max_frames] if max_frames else files
        frames = [np.asarray(iio.imread(p)) for p in tqdm(files, desc="reading frames", disable=not progress)]
        shapes = {f.shape[:2] for f in frames}
        if len(shapes) > 1:
            raise ValueError(f"the images in {src} differ in size: {sorted(shapes)}")
        chans = max(f.shape[2] if f.ndim == 3 else 1 for f in frames)
        frames = [_to_channels(f, chans) for f in frames]
    elif src.suffix.lower() == ".gif":
        try:
            frames = list(np.asarray(iio.imread(src, index=None)))
        except Exception as e:
            raise ValueError(f"cannot decode {src}: {e}") from e
    else:
        try:
            reader = iio2.get_reader(str(src), format="FFMPEG")
            meta = reader.get_meta_data()
            fps = meta.get("fps")
            frames = []
            for k, f in enumerate(tqdm(reader, desc="decoding", unit="frame", disable=not progress)):
                if max_frames and k >= max_frames:
                    break
                frames.append(np.asarray(f))
            reader.close()
        except Exception as e:
            raise ValueError(f"cannot decode video {src}: {type(e).__name__}: {e}") from e
        if not frames:
            raise ValueError(f"{src} decoded to no frames")
    frames = np.stack(frames)
    if frames.ndim == 3:
        frames = np.repeat(frames[..., None], 3, -1)
    info = {"frames": int(frames.shape[0]), "fps": fps, "size": (int(frames.shape[2]), int(frames.shape[1])), "source": str(src)}
    return frames.astype(np.uint8), info


def _to_channels(f: np.ndarray, c: int) -> np.ndarray:
    if f.ndim == 2:
        f = np.repeat(f[..., None], 3, -1)
    if f.shape[2] < c:  # RGB among RGBA frames: opaque
        f = np.concatenate([f, np.full(f.shape[:2] + (c - f.shape[2],), 255, f.dtype)], -1)
    return f[..., :c]


def read_sprite_sheet(path, rows: int, cols: int, count: int | None = None) -> np.ndarray:
    """Cut a sprite sheet into `rows x cols` equal frames (row-major), the first `count` kept."""
    import imageio.v3 as iio

    sheet = np.asarray(iio.imread(path))
    H, W = sheet.shape[:2]
    if H % rows or W % cols:
        raise ValueError(f"a {W}x{H} sheet does not split into {rows} rows x {cols} columns")
    h, w = H // rows, W // cols
    frames = [sheet[r * h:(r + 1) * h, c * w:(c + 1) * w] for r in range(rows) for c in range(cols)]
    return np.stack(frames[:count] if count else frames)


# --------------------------------------------------------------------------------------------------
# 2. subject isolation


@dataclass
class KeySettings:
    """How the subject is separated from its background."""

    method: str = "chroma"  # "chroma" (green screen), "median" (static background), "alpha" (frames carry alpha)
    key_colour: tuple = (0, 177, 64)  # chroma: the screen's RGB (a typical green screen)
    tolerance: float = 12.0  # chroma: Lab distance below which a pixel is screen (fully transparent)
    softness: float = 16.0  # chroma/median: distance range over which alpha ramps from 0 to 1 (alpha 1/2 at tolerance + softness/2)
    luma_weight: float = 0.5  # chroma: weight of the lightness difference (0 = a/b chroma only)
    threshold: float = 6.0  # median: Lab distance to the background where alpha starts to rise
    background: str = "motion"  # median: "motion" (plate from the frames where motion says the subject is away) or "median" (plain median)
    spill: bool = True  # chroma: suppress green spill on the subject
    open_radius: int = 1  # morphological opening (removes specks), pixels
    close_radius: int = 2  # morphological closing (fills pinholes), pixels
    components: int = 1  # keep the N largest connected components ...
    min_fraction: float = 0.15  # ... and any other at least this fraction of the largest (a subject cut in two)


def _lab(frames: np.ndarray) -> np.ndarray:
    from skimage import color

    return color.rgb2lab(frames[..., :3].astype(np.float32) / 255.0)


def _clean(alpha: np.ndarray, s: KeySettings) -> np.ndarray:
    """Morphological clean-up and the N largest components, per frame; soft edges kept."""
    from scipy import ndimage
    from skimage import measure, morphology

    out = np.empty_like(alpha)
    for t in range(alpha.shape[0]):
        m = alpha[t] > 0.5
        if s.open_radius:
            m = ndimage.binary_opening(m, morphology.disk(s.open_radius))
        if s.close_radius:
            m = ndimage.binary_closing(m, morphology.disk(s.close_radius), border_value=0) | m
        lab = measure.label(m, connectivity=2)
        if lab.max() > s.components:
            sizes = np.bincount(lab.ravel())
            sizes[0] = 0
            order = np.argsort(sizes)[::-1]
            keep = set(order[:s.components].tolist()) | set(np.flatnonzero(sizes >= s.min_fraction * sizes.max()).tolist())
            m = np.isin(lab, sorted(keep))
        filled = ndimage.binary_fill_holes(m)  # holes inside the subject are subject
        ring = ndimage.binary_dilation(filled, iterations=1) & ~filled  # keep the soft edge
        out[t] = np.where(filled & ~m, 1.0, np.where(filled | ring, alpha[t], 0.0))
    return out


def chroma_key(frames: np.ndarray, s: KeySettings | None = None, progress: bool = False) -> tuple:
    """Green-screen keying in CIE Lab: alpha from the distance to the key colour (chroma, and lightness
    weighted by `luma_weight`), soft over `softness`; spill suppression limits green to max(red, blue) on the subject.
    Returns `(rgba (T, H, W, 4) uint8, alpha (T, H, W) float)`."""
    from skimage import color
    from tqdm.auto import tqdm

    s = s or KeySettings()
    key = color.rgb2lab(np.array(s.key_colour, dtype=np.float32).reshape(1, 1, 3) / 255.0)[0, 0]
    alpha = np.empty(frames.shape[:3], np.float32)
    for t in tqdm(range(len(frames)), desc="keying", unit="frame", disable=not progress):
        lab = _lab(frames[t:t + 1])[0]
        d = np.sqrt((s.luma_weight * (lab[..., 0] - key[0])) ** 2 + (lab[..., 1] - key[1]) ** 2 + (lab[..., 2] - key[2]) ** 2)
        alpha[t] = np.clip((d - s.tolerance) / max(s.softness, 1e-6), 0, 1)
    _check_key(alpha, "the key")
    alpha = _clean(alpha, s)
    rgb = frames[..., :3].astype(np.float32)
    if s.spill:
        g_max = np.maximum(rgb[..., 0], rgb[..., 2])
        rgb[..., 1] = np.minimum(rgb[..., 1], g_max)
    return _rgba(rgb, alpha), alpha


def median_background(frames: np.ndarray) -> np.ndarray:
    """The per-pixel median over the clip: the static background wherever the subject keeps moving
    (a pixel covered by the subject in more than half of the frames takes the subject's colour)."""
    return np.median(frames[..., :3], axis=0).astype(np.uint8)


MOTION_TIERS = (((8, 16, 32), 8), ((8, 16), 8), ((8,), 8), ((8,), 2))  # (gaps, dilate), most generous first


def motion_regions(frames: np.ndarray, tiers=MOTION_TIERS, threshold: float = 10.0) -> np.ndarray:
    """Where the subject may be in each frame, from motion alone, with no background needed: pixels
    whose Lab colour differs by more than `threshold` from frame t − g or t + g, for g in a tier's
    gaps (several gaps catch a subject that rests for a while); closed, the convex hull of the large
    components (it fills a slow-moving torso in), dilated by the tier's `dilate` pixels. Generous on
    purpose: a region also covers the subject's positions g frames away. Returns
    `(len(tiers), T, H, W)` bool, one region stack per tier, most generous first."""
    from scipy import ndimage
    from skimage import measure, morphology

    T = len(frames)
    lab = _lab(frames)  # (T, H, W, 3)
    gaps = sorted({g for gs, _ in tiers for g in gs})
    region = np.zeros((len(tiers), *frames.shape[:3]), bool)
    for t in range(T):
        diff = {}
        for g in gaps:  # (H, W) the larger colour change to the frames g before and after (or the clip's ends)
            diff[g] = np.max([np.linalg.norm(lab[t] - lab[s], axis=-1) for s in {max(t - g, 0), min(t + g, T - 1)}], axis=0)
        for k, (gs, dilate) in enumerate(tiers):
            m = ndimage.binary_opening(np.max([diff[g] for g in gs], axis=0) > threshold, morphology.disk(1))
            m = ndimage.binary_closing(m, morphology.disk(6))
            lb = measure.label(m, connectivity=2)
            if lb.max() == 0:  # no motion seen: the subject may be anywhere, the frame frees no pixel
                region[k, t] = True
                continue
            sizes = np.bincount(lb.ravel())
            sizes[0] = 0
            m = np.isin(lb, np.flatnonzero(sizes >= 0.15 * sizes.max()))
            hull = morphology.convex_hull_image(m)
            region[k, t] = ndimage.binary_dilation(hull, iterations=dilate) if dilate else hull
    return region


def plate_background(frames: np.ndarray, regions: np.ndarray | None = None, min_free: int = 3,
                     fill: str = "auto", max_inpaint: float = 0.05) -> tuple:
    """A clean background plate for a static camera whose subject does not move on everywhere: each
    pixel's median over only the frames where the subject is away, by the most generous tier of
    `regions` (default `motion_regions`; `(K, T, H, W)` or `(T, H, W)`) that leaves the pixel at
    least `min_free` frames. Pixels that no tier frees are inpainted (biharmonic) from the plate
    around them (`fill="inpaint"`: right for a subject that never leaves a spot) or take the plain
    median (`fill="median"`: right where the regions are only too generous, as in a short clip);
    `"auto"` inpaints when those pixels are at most `max_inpaint` of the frame (measured on the
    pose2sim clip: 2 % inpainted, subject area std/mean 0.13 vs 0.22 with the median there).
    Returns `(background (H, W, 3) uint8, unfreed (H, W) bool)`."""
    from skimage.restoration import inpaint_biharmonic

    if fill not in ("auto", "median", "inpaint"):
        raise ValueError(f"fill must be 'auto', 'median' or 'inpaint', got {fill!r}")
    rgb = frames[..., :3]
    regions = motion_regions(frames) if regions is None else regions
    regions = regions[None] if regions.ndim == 3 else regions
    if regions.shape[1:] != rgb.shape[:3]:
        raise ValueError(f"regions must be (K, T, H, W) with (T, H, W) = {rgb.shape[:3]}, got {regions.shape}")
    bg = np.full(rgb.shape[1:], np.nan, np.float32)  # (H, W, 3)
    for region in regions:
        free = ~region  # (T, H, W)
        todo = np.isnan(bg[..., 0]) & (free.sum(0) >= min_free)
        for y in range(0, rgb.shape[1], 32):  # row blocks: the NaN copy stays small for long clips
            if not todo[y:y + 32].any():  # later tiers only fill the few pixels earlier ones left
                continue
            f = rgb[:, y:y + 32].astype(np.float32)
            f[~free[:, y:y + 32]] = np.nan
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN pixels: a later tier or inpainting
                med = np.nanmedian(f, axis=0)
            bg[y:y + 32] = np.where(todo[y:y + 32, :, None], med, bg[y:y + 32])
    hole = np.isnan(bg[..., 0])
    if fill == "auto":
        fill = "inpaint" if hole.mean() <= max_inpaint else "median"
    if hole.any() and fill == "inpaint":
        if hole.all():
            raise ValueError("the subject covers every pixel in (nearly) every frame: nothing to inpaint from")
        bg[hole] = 0
        bg = inpaint_biharmonic(bg / 255.0, hole, channel_axis=-1) * 255.0
    elif hole.any():
        bg[hole] = np.median(rgb[:, hole], axis=0)
    return np.clip(bg, 0, 255).round().astype(np.uint8), hole


def subtract_background(frames: np.ndarray, s: KeySettings | None = None, background: np.ndarray | None = None,
                        progress: bool = False) -> tuple:
    """Background subtraction (static camera) in Lab distance against `background`, or else the plate
    chosen by `s.background` ("motion": `plate_background`, "median": `median_background`); same
    clean-up as the chroma key. Returns `(rgba, alpha)`."""
    from tqdm.auto import tqdm

    s = s or KeySettings(method="median", softness=10.0)
    if background is None:
        if s.background not in ("motion", "median"):
            raise ValueError(f"background must be 'motion' or 'median', got {s.background!r}")
        background = plate_background(frames)[0] if s.background == "motion" else median_background(frames)
    bg = background
    bg_lab = _lab(bg[None])[0]
    alpha = np.empty(frames.shape[:3], np.float32)
    for t in tqdm(range(len(frames)), desc="background subtraction", unit="frame", disable=not progress):
        d = np.linalg.norm(_lab(frames[t:t + 1])[0] - bg_lab, axis=-1)
        alpha[t] = np.clip((d - s.threshold) / max(s.softness, 1e-6), 0, 1)
    _check_key(alpha, "background subtraction")
    alpha = _clean(alpha, s)
    alpha = refine_edges(frames, bg, alpha)
    return _rgba(frames[..., :3].astype(np.float32), alpha), alpha


def refine_edges(frames: np.ndarray, background: np.ndarray, alpha: np.ndarray, inset: int = 2) -> np.ndarray:
    """Soft alpha at the subject's edge from the compositing equation C = αF + (1 − α)B: with the
    background B known and the foreground colour F taken from the nearest pixel `inset` pixels
    inside the subject, α is the projection of C − B on F − B. Elsewhere alpha is kept."""
    from scipy import ndimage

    out = alpha.copy()
    B = background[..., :3].astype(np.float32)
    for t in range(len(frames)):
        m = alpha[t] > 0.5
        inner = ndimage.binary_erosion(m, iterations=inset)
        if not inner.any():
            continue
        band = ndimage.binary_dilation(m, iterations=1) & ~inner
        _, (iy, ix) = ndimage.distance_transform_edt(~inner, return_indices=True)
        C = frames[t, ..., :3].astype(np.float32)
        Fc = C[iy, ix]
        d = Fc - B
        a = ((C - B) * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-3)
        ok = band & ((d * d).sum(-1) > 100)  # F and B must differ to tell them apart
        out[t][ok] = np.clip(a[ok], 0, 1)
    return out


def _check_key(alpha: np.ndarray, what: str):
    fg = float((alpha > 0.5).mean())
    if fg < 1e-4:
        raise ValueError(f"{what} removed 100 % of pixels: no subject found (check the key colour / threshold)")
    if fg > 0.9999:
        raise ValueError(f"{what} removed 0 % of pixels: no background found (is the screen in the picture?)")


def _rgba(rgb: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    return np.concatenate([np.clip(rgb, 0, 255), alpha[..., None] * 255], -1).round().astype(np.uint8)


def isolate(frames: np.ndarray, s: KeySettings | None = None, progress: bool = False) -> tuple:
    """RGBA frames by the configured method (`chroma`, `median`, or `alpha` for frames that carry it)."""
    s = s or KeySettings()
    if s.method == "chroma":
        return chroma_key(frames, s, progress)
    if s.method == "median":
        return subtract_background(frames, s, progress=progress)
    if s.method == "alpha":
        if frames.shape[-1] != 4:
            raise ValueError(f"method 'alpha' needs RGBA frames, got {frames.shape[-1]} channels")
        alpha = frames[..., 3].astype(np.float32) / 255
        _check_key(alpha, "the frames' alpha")
        return frames, alpha
    raise ValueError(f"method must be 'chroma', 'median' or 'alpha', got {s.method!r}")


# --------------------------------------------------------------------------------------------------
# 3. crop and resize


def crop_box(alpha: np.ndarray, margin: float = 0.08) -> tuple:
    """One square box `(x0, y0, side)` around the subject in every frame (union of the boxes) plus
    `margin` of its size; warns when the subject touches the frame's border."""
    T, H, W = alpha.shape
    fg = (alpha > 0.5).any(0)
    ys, xs = np.nonzero(fg)
    if len(ys) == 0:
        raise ValueError("no subject in any frame (alpha is empty)")
    x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    if x0 == 0 or y0 == 0 or x1 == W or y1 == H:
        warnings.warn(f"the subject touches the frame border (box x {x0}-{x1}, y {y0}-{y1} of {W}x{H}): it may be cut off",
                      stacklevel=2)
    side = int(np.ceil(max(x1 - x0, y1 - y0) * (1 + 2 * margin)))
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    return int(round(cx - side / 2)), int(round(cy - side / 2)), side


def crop_and_resize(rgba: np.ndarray, box: tuple, size: int) -> np.ndarray:
    """Cut the square `box` out of every RGBA frame (transparent outside the frame) and resize to
    `size` with anti-aliasing (in premultiplied alpha). `(T, size, size, 4)` uint8."""
    import torch
    import torch.nn.functional as F

    x0, y0, side = box
    T, H, W, _ = rgba.shape
    canvas = np.zeros((T, side, side, 4), np.uint8)
    sx0, sy0, sx1, sy1 = max(x0, 0), max(y0, 0), min(x0 + side, W), min(y0 + side, H)
    canvas[:, sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0] = rgba[:, sy0:sy1, sx0:sx1]
    x = torch.as_tensor(canvas).float().div_(255).permute(0, 3, 1, 2)
    x = torch.cat([x[:, :3] * x[:, 3:], x[:, 3:]], 1)
    out = []
    for k in range(0, T, 32):
        out.append(F.interpolate(x[k:k + 32], size=(size, size), mode="bilinear", antialias=True, align_corners=False))
    y = torch.cat(out).clamp(0, 1)
    from .dataset import to_uint8

    return to_uint8(y)


# --------------------------------------------------------------------------------------------------
# 4. Algorithm 2


def read_batches(path) -> list:
    """Frame batches `(neutral_frame, prefix, suffix, num_samples)` from a JSON list (of lists or of
    objects with those keys) or a CSV file (a header row with those names, or four columns)."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"no frame-batch file at {p}")
    keys = ("neutral_frame", "prefix", "suffix", "num_samples")
    if p.suffix.lower() == ".json":
        raw = json.loads(p.read_text())
        rows = [[r[k] for k in keys] if isinstance(r, dict) else list(r) for r in raw]
    else:
        lines = [r for r in csv.reader(p.read_text().splitlines()) if r and not r[0].startswith("#")]
        if lines and not lines[0][0].strip().lstrip("-").isdigit():
            head = [h.strip() for h in lines[0]]
            rows = [[r[head.index(k)] for k in keys] for r in lines[1:]]
        else:
            rows = lines
    out = []
    for r in rows:
        if len(r) != 4:
            raise ValueError(f"{p}: a frame batch needs 4 numbers (neutral_frame, prefix, suffix, num_samples), got {r}")
        out.append(tuple(int(v) for v in r))
    if not out:
        raise ValueError(f"{p} holds no frame batches")
    return out


def algorithm2(num_frames: int, batches, n: int = 4, seed: int = 0) -> np.ndarray:
    """Algorithm 2: for every `(neutral_frame, prefix, suffix, num_samples)`, `num_samples` samples of
    the neutral frame followed by n frames drawn uniformly from [neutral − prefix, neutral + suffix].
    Returns frame indices `(N, n + 1)`. Seeded; errors name the offending batch."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    rng = np.random.default_rng(seed)
    rows = []
    for b in batches:
        neutral, prefix, suffix, num = (int(v) for v in b)
        lo, hi = neutral - prefix, neutral + suffix
        if min(prefix, suffix, num) < 0:
            raise ValueError(f"frame batch {tuple(b)}: prefix, suffix and num_samples must be >= 0")
        if not 0 <= neutral < num_frames or lo < 0 or hi >= num_frames:
            raise ValueError(f"frame batch {tuple(b)} reaches frames [{lo}, {hi}] but the clip has frames [0, {num_frames - 1}]")
        if hi - lo + 1 < n:
            raise ValueError(f"frame batch {tuple(b)}: its window of {hi - lo + 1} frames is smaller than n = {n}")
        idx = rng.integers(lo, hi + 1, size=(num, n))
        rows.append(np.concatenate([np.full((num, 1), neutral), idx], 1))
    return np.concatenate(rows) if rows else np.zeros((0, n + 1), np.int64)


def propose_neutral_frames(alpha: np.ndarray, k: int = 3) -> list:
    """Frames whose silhouette is closest (IoU) to the clip's mean silhouette — candidates for a
    person to confirm as neutral (bind) frames. Returns `[(frame, iou), …]`, best first."""
    mean = alpha.mean(0) > 0.5
    sil = alpha > 0.5
    inter = (sil & mean).sum((1, 2))
    union = (sil | mean).sum((1, 2))
    iou = inter / np.maximum(union, 1)
    order = np.argsort(-iou)[:k]
    return [(int(t), float(iou[t])) for t in order]


# --------------------------------------------------------------------------------------------------
# 5. the dataset file


def file_hash(path) -> str:
    p = Path(path)
    h = hashlib.sha256()
    files = sorted(q for q in p.iterdir() if q.is_file()) if p.is_dir() else [p]
    for q in files:
        h.update(q.name.encode())
        h.update(q.read_bytes())
    return h.hexdigest()


def downscale(frames: np.ndarray, max_side: int) -> np.ndarray:
    """Frames `(T, H, W, C)` shrunk (anti-aliased) so that their longer side is at most `max_side`."""
    import torch
    import torch.nn.functional as F

    T, H, W, C = frames.shape
    f = max_side / max(H, W)
    if f >= 1:
        return frames
    size = (max(1, round(H * f)), max(1, round(W * f)))
    out = []
    for k in range(0, T, 16):
        x = torch.as_tensor(frames[k:k + 16]).permute(0, 3, 1, 2).float()
        out.append(F.interpolate(x, size=size, mode="bilinear", antialias=True, align_corners=False).round().clamp(0, 255)
                   .byte().permute(0, 2, 3, 1).numpy())
    return np.concatenate(out)


def make_dataset_b(source, batches, out, size: int = 64, n: int = 4, seed: int = 0, settings: KeySettings | None = None,
                   margin: float = 0.08, max_frames: int | None = None, quiet: bool = False, work_side: int = 480) -> Path:
    """Frames -> isolated subject -> crop -> Algorithm 2 -> a `.npz` in the shared schema (no ground
    truth), written atomically. `batches`: a list of tuples or a JSON/CSV file. Frames are first
    shrunk so that their longer side is at most `work_side` (keying full-HD frames at full size
    needed 11 GB for 100 frames, and the samples are only S pixels wide)."""
    from . import __version__, dataset

    if size < 16:
        raise ValueError(f"size S must be >= 16 pixels, got {size}")
    s = settings or KeySettings()
    if isinstance(batches, (str, Path)):
        batches = read_batches(batches)
    frames, info = read_frames(source, max_frames, progress=not quiet)
    if not quiet:
        print(f"{info['source']}: {info['frames']} frames, {info['size'][0]}x{info['size'][1]}, fps {info['fps']}")
    idx = algorithm2(info["frames"], batches, n, seed)  # check the batches before the slow keying
    frames = downscale(frames, max(work_side, 2 * size))
    rgba, alpha = isolate(frames, s, progress=not quiet)
    box = crop_box(alpha, margin)
    small = crop_and_resize(rgba, box, size)  # (T, S, S, 4)
    arrays = {"bind": small[idx[:, 0]], "targets": small[idx[:, 1:]]}
    meta = {"generator": "dataset_b", "source": str(source), "source_sha256": file_hash(source), "frames": info["frames"],
            "fps": info["fps"], "batches": [list(map(int, b)) for b in batches], "n": n, "size": size, "seed": seed,
            "keying": asdict(s), "crop_box": list(box), "work_size": list(frames.shape[1:3]), "margin": margin,
            "deeprig_lite": __version__}
    path = dataset.save(out, arrays, meta)
    if not quiet:
        print(f"wrote {path}: {len(idx)} samples of {n} + 1 frames at {size}x{size}")
    return path
