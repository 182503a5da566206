"""Round 38 oracle: is the true partition the best fit of a character's poses when the renderer composites the moved
layers in a depth order ("over"), as Dataset A draws them, rather than averaging overlaps ("normalized")?"""

import sys
import json
import numpy as np
import torch
import deeprig_lite  # noqa: F401  (thread policy before torch)
import common
from deeprig_lite import runs, dataset, grouping, skinning, transforms, characters, procedure
from scipy.optimize import linear_sum_assignment

torch.set_num_threads(2)


def moved_layers(bind, w, tinv):  # bind (1,C,H,W) w (1,m,H,W) tinv (N,n,m,2,3) -> (N,n,m,C,H,W)
    N, n, m = tinv.shape[:3]
    outs = []
    for j in range(m):
        wj = torch.zeros_like(w)
        wj[:, j] = w[:, j]
        outs.append(skinning.render_eq32(bind, wj, tinv, composite="sum"))
    return torch.stack(outs, 2)


def over(layers, order):  # order: channel indices back to front
    out = torch.zeros_like(layers[:, :, 0])
    for j in order:
        c = layers[:, :, j]
        out = c + (1 - c[:, :, 3:4]) * out
    return out


def norm(layers):
    s = layers.sum(2)
    return s / s[:, :, 3:4].clamp_min(1.0)


for name in sys.argv[1:] or common.RUNS:
    paint, seed, run_dir, data = common.rig_paths(name)
    rig, cfg = runs.load_run(run_dir)
    arr = dataset.load(data)
    idx = np.arange(0, 300, 5)
    t = dataset.to_tensors(arr, idx)
    stack = torch.cat([t["bind"][:, None], t["targets"]], 1)
    bind = t["bind"][:1]
    w_rig, tinv_rig = grouping.rig_start(rig, stack)
    m = w_rig.shape[1]
    parts = t["parts"][0]
    ideal = characters.idealised_weights(t["parts"][:1])  # (1,P,H,W)
    tinv_true = transforms.invert(t["target_transforms"])
    lab = w_rig[0].argmax(0)
    hard_rig = torch.nn.functional.one_hot(lab, m).permute(2, 0, 1)[None].float()
    # match rig channels to parts (for the oracle order)
    fg = parts >= 0
    C = np.zeros((m, 15))
    np.add.at(C, (lab[fg].numpy(), parts[fg].numpy()), 1)
    iou = C / np.maximum(C.sum(1)[:, None] + C.sum(0)[None] - C, 1)
    r, c = linear_sum_assignment(-iou)
    match = dict(zip(r.tolist(), c.tolist()))
    rank = {p: i for i, p in enumerate(characters.DRAW_ORDER)}
    rig_order = sorted(range(m), key=lambda j: rank.get(match.get(j, -1), -1))
    T = t["targets"]
    row = {"rig": name}
    L = moved_layers(bind, ideal, tinv_true)
    row["true_parts_true_T_norm"] = float(procedure.l2(norm(L), T))
    row["true_parts_true_T_over"] = float(procedure.l2(over(L, characters.DRAW_ORDER), T))
    row["true_parts_true_T_sum"] = float(procedure.l2(L.sum(2), T))
    Lr = moved_layers(bind, w_rig, tinv_rig)
    row["rig_soft_rigT_norm"] = float(procedure.l2(norm(Lr), T))
    row["rig_soft_rigT_over"] = float(procedure.l2(over(Lr, rig_order), T))
    Lh = moved_layers(bind, hard_rig, tinv_rig)
    row["rig_hard_rigT_norm"] = float(procedure.l2(norm(Lh), T))
    row["rig_hard_rigT_over"] = float(procedure.l2(over(Lh, rig_order), T))
    print(json.dumps({k: (round(v * 1e3, 3) if isinstance(v, float) else v) for k, v in row.items()}), flush=True)
