"""Characters from image files: the one reader of every command that takes a character's picture (`weights --image`,
`animate --image`), and the way back from the model's frame to the picture's own.

A trained rig sees its characters framed one way: `S × S` pixels, the character of a typical height and place
(`framing_of`, measured on the run's training data and kept in its `config.json`). People's pictures are any size, the
character anywhere on the canvas, with or without alpha. `read` takes PNG / WebP / TIFF / JPEG, 8 or 16 bits, palette,
grey with or without alpha; where there is no alpha it removes a plain background (the colour of the image's border,
as Dataset B keys its frames) and says so, and refuses one that is not plain. `frame` finds the character by its
alpha, cuts the square around it that puts it at the training height and centre, and shrinks that square to `S` in
bounded memory (block means over strips, then each model pixel's footprint: a 4,000² drawing costs tens of MB, not GB).
`Framed.weights_rows` maps the model's weights `(m, S, S)` back onto the picture's pixels (bilinear, so they stay a
partition of unity), zero outside the character; `write_weights` streams them into an `.npz` and `write_colours`
draws them at the picture's size.
"""

import io
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

STRIP = 64  # rows of the picture handled at once (the weights: m × STRIP × W floats)
PLAIN_SPREAD = 24.0  # a border whose colours lie within this distance (of 255, RGB) of their median in 95 % of its pixels is plain
KEY_TOLERANCE, KEY_SOFTNESS = 30.0, 20.0  # keyed alpha: 0 within the tolerance of the border's colour, 1 beyond it + the softness
FIT = 0.95  # the framed character's longer side is at most this fraction of S


class ImageError(ValueError):
    """A picture that cannot be a character (unreadable, empty, no plain background): the message says why."""


@dataclass
class Picture:
    """A character's picture as read: `rgb (H, W, 3)` and `alpha (H, W)` in the file's own integers (`peak` is full
    scale: 255 or 65535), and what the reader did to get them (`note`, e.g. the background it removed)."""

    rgb: np.ndarray
    alpha: np.ndarray
    peak: int
    note: str = ""

    @property
    def shape(self) -> tuple:
        return self.alpha.shape


def _pil_array(im) -> tuple:
    """A PIL image -> `(array (H, W, C) with C in 1-4, full scale)`."""
    if im.mode in ("I;16", "I;16B", "I;16L", "I;16N", "I"):  # 16-bit grey (Pillow keeps 16-bit colour PNGs at 8 bits)
        a = np.asarray(im)
        return np.clip(a, 0, 65535).astype(np.uint16)[..., None], 65535
    if im.mode == "F":
        return (np.clip(np.asarray(im), 0, 1) * 65535).round().astype(np.uint16)[..., None], 65535
    has_alpha = im.mode in ("RGBA", "LA", "PA", "La", "RGBa") or "transparency" in im.info
    return np.asarray(im.convert("RGBA" if has_alpha else "RGB")), 255


def _array(source) -> tuple:
    """The pixels `(H, W, C)` of a file (a path) or of its bytes, and their full scale (255 or 65535)."""
    if not isinstance(source, (bytes, bytearray)) and Path(source).suffix.lower() in (".tif", ".tiff"):
        import tifffile

        a = np.asarray(tifffile.imread(source))
        if a.ndim == 3 and a.shape[0] in (1, 2, 3, 4) and a.shape[-1] not in (1, 2, 3, 4):
            a = np.moveaxis(a, 0, -1)  # planar TIFF
        if a.dtype.kind == "f":
            a = (np.clip(a, 0, 1) * 65535).round().astype(np.uint16)
        if a.dtype not in (np.uint8, np.uint16):
            raise ImageError(f"{source}: TIFF pixels of type {a.dtype} are not supported (8- or 16-bit, or float in [0, 1])")
        return (a if a.ndim == 3 else a[..., None]), 255 if a.dtype == np.uint8 else 65535
    from PIL import Image

    with Image.open(io.BytesIO(source) if isinstance(source, (bytes, bytearray)) else source) as im:
        im.load()
        return _pil_array(im)


