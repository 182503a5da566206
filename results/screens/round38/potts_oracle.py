"""Round 38 oracle (`RIGS=DIR python potts_oracle.py RUN`): the per-pixel motion residual with the true transforms (the
bind-image judge's data term) and a Potts prior on the labels (mean field: q = softmax(-(D / beta + lam * the neighbours
that disagree)))."""

import sys
import json
import torch
import torch.nn.functional as F
import deeprig_lite  # noqa: F401  (thread policy before torch)
import common
from deeprig_lite import grouping

torch.set_num_threads(1)


def potts(D, inside, lam, beta, iters=30, init=None):  # D (m,S,S)
    K = torch.ones(1, 1, 3, 3)
    K[0, 0, 1, 1] = 0
    ins = inside[None, None].float()
    q = torch.softmax(-D / beta, 0)[None] if init is None else init[None]
    for _ in range(iters):
        agree = F.conv2d((q * ins).reshape(-1, 1, *q.shape[-2:]), K, padding=1).view_as(q)  # neighbours' label mass
        nb = F.conv2d(ins, K, padding=1)
        q = torch.softmax(-D[None] / beta - lam * (nb - agree), 1)
    return q[0]


name = sys.argv[1]
c = common.training_poses(name)
bind, parts = c["bind"], c["parts"]
inside = grouping._inside(bind)[0]
out = {"rig": name}
with torch.no_grad():
    D = common.motion_cost(bind, c["targets"], c["tinv"])
    out["true_T_per_pixel"] = round(common.miou(D.argmin(0).numpy(), parts, 15)[0], 3)
    for beta in (0.01, 0.03):
        for lam in (0.5, 1.0, 2.0, 4.0):
            out[f"true_T_potts_b{beta}_l{lam}"] = round(common.miou(potts(D, inside, lam, beta).argmax(0).numpy(), parts, 15)[0], 3)
    out["D_range"] = [round(float(D[:, inside].min(0).values.mean()), 4), round(float(D[:, inside].mean()), 4)]
print(json.dumps(out), flush=True)
