"""Round 38: other labellers with the true transforms: the mean residual's argmin, round 25's votes (ties within 1e-4 to
1e-2 of a pose's best count) and their 3x3 / 5x5 means. `RIGS=DIR python votes_ceiling.py [RUN ...]`"""

import sys
import json
import torch
import torch.nn.functional as F
import deeprig_lite  # noqa: F401  (thread policy before torch)
import common
from deeprig_lite import grouping, metrics

torch.set_num_threads(1)
for name in sys.argv[1:] or common.RUNS:
    c = common.training_poses(name)
    bind, T, tinv = c["bind"], c["targets"], c["tinv"]
    parts = torch.as_tensor(c["parts"])
    row = {"rig": name}
    with torch.no_grad():
        mean, v = 0, {tie: 0 for tie in (1e-4, 1e-3, 1e-2)}
        for i in range(0, len(T), 16):
            e = grouping.residuals(bind, T[i : i + 16], tinv[i : i + 16]).flatten(0, 1)  # (p, P, S, S)
            mean = mean + e.sum(0)
            for tie in v:
                v[tie] = v[tie] + (e <= e.min(1, keepdim=True).values + tie).float().sum(0)
    oh = lambda lab: F.one_hot(lab, 15).permute(2, 0, 1).float()
    sc = lambda lab: round(metrics.part_metrics(oh(lab), parts, P=15)["part_miou"], 3)
    row["mean_argmin"] = sc(mean.argmin(0))
    for tie, x in v.items():
        row[f"votes_{tie}"] = sc(x.argmax(0))
        for k in (3, 5):
            row[f"votes_{tie}_smooth{k}"] = sc(F.avg_pool2d(x[None], k, 1, k // 2, count_include_pad=False)[0].argmax(0))
    print(json.dumps(row), flush=True)