def read(source) -> Picture:
    """A character's picture from a file path or the file's bytes. Grey becomes RGB; without alpha, the plain
    background is removed (`key_background`)."""
    name = "the image" if isinstance(source, (bytes, bytearray)) else str(source)
    if not isinstance(source, (bytes, bytearray)):
        path = Path(source)
        if not path.exists():
            raise ImageError(f"no image file at {path}")
        if path.is_dir():
            raise ImageError(f"{path} is a folder, not an image file")
        if path.stat().st_size == 0:
            raise ImageError(f"{path} is empty (0 bytes)")
    try:
        a, peak = _array(source)
    except ImageError:
        raise
    except Exception as e:  # PIL's UnidentifiedImageError, truncated files, ...
        raise ImageError(f"cannot read {name} as an image ({type(e).__name__}: {e})") from e
    if a.ndim != 3 or a.shape[0] == 0 or a.shape[1] == 0:
        raise ImageError(f"{name} has no pixels (shape {a.shape})")
    C = a.shape[-1]
    if C in (1, 2):  # grey, grey + alpha
        a = np.concatenate([a[..., :1].repeat(3, -1), a[..., 1:]], -1)
    elif C not in (3, 4):
        raise ImageError(f"{name} has {C} channels per pixel; a character is RGB(A) or grey (+ alpha)")
    if a.shape[-1] == 4 and (a[..., 3] < peak).any():
        picture = Picture(a[..., :3], a[..., 3], peak)
    else:  # no alpha, or an alpha opaque everywhere: the background is in the colours
        alpha, note = key_background(a[..., :3], peak)
        picture = Picture(a[..., :3], alpha, peak, note if a.shape[-1] == 3 else note.replace("no alpha channel", "an opaque alpha"))
    if not (picture.alpha >= picture.peak / 2).any():
        raise ImageError(f"{name}: no character (its alpha is transparent everywhere)")
    return picture


