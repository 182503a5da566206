"""Measuring attachment weights against ground truth (thesis §4.3; the thesis reports no numbers,
we do). Learned channels come in arbitrary order, so every part-level metric first matches channels
to ground-truth parts with the Hungarian algorithm on IoU.

- part mIoU: argmax of the weights inside the character vs the ground-truth part map, mean over
  ground-truth parts of the matched IoU (an unmatched part counts 0);
- grouped channels (§5.1.1, Fig. 5-1): channels whose argmax region covers >= 30 % of two or more
  parts; split parts: parts of which no channel holds >= 70 %;
- disconnected channels: argmax regions with more than one connected component;
- weight properties: partition-of-unity error, the mean share of a channel's mass outside the
  silhouette, mean influences (channels with w > 0.05) per character pixel, unused channels;
- reconstruction of target stacks: MSE, PSNR and SSIM;
- rig error on novel poses: deform the bind image with the weights (extended from the opaque pixels
  outwards, as a rig moves its pixels) and the matched ground-truth
  transforms of poses never seen, against the idealised weights and the ground-truth render:
  PSNR (also of the cut-out rig: every pixel wholly on its largest channel), and the mean / max
  displacement of the character's pixels.
"""

import math
import warnings

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from . import characters, procedure, rigging, skeleton, skinning, transforms


def iou_matrix(pred: np.ndarray, parts: np.ndarray, m: int, P: int) -> np.ndarray:
    """`(m, P)` IoU between predicted regions (label map, -1 outside) and ground-truth parts."""
    fg = parts >= 0
    p = np.where(fg, pred, -1)
    inter = np.zeros((m, P))
    ok = fg & (p >= 0)
    np.add.at(inter, (p[ok], parts[ok]), 1)
    area_p = np.bincount(p[ok], minlength=m)[:m]
    area_g = np.bincount(parts[fg], minlength=P)[:P]
    union = area_p[:, None] + area_g[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1), 0.0)


def match_channels(weights: torch.Tensor, parts: torch.Tensor, P: int | None = None) -> dict:
    """Hungarian matching of channels to parts on IoU for one character.

    weights `(m, H, W)`, parts `(H, W)` int (-1 background). Returns `{"assignment": {part: channel},
    "iou": (m, P) matrix, "pred": label map}`."""
    m = weights.shape[0]
    par = parts.cpu().numpy().astype(np.int64)
    if P is None:
        P = int(par.max()) + 1 if (par >= 0).any() else 0
    pred = weights.argmax(0).cpu().numpy()
    iou = iou_matrix(pred, par, m, P)
    rows, cols = linear_sum_assignment(-iou)
    return {"assignment": {int(c): int(r) for r, c in zip(rows, cols)}, "iou": iou, "pred": np.where(par >= 0, pred, -1)}


def _cover(pred: np.ndarray, parts: np.ndarray, m: int, P: int) -> np.ndarray:
    """`(m, P)` share of each part's pixels that each channel's region holds."""
    fg = parts >= 0
    c = np.zeros((m, P))
    np.add.at(c, (pred[fg], parts[fg]), 1)
    return c / np.maximum(np.bincount(parts[fg], minlength=P)[:P], 1)[None]


