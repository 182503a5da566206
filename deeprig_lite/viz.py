"""Figures: premultiplied images for display, colourised attachment weights, grids, skeleton overlays.

Helpers take an `ax` and draw into it so figures compose; `savefig` writes into the figure folder
(`DEEPRIG_FIG_DIR`, default `runs/figures`) so notebooks leave their pictures on disk.
"""

import os
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch

_CMAP = plt.get_cmap("tab20")
# one saturated colour per Dataset A part (`characters.PART_NAMES`' order), neighbours far apart in hue: pelvis, chest,
# head; left upper arm, forearm, hand; right ...; left thigh, shin, foot; right ... (Kelly's colours of maximum contrast,
# then a few of Glasbey's)
PART_COLOURS = np.array([
    [0.53, 0.34, 0.57], [0.95, 0.76, 0.00], [0.91, 0.56, 0.67],
    [0.00, 0.40, 0.65], [0.95, 0.52, 0.00], [0.55, 0.71, 0.00],
    [0.75, 0.00, 0.20], [0.00, 0.53, 0.34], [0.63, 0.79, 0.95],
    [0.00, 0.75, 0.80], [0.10, 0.15, 0.45], [0.53, 0.18, 0.09],
    [0.97, 0.58, 0.47], [0.38, 0.31, 0.59], [0.30, 0.55, 0.95],
], dtype=np.float32)
UNMATCHED = np.array([0.62, 0.62, 0.62], dtype=np.float32)  # channels matched to no part: greys around this


def palette(m: int) -> np.ndarray:
    """`(m, 3)` distinct colours for weight channels (tab20, cycled)."""
    return np.array([_CMAP(j % 20)[:3] for j in range(m)], dtype=np.float32)


def part_palette(P: int) -> np.ndarray:
    """`(P, 3)` colours for ground-truth parts: `PART_COLOURS`, then tab20 beyond them."""
    return np.concatenate([PART_COLOURS, palette(max(0, P - len(PART_COLOURS))).reshape(-1, 3)])[:P]


def matched_palette(weights, parts) -> tuple:
    """Colours for the channels of one character's weights `(m, H, W)` that has ground-truth `parts (H, W)` (-1 background):
    each channel the colour of the part it is matched to (`metrics.match_channels`, Hungarian on IoU; `part_palette`), a
    channel matched to none, or to a part it does not cover, a grey of its own. Returns `((m, 3) colours, unmatched channel
    indices)`: draw the ground truth with `part_palette` beside it and the two read alike."""
    from . import metrics

    w, par = torch.as_tensor(_np(weights)), torch.as_tensor(_np(parts)).long()
    m = w.shape[0]
    P = max(int(par.max()) + 1, 1)
    match = metrics.match_channels(w, par, P)
    owned = {c: p for p, c in match["assignment"].items() if match["iou"][c, p] > 0}
    unmatched = [c for c in range(m) if c not in owned]
    colours = np.zeros((m, 3), dtype=np.float32)
    colours[list(owned)] = part_palette(P)[list(owned.values())]
    # greys from light to dark, so that two unmatched channels still differ
    colours[unmatched] = UNMATCHED * (np.linspace(1.25, 0.75, len(unmatched)) if len(unmatched) > 1 else np.ones(1))[:, None]
    return colours.clip(0, 1), unmatched


