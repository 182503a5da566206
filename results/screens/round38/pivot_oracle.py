"""Round 38 diagnosis: do the pivots of the rig's own transforms place the chain boundaries better than its labels do?"""

import sys
import json
import numpy as np
import torch
import deeprig_lite  # noqa: F401  (thread policy before torch)
import common
from deeprig_lite import runs, dataset, grouping, rigging, transforms, characters


def relabel(lab, fg, parents, piv, band, m):
    """each (child, parent) pair: pixels of either within `band` px of the pivot go to the side of the line through it,
    perpendicular to the child's axis (pivot -> the child's centroid)"""
    H, W = lab.shape
    yy, xx = np.mgrid[0:H, 0:W]
    pos = np.stack([xx + 0.5, yy + 0.5], -1)  # pixel centres, (x, y)
    new = lab.copy()
    for c, p in enumerate(parents):
        if p < 0 or not np.isfinite(piv[c]).all():
            continue
        sel = (lab == c) | (lab == p)
        if (lab == c).sum() == 0:
            continue
        q = piv[c]
        cent = pos[lab == c].mean(0)
        u = cent - q
        if np.linalg.norm(u) < 1e-6:
            continue
        u = u / np.linalg.norm(u)
        d = pos - q
        near = sel & (np.linalg.norm(d, axis=-1) <= band) & fg
        side = (d @ u) > 0
        new[near & side] = c
        new[near & ~side] = p
    return new


rows = []
for name in sys.argv[1:] or common.RUNS:
    paint, seed, run_dir, data = common.rig_paths(name)
    rig, cfg = runs.load_run(run_dir)
    arr = dataset.load(data)
    t = dataset.to_tensors(arr, np.arange(len(arr["bind"])))
    stack = torch.cat([t["bind"][:, None], t["targets"]], 1)
    w, tinv = grouping.rig_start(rig, stack)  # (1,m,H,W), (N,n,m,2,3)
    m = w.shape[1]
    parts = t["parts"][0].numpy()
    fg = parts >= 0
    alpha = t["bind"][0, 3]
    lab = w[0].argmax(0).numpy()
    base, match = common.miou(lab, parts, m)
    par = rigging.hierarchy_from_weights(w[0], alpha)
    piv_rig = rigging.pivots_from_transforms(tinv.reshape(-1, *tinv.shape[2:]).double(), par).numpy()
    joints_lab = rigging.joints_from_weights(w[0], par, alpha).numpy()
    true_j = t["joints"][0].numpy()
    true_par = characters.PARENTS
    # oracle: true transforms, matched to the rig's channels
    Ttrue = transforms.invert(t["target_transforms"]).double()  # (N,n,P,2,3)
    inv = {v: k for k, v in match.items()}
    errs = {"rig_pivot": [], "label_joint": []}
    piv_true = np.full((m, 2), np.nan)
    for c, p in enumerate(par):
        if p < 0 or c not in match or p not in match:
            continue
        pc, pp = match[c], match[p]
        if true_par[pc] == pp:  # a true child-parent pair
            errs["rig_pivot"].append(np.linalg.norm(piv_rig[c] - true_j[pc]))
            errs["label_joint"].append(np.linalg.norm(joints_lab[c] - true_j[pc]))
            piv_true[c] = true_j[pc]
        elif true_par[pp] == pc:  # the rig's hierarchy reversed
            piv_true[c] = true_j[pp]
    row = {
        "rig": name,
        "miou": round(base, 3),
        "pairs": len(errs["rig_pivot"]),
        "rig_pivot_err_px": round(float(np.median(errs["rig_pivot"])), 2),
        "label_joint_err_px": round(float(np.median(errs["label_joint"])), 2),
    }
    for band in (3, 5, 8):
        row[f"rig_pivot_b{band}"] = round(common.miou(relabel(lab, fg, par, piv_rig, band, m), parts, m)[0], 3)
        row[f"true_pivot_b{band}"] = round(common.miou(relabel(lab, fg, par, piv_true, band, m), parts, m)[0], 3)
    print(json.dumps(row), flush=True)