def part_metrics(weights: torch.Tensor, parts: torch.Tensor, min_component: int = 3, P: int | None = None) -> dict:
    """Part-level metrics of one character: `part_miou`, `per_part_iou` (NaN for parts not in the
    image), `grouped_channels`, `split_parts`, `disconnected_channels`, and the matching.
    P: the number of ground-truth parts (default: the largest label + 1)."""
    from skimage import measure

    mt = match_channels(weights, parts, P)
    iou, pred = mt["iou"], mt["pred"]
    m, P = iou.shape
    par = parts.cpu().numpy().astype(np.int64)
    present = np.bincount(par[par >= 0], minlength=P)[:P] > 0
    per_part = [(float(iou[mt["assignment"][j], j]) if j in mt["assignment"] else 0.0) if present[j] else float("nan")
                for j in range(P)]
    cover = _cover(np.where(par >= 0, pred, 0), par, m, P)
    grouped = int(((cover >= 0.3) & present[None]).sum(1).__ge__(2).sum())
    split = int(((cover.max(0) < 0.7) & present).sum())
    disconnected = 0
    for i in range(m):
        region = pred == i
        if region.sum() == 0:
            continue
        lab = measure.label(region, connectivity=2)
        sizes = np.bincount(lab.ravel())[1:]
        disconnected += int((sizes >= min_component).sum() > 1)
    return {"part_miou": float(np.nanmean(per_part)) if present.any() else 0.0, "per_part_iou": per_part,
            "grouped_channels": grouped, "split_parts": split, "disconnected_channels": disconnected,
            "assignment": mt["assignment"]}


def weight_properties(weights: torch.Tensor, alpha: torch.Tensor) -> dict:
    """weights `(m, H, W)`, alpha `(H, W)`: `pou_error` (mean |Σ_j w_j − 1|), `mass_outside` (mean over
    channels of the share of a channel's mass outside the silhouette), `influences` (mean number of
    channels with w > 0.05 per character pixel), `unused_channels` (< 1 % of the character's mass)."""
    fg = alpha > 0.5
    mass = weights.sum((1, 2)).clamp_min(1e-9)
    inside = (weights * fg).sum((1, 2))
    share = inside / inside.sum().clamp_min(1e-9)
    return {"pou_error": float((weights.sum(0) - 1).abs().mean()),
            "mass_outside": float((1 - inside / mass).mean()),
            "influences": float((weights > 0.05).sum(0)[fg].float().mean()) if fg.any() else 0.0,
            "unused_channels": int((share < 0.01).sum())}


def reconstruction(output: torch.Tensor, targets: torch.Tensor) -> dict:
    """Output stack vs targets, `(N, n, C, S, S)` each: `mse`, `psnr` (dB), `ssim` (mean over images)."""
    from skimage.metrics import structural_similarity

    mse = (output - targets).square().mean((2, 3, 4)).clamp_min(1e-12)  # (N, n)
    o = output.detach().cpu().clamp(0, 1).numpy()
    t = targets.detach().cpu().numpy()
    ss = [structural_similarity(o[i, k], t[i, k], channel_axis=0, data_range=1.0)
          for i in range(o.shape[0]) for k in range(o.shape[1])]
    return {"mse": float(mse.mean()), "psnr": float((10 * torch.log10(1 / mse)).mean()), "ssim": float(np.mean(ss))}


def _psnr(a, b):
    return float(10 * torch.log10(1 / (a - b).square().mean().clamp_min(1e-12)))


