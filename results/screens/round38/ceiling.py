"""Round 38: the ceiling of motion-only labelling. With the TRUE transforms, each bind pixel goes to the part whose motion
carries it to its own colour in the targets (the mean over poses of `grouping.residuals`: the bind-image judge's data
term). Part mIoU of those labels at 64² and 128², the same character (seed S + 7), 120 samples of 4 targets each."""

import sys
import json
import numpy as np
import torch
from deeprig_lite import characters, grouping, transforms
from scipy.optimize import linear_sum_assignment

torch.set_num_threads(1)


def score(lab, parts):
    fg = parts >= 0
    C = np.zeros((15, 15))
    np.add.at(C, (lab[fg], parts[fg]), 1)
    iou = C / np.maximum(C.sum(1)[:, None] + C.sum(0)[None] - C, 1)
    r, c = linear_sum_assignment(-iou)
    return float(iou[r, c].mean())


def boundary_share(parts):
    fg = parts >= 0
    e = np.zeros_like(fg)
    for a, b in ((parts[:-1], parts[1:]),):
        d = a != b
        e[:-1] |= d
        e[1:] |= d
    d = parts[:, :-1] != parts[:, 1:]
    e[:, :-1] |= d
    e[:, 1:] |= d
    return float((e & fg).sum() / fg.sum())


for spec in sys.argv[1:] or ["clothed:6", "clothed:13", "mono:7", "mono:14", "parts:4", "parts:5"]:
    paint, seed = spec.split(":")
    seed = int(seed)
    row = {"paint": paint, "seed": seed}
    parts64 = None  # the 64² labels (the first size)
    for S in (64, 128):
        s = characters.generate(120, characters.CharacterConfig(size=S, paint=paint, poses="alpha"), seed=seed + 7, same_character=True)
        bind = s["bind"][:1].float()
        T = s["targets"].float()
        tinv = transforms.invert(s["target_transforms"].float())
        with torch.no_grad():
            D = torch.cat([grouping.residuals(bind, T[k : k + 8], tinv[k : k + 8]) for k in range(0, len(T), 8)]).mean((0, 1))
        parts = s["parts"][0].numpy()
        row[f"motion_labels_{S}"] = round(score(D.argmin(0).numpy(), parts), 3)
        row[f"boundary_pixel_share_{S}"] = round(boundary_share(parts), 3)
        # the same labels, then block-averaged down to 64² (a rig trained at 128² scored at the benchmark's size)
        if S == 128:
            oh = torch.nn.functional.one_hot(D.argmin(0), 15).permute(2, 0, 1).float()[None]
            lab64 = torch.nn.functional.avg_pool2d(oh, 2)[0].argmax(0).numpy()
            row["motion_labels_128_scored_at_64"] = round(score(lab64, parts64), 3)
        else:
            parts64 = parts
    print(json.dumps(row), flush=True)