def _np(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().float().numpy()
    return np.asarray(x)


def to_display(img, background=None) -> np.ndarray:
    """Premultiplied `(C, H, W)` (C = 3 or 4, tensor or array) -> `(H, W, 4)` straight RGBA for imshow,
    or `(H, W, 3)` composited over `background` (an RGB triple) when given."""
    a = _np(img)
    if a.ndim != 3 or a.shape[0] not in (1, 3, 4):
        raise ValueError(f"image must be (C, H, W) with C in 1, 3, 4, got {a.shape}")
    a = np.clip(a, 0, 1)
    if a.shape[0] == 1:
        a = np.repeat(a, 3, 0)
    if a.shape[0] == 3:
        return np.moveaxis(a, 0, -1)
    rgb, alpha = a[:3], a[3:4]
    if background is not None:
        bg = np.asarray(background, dtype=np.float32).reshape(3, 1, 1)
        return np.moveaxis(rgb + (1 - alpha) * bg, 0, -1).clip(0, 1)
    straight = np.where(alpha > 1e-6, rgb / np.maximum(alpha, 1e-6), 0).clip(0, 1)
    return np.moveaxis(np.concatenate([straight, alpha]), 0, -1)


def colorize_weights(weights, alpha=None, colours=None) -> np.ndarray:
    """Weights `(m, H, W)` -> `(H, W, 3)`: each pixel the weight-blended channel colours (`colours (m, 3)`, default
    `palette`; `matched_palette` colours them as the ground-truth parts they are matched to); outside the character
    (`alpha (H, W)` given) white."""
    w = _np(weights)
    if w.ndim != 3:
        raise ValueError(f"weights must be (m, H, W), got {w.shape}")
    colours = palette(w.shape[0]) if colours is None else np.asarray(colours, dtype=np.float32)
    if colours.shape != (w.shape[0], 3):
        raise ValueError(f"colours must be (m={w.shape[0]}, 3), got {colours.shape}")
    rgb = np.einsum("mhw,mc->hwc", w, colours)
    if alpha is not None:
        a = _np(alpha)[..., None]
        rgb = rgb * a + (1 - a)
    return rgb.clip(0, 1)


def colorize_parts(parts, alpha=None) -> np.ndarray:
    """Ground-truth part labels `(H, W)` (-1 background) -> `(H, W, 3)` in `part_palette`: the idealised weights
    (`characters.idealised_weights`, each background pixel its nearest part, which the soft edge shows) colourised; outside
    the character (`alpha` given) white."""
    from .characters import idealised_weights

    par = torch.as_tensor(_np(parts)).long()
    ideal = idealised_weights(par[None], num_parts=max(int(par.max()) + 1, 1))[0]  # (P, H, W)
    return colorize_weights(ideal, alpha, part_palette(ideal.shape[0]))


def weights_and_parts(ax_weights, ax_parts, weights, parts, alpha=None, titles=("weights", "ground-truth parts")) -> list:
    """Draw one character's weights `(m, H, W)` coloured as the parts they are matched to (`matched_palette`) and its
    ground-truth `parts (H, W)` in the same colours (`colorize_parts`); the weights' title counts the unmatched (grey)
    channels. Returns those channels."""
    colours, unmatched = matched_palette(weights, parts)
    note = f" ({len(unmatched)} grey: unmatched)" if unmatched else ""
    show(ax_weights, colorize_weights(weights, alpha, colours), (titles[0] or "") + note or None)
    show(ax_parts, colorize_parts(parts, alpha), titles[1])
    return unmatched


def show(ax, img, title: str | None = None, **kw):
    """Draw one premultiplied image `(C, H, W)` (or an `(H, W[, 3])` array) into `ax`."""
    a = _np(img)
    if a.ndim == 3 and a.shape[0] in (1, 3, 4) and a.shape[-1] not in (3, 4):
        a = to_display(a, **kw)
    ax.imshow(a, interpolation="nearest", cmap=None if a.ndim == 3 else "gray")
    ax.set_axis_off()
    if title:
        ax.set_title(title, fontsize=9)
    return ax


def image_grid(images, titles=None, ncols: int | None = None, size: float = 2.0, suptitle: str | None = None):
    """A figure with one image per cell (`show` each); returns `(fig, axs)`."""
    images = list(images)
    ncols = ncols or len(images)
    nrows = (len(images) + ncols - 1) // ncols
    fig, axs = plt.subplots(nrows, ncols, figsize=(size * ncols, size * nrows + (0.3 if suptitle else 0)), squeeze=False)
    for k, ax in enumerate(axs.flat):
        if k < len(images):
            show(ax, images[k], titles[k] if titles else None)
        else:
            ax.set_axis_off()
    if suptitle:
        fig.suptitle(suptitle)
    fig.tight_layout()
    return fig, axs


def weight_legend(ax, names, ncol: int = 1):
    """A colour legend for weight channels."""
    from matplotlib.patches import Patch

    cols = palette(len(names))
    ax.legend(handles=[Patch(color=c, label=n) for c, n in zip(cols, names)], loc="center left",
              bbox_to_anchor=(1.0, 0.5), fontsize=7, ncol=ncol, frameon=False)


def draw_skeleton(ax, joints, parents, color="k", labels=None):
    """Bones from each joint to its parent and a marker per joint; joints `(P, 2)` pixel (x, y)."""
    j = _np(joints)
    for c, p in enumerate(np.asarray(parents)):
        if p >= 0:
            ax.plot([j[p, 0], j[c, 0]], [j[p, 1], j[c, 1]], "-", color=color, lw=1.2)
    ax.plot(j[:, 0], j[:, 1], "o", ms=3, color=color, mec="w", mew=0.5)
    if labels:
        for (x, y), t in zip(j, labels):
            ax.annotate(t, (x, y), fontsize=6, xytext=(2, 2), textcoords="offset points")


def fig_dir() -> Path:
    d = Path(os.environ.get("DEEPRIG_FIG_DIR", "runs/figures"))
    d.mkdir(parents=True, exist_ok=True)
    return d


def savefig(fig, name: str) -> Path:
    """Save `fig` as `<fig_dir>/<name>.png` and return the path."""
    path = fig_dir() / f"{name}.png"
    fig.savefig(path, dpi=110, bbox_inches="tight")
    return path


def plot_history(history: list, path: Path):
    """A run's `loss.png` (Fig. 4-2/4-4): train loss blue, test loss orange, per epoch (the epochs' records of
    `history.jsonl`; the kept rig's closing record has no train loss)."""
    history = [h for h in history if "train_loss" in h]
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ep = [h["epoch"] for h in history]
    ax.plot(ep, [h["train_loss"] for h in history], color="tab:blue", label="train")
    ax.plot(ep, [h["test_loss"] for h in history], color="tab:orange", label="test")
    ax.set_xlabel("epoch")
    ax.set_ylabel("L2 loss (Eq. 3.3)")
    ax.set_yscale("log")
    ax.legend()
    ax.set_title("Loss per epoch (cf. Fig. 4-2)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def save_snapshot(stack, out, path: Path, title: str):
    """A run's snapshot (Fig. 4-1) of the first test stack `(B, n+1, C, S, S)` and Procedure A's output `out` of it."""
    n = stack.shape[1] - 1
    fig, axs = plt.subplots(2, n + 1, figsize=(1.8 * (n + 1), 3.8))
    show(axs[0, 0], stack[0, 0], "bind")
    show(axs[1, 0], colorize_weights(out.weights[0], stack[0, 0, 3] if stack.shape[2] == 4 else None), "weights")
    for k in range(n):
        show(axs[0, k + 1], stack[0, k + 1], f"target {k + 1}")
        show(axs[1, k + 1], out.output[0, k].clamp(0, 1), f"output {k + 1}")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