def rig_error(weights: torch.Tensor, sample: dict, assignments: list, poses: int = 10, seed: int = 0,
              alpha_deg: float = 35.0, state=None, extend: bool = True) -> dict:
    """Rig error on novel poses (the RigNet avg/max-distance protocol over `poses` random poses).

    weights `(N, m, S, S)`; `sample` holds bind, parts, joints, parents (a Dataset A batch);
    `assignments[i]` maps part -> channel (from `part_metrics`). Each channel moves with the
    ground-truth transform of the part it is matched to (or, unmatched, the part it covers most).
    With `extend` (and RGBA bind images) the weights are first those a rig moves its pixels with
    (`rigging.extend_weights`, as `rigging.Rig.from_weights` builds a rig); the idealised weights are not.
    Reported: `rig_psnr` (learned weights vs the ground-truth render when `state` — the generator
    state of `characters.generate(..., return_state=True)` — is given, else vs the idealised rig),
    `ideal_psnr` (idealised weights vs ground truth), `rig_psnr_hard` (as `rig_psnr`, with each pixel moved
    wholly by its largest channel: the cut-out rig of the learned labels, which are what part mIoU scores,
    as the idealised weights are one-hot), `disp_mean`, `disp_max` (pixels, learned vs
    ground-truth motion of the character's pixels)."""
    N, m, S, _ = weights.shape
    P = len(sample["parents"])
    g = torch.Generator().manual_seed(seed)
    angles = characters.sample_angles(N, poses, alpha_deg, 0.0, g)  # (N, poses, P)
    T = skeleton.forward_kinematics(angles, sample["joints"][:, None], np.asarray(sample["parents"]))
    ideal = characters.idealised_weights(sample["parts"], P)
    chan_T = torch.zeros(N, poses, m, 2, 3)
    for i in range(N):
        par = sample["parts"][i]
        pred = weights[i].argmax(0)
        for c in range(m):
            owners = [p for p, ch in assignments[i].items() if ch == c]
            if owners:
                p = owners[0]
            else:  # the part this channel covers most
                cov = torch.bincount(par[(pred == c) & (par >= 0)], minlength=P)
                p = int(cov.argmax()) if cov.sum() > 0 else 0
            chan_T[i, :, c] = T[i, :, p]
    if extend and sample["bind"].shape[1] == 4:
        weights = rigging.extend_weights(weights, sample["bind"][:, 3])
    learned = skinning.render_lbs(sample["bind"], weights, chan_T, max_supersample=3)  # (N, poses, C, S, S)
    cutout = skinning.render_lbs(sample["bind"], procedure.hard_weights(weights), chan_T, max_supersample=3)
    idealr = skinning.render_lbs(sample["bind"], ideal, T, max_supersample=3)
    if state is not None:
        world = T
        truth, _ = characters.render_views(state["geom"], state["app"], world, S)
        ref = truth
    else:
        ref = idealr
    # displacement of the character's pixels: learned LBS vs each pixel's own part transform
    pts = transforms.pixel_grid(S, S).reshape(1, 1, S * S, 2)
    wl = weights.permute(0, 2, 3, 1).reshape(N, 1, S * S, m)
    pos_l = skinning.lbs_points(pts, wl, chan_T)  # (N, poses, S*S, 2)
    wi = ideal.permute(0, 2, 3, 1).reshape(N, 1, S * S, P)
    pos_t = skinning.lbs_points(pts, wi, T)
    fg = (sample["parts"] >= 0).reshape(N, 1, S * S).expand(N, poses, S * S)
    d = (pos_l - pos_t).norm(dim=-1)[fg]
    return {"rig_psnr": _psnr(learned, ref), "ideal_psnr": _psnr(idealr, ref) if state is not None else math.inf,
            "rig_psnr_hard": _psnr(cutout, ref),
            "disp_mean": float(d.mean()), "disp_max": float(d.max())}


def evaluate_weights(weights: torch.Tensor, sample: dict, poses: int = 10, seed: int = 0, state=None, extend: bool = True) -> dict:
    """All weight metrics over N characters with ground truth (means; per-part IoU averaged per part).

    weights `(N, m, S, S)`; sample: a Dataset A batch (bind, parts, joints, parents); `extend`: see `rig_error`. Where
    every row is the first one's (one character's held-out poses, whose weights are one bind image's: the per-character
    regime's epoch ends), the part metrics are those of the first row, the same means at 1/N of the cost."""
    P = len(sample["parents"])
    N = weights.shape[0]
    bind, parts = sample["bind"], torch.as_tensor(sample["parts"])
    alpha = bind[:, 3] if bind.shape[1] == 4 else (parts >= 0).float()  # (N, S, S) the characters' coverage
    same = N > 1 and all(torch.equal(x, x[:1].expand_as(x)) for x in (weights, parts, alpha))
    rows = range(1) if same else range(N)
    per = [part_metrics(weights[i], parts[i], P=P) for i in rows]
    props = [weight_properties(weights[i], alpha[i]) for i in rows]
    out = {k: float(np.mean([p[k] for p in per])) for k in ("part_miou", "grouped_channels", "split_parts", "disconnected_channels")}
    with warnings.catch_warnings():  # a part absent from every image gives NaN, on purpose
        warnings.simplefilter("ignore", RuntimeWarning)
        out["per_part_iou"] = np.nanmean([p["per_part_iou"] for p in per], 0).round(4).tolist()
    out.update({k: float(np.mean([p[k] for p in props])) for k in props[0]})
    if poses:
        out.update(rig_error(weights, sample, [p["assignment"] for p in per] * (N if same else 1), poses=poses, seed=seed,
                             state=state, extend=extend))
    return out