def key_background(rgb: np.ndarray, peak: int = 255) -> tuple:
    """An image without alpha: `(alpha (H, W) in the image's integers, note)`, keyed on the colour of its border where
    that is one plain colour (alpha from the distance to it, soft over `KEY_SOFTNESS`; the largest parts kept and their
    holes filled, as Dataset B's key does); an `ImageError` where the border is not plain."""
    from .video import KeySettings, _clean

    H, W, _ = rgb.shape
    k = max(1, min(H, W) // 100)  # the border ring: 1 % of the shorter side
    ring = np.concatenate([rgb[:k].reshape(-1, 3), rgb[-k:].reshape(-1, 3), rgb[:, :k].reshape(-1, 3), rgb[:, -k:].reshape(-1, 3)])
    ring = ring.astype(np.float32) * (255.0 / peak)
    colour = np.median(ring, 0)
    spread = float(np.percentile(np.linalg.norm(ring - colour, axis=1), 95))
    if spread > PLAIN_SPREAD or min(H, W) < 8:
        raise ImageError(f"the image has no alpha channel and its background is not one plain colour (the border's colours spread "
                         f"{spread:.0f} of 255 around RGB {tuple(int(c) for c in colour)}): save the character with a "
                         f"transparent background (RGBA PNG)")
    alpha = np.empty((H, W), np.float32)
    for r in range(0, H, STRIP):
        d = np.linalg.norm(rgb[r:r + STRIP].astype(np.float32) * (255.0 / peak) - colour, axis=-1)
        alpha[r:r + STRIP] = np.clip((d - KEY_TOLERANCE) / KEY_SOFTNESS, 0, 1)
    alpha = _clean(alpha[None], KeySettings(components=1, close_radius=0))[0]  # holes are filled; gaps between limbs stay
    fg = float((alpha > 0.5).mean())
    if fg > 0.98:
        raise ImageError("the image has no alpha channel and nothing in it differs from its border's colour; save the character "
                         "with a transparent background (RGBA PNG)")
    note = (f"no alpha channel: removed the plain background of RGB {tuple(int(c) for c in colour)} (the border's colour); "
            f"{100 * fg:.0f} % of the pixels are the character")
    return (alpha * peak).round().astype(np.uint16 if peak > 255 else np.uint8), note


# --------------------------------------------------------------------------------------------------
# framing


def straight_rgba(bind: torch.Tensor) -> np.ndarray:
    """A premultiplied character `(4, S, S)` -> straight RGBA uint8 `(S, S, 4)`, as a picture file holds it."""
    a = bind[3:].clamp(min=1e-6)
    rgb = torch.where(bind[3:] > 0, bind[:3] / a, torch.zeros_like(bind[:3]))
    return (torch.cat([rgb, bind[3:]]).clamp(0, 1).permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)


def framing_of(bind: torch.Tensor) -> dict:
    """How a set of bind images `(N, 4, S, S)` frames its characters: the median height of the box of their opaque pixels
    (alpha ≥ 0.5) and the median centre of those boxes, as fractions of S."""
    fg = bind[:, 3] >= 0.5  # (N, S, S)
    S = bind.shape[-1]
    rows, cols = fg.any(2), fg.any(1)  # (N, S)
    keep = rows.any(1)
    if not keep.any():
        raise ValueError("no character in the bind images (their alpha is empty)")
    idx = torch.arange(S)
    box = []
    for occupied in (rows[keep], cols[keep]):
        first = torch.where(occupied, idx, S).min(1).values
        last = torch.where(occupied, idx, -1).max(1).values + 1
        box.append((first.float(), last.float()))
    (y0, y1), (x0, x1) = box
    med = lambda t: float(t.median()) / S
    return {"height": med(y1 - y0), "cy": med((y0 + y1) / 2), "cx": med((x0 + x1) / 2), "size": S}


@dataclass
class Framed:
    """A picture framed for a rig: `bind (1, 4, S, S)` premultiplied, the square of the picture it shows (`top`, `left`,
    `side`, in the picture's pixel units, fractional; it may reach past the picture's edges, where it is transparent),
    and the picture. A picture point `(y, x)` is at `((y - top) * S / side, (x - left) * S / side)` in the model's frame."""

    bind: torch.Tensor
    top: float
    left: float
    side: float
    picture: Picture

    @property
    def S(self) -> int:
        return self.bind.shape[-1]

    def describe(self) -> str:
        H, W = self.picture.shape
        return (f"the model saw the character at {self.S}x{self.S}: the {self.side:.0f}-pixel square at (x {self.left:.0f}, "
                f"y {self.top:.0f}) of the {W}x{H} image, scaled by {self.S / self.side:.3g}")

    def to_model(self, points) -> np.ndarray:
        """Picture points `(..., 2)` (x, y; the picture's edges at 0 and W, H) -> the model's pixel coordinates (pixel
        centres at integers, as `transforms` has them)."""
        return (np.asarray(points, np.float64) - [self.left, self.top]) * (self.S / self.side) - 0.5

    def to_picture(self, points) -> np.ndarray:
        """The model's pixel coordinates `(..., 2)` -> picture points (the inverse of `to_model`)."""
        return (np.asarray(points, np.float64) + 0.5) * (self.side / self.S) + [self.left, self.top]

    def weights_at(self, weights: torch.Tensor, points) -> np.ndarray:
        """The weights `(m, S, S)` of the model's frame at picture points `(V, 2)`, bilinear: `(V, m)`."""
        grid = torch.as_tensor((2 * self.to_model(points) + 1) / self.S - 1, dtype=torch.float32)[None, None]  # (1, 1, V, 2)
        w = F.grid_sample(weights[None].float(), grid, mode="bilinear", padding_mode="border", align_corners=False)
        return w[0, :, 0].T.numpy().astype(np.float64)

    def _taps(self, pixels: np.ndarray, start: float) -> tuple:
        """Picture pixel indices along one axis -> bilinear taps into the model frame: `(i0, i1, frac)`."""
        u = np.clip((pixels + 0.5 - start) * (self.S / self.side) - 0.5, 0, self.S - 1)  # model pixel index (centres at i + 0.5)
        i0 = np.floor(u).astype(np.int64)
        return i0, np.minimum(i0 + 1, self.S - 1), torch.as_tensor(u - i0, dtype=torch.float32)

    def weights_rows(self, weights: torch.Tensor, r0: int, r1: int) -> torch.Tensor:
        """The weights `(m, S, S)` of the model's frame on the picture's rows `r0:r1`: `(m, r1 - r0, W)`, bilinear (a
        partition of unity) on the character, zero where its alpha is 0."""
        H, W = self.picture.shape
        y0, y1, fy = self._taps(np.arange(r0, r1), self.top)
        x0, x1, fx = self._taps(np.arange(W), self.left)
        w = weights.float()
        rows = w[:, y0] * (1 - fy)[None, :, None] + w[:, y1] * fy[None, :, None]  # (m, r, S)
        out = rows[:, :, x0] * (1 - fx) + rows[:, :, x1] * fx  # (m, r, W)
        return out * torch.as_tensor(self.picture.alpha[r0:r1] > 0)[None]


def _resampler(start: float, side: float, S: int, origin: int, k: int, n: int) -> torch.Tensor:
    """`(S, n)`: each model pixel of the square `[start, start + side)` (picture units) from the `n` block means of `k`
    picture pixels from `origin`: where the square shrinks, the mean over the model pixel's footprint (its coverage, as
    Dataset A renders); where it grows, bilinear."""
    f = side / (S * k)  # a model pixel's footprint, in blocks
    a = (start + torch.arange(S, dtype=torch.float64) * side / S - origin) / k  # (S,) where each footprint starts
    j = torch.arange(n, dtype=torch.float64)[None]
    if f >= 1:
        t = (torch.minimum(j + 1, a[:, None] + f) - torch.maximum(j, a[:, None])).clamp(min=0)
    else:
        t = (1 - (j + 0.5 - (a[:, None] + f / 2)).abs()).clamp(min=0)
    return (t / t.sum(1, keepdim=True)).float()


def frame(picture: Picture, S: int, framing: dict) -> Framed:
    """Cut the square of `picture` that puts its character (the box of alpha ≥ 0.5) at `framing`'s height and centre
    (`framing_of`; its longer side at most `FIT` of S), resampled to `S × S` premultiplied RGBA: block means of `k`
    pixels (strip by strip, in bounded memory), then each model pixel's footprint at the square's exact, fractional place."""
    H, W = picture.shape
    opaque = picture.alpha >= picture.peak / 2
    ys, xs = np.flatnonzero(opaque.any(1)), np.flatnonzero(opaque.any(0))
    h, w = ys[-1] + 1 - ys[0], xs[-1] + 1 - xs[0]
    side = float(max(h / framing["height"], max(h, w) / FIT))  # picture pixels shown as S model pixels
    px = side / S  # picture pixels per model pixel
    # the box's centre at the framing's, moved by less than a model pixel so that the box's top-left corner falls on a
    # model pixel's corner: a picture drawn at k times the size (or moved) gives the model the same image
    top = ys[0] - round((ys[0] - ((ys[0] + ys[-1] + 1) / 2 - framing["cy"] * side)) / px) * px
    left = xs[0] - round((xs[0] - ((xs[0] + xs[-1] + 1) / 2 - framing["cx"] * side)) / px) * px
    k = max(1, int(side // (4 * S)))  # then the footprints span at most ~4 blocks
    oy, ox = int(np.floor(top)) - k, int(np.floor(left)) - k
    n = int(np.ceil(side / k)) + 3  # the square and a block either side
    blocks = np.zeros((n, n, 4), np.float32)  # block means, premultiplied; transparent past the picture's edges
    c0, c1 = max(ox, 0), min(ox + n * k, W)
    rows = max(1, STRIP // k)
    for b0 in range(0, n, rows):
        b1 = min(n, b0 + rows)
        r0, r1 = max(oy + b0 * k, 0), min(oy + b1 * k, H)
        if r1 <= r0 or c1 <= c0:
            continue
        strip = np.zeros(((b1 - b0) * k, n * k, 4), np.float32)
        a = picture.alpha[r0:r1, c0:c1].astype(np.float32) / picture.peak
        dst = strip[r0 - oy - b0 * k:r1 - oy - b0 * k, c0 - ox:c1 - ox]
        dst[..., :3] = picture.rgb[r0:r1, c0:c1].astype(np.float32) * (a / picture.peak)[..., None]
        dst[..., 3] = a
        blocks[b0:b1] = strip.reshape(b1 - b0, k, n, k, 4).mean((1, 3))
    Ry, Rx = _resampler(top, side, S, oy, k, n), _resampler(left, side, S, ox, k, n)  # (S, n)
    x = torch.as_tensor(blocks).permute(2, 0, 1)  # (4, n, n)
    bind = (Ry @ x @ Rx.T).clamp(0, 1)[None]  # (1, 4, S, S)
    return Framed(bind.contiguous(), float(top), float(left), side, picture)


# --------------------------------------------------------------------------------------------------
# writing the weights in the picture's frame


def write_weights(path, framed: Framed, weights: torch.Tensor) -> tuple:
    """`path` (.npz): `weights (1, m, H, W)` float32 in the picture's frame (written strip by strip: bounded memory),
    `model_weights (1, m, S, S)` as the model gave them and `square` (top, left, side). Written to a temporary file and
    renamed. Returns the shape of `weights`."""
    from numpy.lib import format as npy

    from .runs import atomic_path

    H, W = framed.picture.shape
    m = weights.shape[0]
    with atomic_path(path) as tmp, zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1,
                                                   allowZip64=True) as zf:
        with zf.open("weights.npy", "w", force_zip64=True) as f:
            npy.write_array_header_2_0(f, {"descr": "<f4", "fortran_order": False, "shape": (1, m, H, W)})
            for j in range(m):
                for r in range(0, H, STRIP):
                    f.write(framed.weights_rows(weights[j:j + 1], r, min(H, r + STRIP)).numpy().astype("<f4").tobytes())
        for name, arr in (("model_weights", weights[None].numpy().astype(np.float32)),
                          ("square", np.array([framed.top, framed.left, framed.side], np.float64))):
            with zf.open(name + ".npy", "w") as f:
                npy.write_array(f, arr)
    return (1, m, H, W)


def write_colours(path, framed: Framed, weights: torch.Tensor) -> None:
    """A PNG of the weights at the picture's size (`viz.colorize_weights`, transparent outside the character)."""
    from PIL import Image

    from .runs import atomic_path
    from .viz import colorize_weights

    H, W = framed.picture.shape
    img = np.zeros((H, W, 4), np.uint8)
    for r in range(0, H, STRIP):
        r1 = min(H, r + STRIP)
        rgb = colorize_weights(framed.weights_rows(weights, r, r1))
        img[r:r1, :, :3] = (rgb * 255 + 0.5).astype(np.uint8)
        img[r:r1, :, 3] = (framed.picture.alpha[r:r1].astype(np.float32) * (255.0 / framed.picture.peak) + 0.5).astype(np.uint8)
    with atomic_path(path) as tmp:
        Image.fromarray(img, "RGBA").save(tmp, format="PNG")
