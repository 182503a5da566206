"""Round 38: how far the rig's transforms are from the true ones (matched channels, mean displacement over the part's bind
pixels), and whether refitting each channel's transform per pose to its own labelled pixels by the bind-image residual
(robust: each pixel's residual capped) brings them closer; the per-pixel motion labels with each."""

import sys
import json
import time
import numpy as np
import torch
import torch.nn.functional as F
import deeprig_lite  # noqa: F401  (thread policy before torch)
import common
from deeprig_lite import runs, dataset, grouping, transforms, metrics
from scipy.optimize import linear_sum_assignment

torch.set_num_threads(1)


def disp(tinv_a, tinv_b, pts):  # mean |A^-1 p - B^-1 p| over pts (k,2): forward maps from the inverse ones
    fa, fb = transforms.invert(tinv_a), transforms.invert(tinv_b)
    ph = torch.cat([pts, torch.ones(len(pts), 1)], 1)  # (k,3)
    return ((fa @ ph.T) - (fb @ ph.T)).norm(dim=-2).mean()


def correction(delta):  # (…,3) angle, tx, ty -> (…,2,3)
    c, s = torch.cos(delta[..., 0]), torch.sin(delta[..., 0])
    return torch.stack([torch.stack([c, -s, delta[..., 1]], -1), torch.stack([s, c, delta[..., 2]], -1)], -2)


def refit(bind, T, tinv, labels, m, steps, cap, centre):
    """per pose and channel a rotation about the channel's centre and a shift, composed after the rig's inverse transform:
    minimise the mean capped residual of the channel's own pixels."""
    N = len(T)
    delta = torch.zeros(N, T.shape[1], m, 3, requires_grad=True)
    opt = torch.optim.Adam([delta], lr=0.02)
    own = F.one_hot(labels, m).permute(2, 0, 1).float() * grouping._inside(bind)[0]  # (m,S,S)
    cnt = own.sum((1, 2)).clamp_min(1)
    for _ in range(steps):
        opt.zero_grad()
        for i in range(0, N, 32):
            d = delta[i : i + 32]
            # T⁻¹_ref = T⁻¹ ∘ (translate(c) R translate(-c) + shift) in the bind frame: bind points move first, then the rig map
            tf = transforms.invert(tinv[i : i + 32])  # forward maps bind -> target (…,2,3)
            R = correction(d)
            Rc_t = R[..., :2] @ (-centre)[None, None, :, :, None] + centre[None, None, :, :, None]
            Rfull = torch.cat([R[..., :2], Rc_t + R[..., 2:]], -1)
            fnew = transforms.compose(tf, Rfull)
            r = grouping.residuals(bind, T[i : i + 32], transforms.invert(fnew))  # (b,n,m,S,S)
            r = r.clamp_max(cap)
            loss = ((r * own).sum((-1, -2)) / cnt).sum() / (N * T.shape[1] * m)
            loss.backward()
        opt.step()
    with torch.no_grad():
        out = []
        for i in range(0, N, 32):
            d = delta[i : i + 32]
            tf = transforms.invert(tinv[i : i + 32])
            R = correction(d)
            Rc_t = R[..., :2] @ (-centre)[None, None, :, :, None] + centre[None, None, :, :, None]
            out.append(transforms.invert(transforms.compose(tf, torch.cat([R[..., :2], Rc_t + R[..., 2:]], -1))))
        return torch.cat(out)


for name in sys.argv[1:] or common.RUNS:
    paint, seed, run_dir, data = common.rig_paths(name)
    rig, cfg = runs.load_run(run_dir)
    arr = dataset.load(data)
    tr, _ = dataset.split_indices(300, 0.1, seed=seed)
    tr = tr[:96]
    t = dataset.to_tensors(arr, tr)
    stack = torch.cat([t["bind"][:, None], t["targets"]], 1)
    w, tinv = grouping.rig_start(rig, stack)
    m = w.shape[1]
    bind, T = t["bind"][:1], t["targets"]
    parts = torch.as_tensor(t["parts"][0])
    true = transforms.invert(t["target_transforms"])
    lab = w[0].argmax(0)
    oh = lambda l: F.one_hot(l, m).permute(2, 0, 1).float()
    sc = lambda l: round(metrics.part_metrics(oh(l), parts, P=15)["part_miou"], 3)
    fg = parts >= 0
    C = np.zeros((m, 15))
    np.add.at(C, (lab[fg].numpy(), parts[fg].numpy()), 1)
    iou = C / np.maximum(C.sum(1)[:, None] + C.sum(0)[None] - C, 1)
    rr, cc = linear_sum_assignment(-iou)
    yy, xx = torch.meshgrid(torch.arange(64) + 0.5, torch.arange(64) + 0.5, indexing="ij")
    pos = torch.stack([xx, yy], -1)

    def terr(tv):
        return round(float(np.mean([disp(tv[:, :, c], true[:, :, p], pos[parts == p]) for c, p in zip(rr, cc)])), 2)

    def mlabels(tv):
        with torch.no_grad():
            cost = sum(grouping.residuals(bind, T[i : i + 16], tv[i : i + 16]).sum((0, 1)) for i in range(0, len(T), 16))
        return cost.argmin(0)

    centre = torch.stack([pos[lab == c].mean(0) if (lab == c).any() else pos.view(-1, 2).mean(0) for c in range(m)])  # (m,2)
    row = {"rig": name, "rig_labels": sc(lab), "T_err_px": terr(tinv), "motion_labels": sc(mlabels(tinv))}
    t0 = time.time()
    for cap in (0.05,):
        t1 = refit(bind, T, tinv, lab, m, 40, cap, centre)
        row[f"refit_cap{cap}_T_err_px"] = terr(t1)
        l1 = mlabels(t1)
        row[f"refit_cap{cap}_motion_labels"] = sc(l1)
        # a second EM round: refit to the new labels
        t2 = refit(bind, T, t1, l1, m, 40, cap, centre)
        row[f"round2_cap{cap}_T_err_px"] = terr(t2)
        row[f"round2_cap{cap}_motion_labels"] = sc(mlabels(t2))
    row["s"] = round(time.time() - t0)
    print(json.dumps(row), flush=True)