def collapse_metrics(weights: torch.Tensor, alpha: torch.Tensor) -> dict:
    """The collapse metric of §3.4.2 / Fig. 3-15: the largest channel's share of the foreground
    weight mass (1.0 = one channel holds the whole character) and the number of channels holding
    at least 2 % of it. weights `(B, m, S, S)`, alpha `(B, S, S)` (foreground where > 0.5)."""
    fg = (alpha > 0.5).to(weights.dtype)[:, None]
    mass = (weights * fg).sum((2, 3))  # (B, m)
    share = mass / mass.sum(1, keepdim=True).clamp_min(1e-9)
    return {"collapse": float(share.amax(1).mean()), "channels_2pct": float((share >= 0.02).sum(1).float().mean())}


def learned_weights(rig, bind: torch.Tensor, batch: int = 64, band: bool = True) -> torch.Tensor:
    """The attachment weights a trained rig (`model.RigModel`, in eval mode) gives bind images `(N, C, S, S)` ->
    `(N, m, S, S)` (no grad, in batches; with `band`, the band's re-cut where the rig has one)."""
    dev = next(rig.parameters()).device
    out = []
    with torch.no_grad():
        for k in range(0, bind.shape[0], batch):
            a = rig.attachment_weights(bind[k:k + batch].to(dev), band=band)
            out.append((a[0] if isinstance(a, tuple) else a).cpu())
    return torch.cat(out)


def compare_methods(rig, sample: dict, state=None, poses: int = 10, seed: int = 0, methods=("bone_heat",)) -> dict:
    """Metrics of the learned weights beside the classical baselines and the idealised weights, on
    the same characters (a Dataset A batch with ground truth).

    `psnr`/`ssim`: reconstruction of the sample's target stacks — by Procedure A (the model's own
    Network B) for the learned weights, and by Eq. 3.2 with the ground-truth transforms for the
    idealised and baseline weights (which have no Network B), composited as the rig composites
    (`Rig.composite`). Also `seconds_per_character`."""
    import time

    from . import baselines

    stack = torch.cat([sample["bind"][:, None], sample["targets"]], 1)
    res = {}
    t0 = time.perf_counter()
    w = learned_weights(rig, sample["bind"])
    t_learned = (time.perf_counter() - t0) / len(w)
    dev = next(rig.parameters()).device
    with torch.no_grad():
        outs = [rig.procedure(stack[k:k + 32].to(dev)).output.cpu() for k in range(0, len(stack), 32)]
    res["learned"] = {**evaluate_weights(w, sample, poses, seed, state), **reconstruction(torch.cat(outs), sample["targets"]),
                      "seconds_per_character": t_learned}
    tinv = transforms.invert(sample["target_transforms"])
    others = {"ideal": (characters.idealised_weights(sample["parts"]), 0.0)}
    for method in methods:
        t0 = time.perf_counter()
        wb = torch.stack([baselines.baseline_weights(method, sample["joints"][i], sample["parents"], sample["parts"][i],
                                                     sample["bind"][i, 3]) for i in range(len(w))])
        others[method] = (wb, (time.perf_counter() - t0) / len(w))
    for name, (wb, secs) in others.items():
        rec = reconstruction(skinning.render_eq32(sample["bind"], wb, tinv, composite=rig.composite), sample["targets"])
        res[name] = {**evaluate_weights(wb, sample, poses, seed, state), **rec, "seconds_per_character": secs}
    return res
