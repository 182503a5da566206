"""Round 38: where the ceiling errs. Per-part IoU of the motion labels with the true transforms, and how many of its wrong
pixels lie within 1 and 2 px of a true part boundary. `RIGS=DIR python perpart.py [RUN ...]`"""

import sys
import json
import numpy as np
import torch
import deeprig_lite  # noqa: F401  (thread policy before torch)
import common
from deeprig_lite import characters

torch.set_num_threads(1)
for name in sys.argv[1:] or common.RUNS:
    c = common.training_poses(name)
    parts = c["parts"]
    D = common.motion_cost(c["bind"], c["targets"], c["tinv"])
    lab = D.argmin(0).numpy()
    fg = parts >= 0
    res = {}
    for p in range(15):
        a, b = (lab == p) & fg, parts == p
        res[characters.PART_NAMES[p]] = round((a & b).sum() / max((a | b).sum(), 1), 2)
    # where wrong pixels are: distance to the true part boundary
    from scipy.ndimage import distance_transform_edt

    wrong = fg & (lab != parts)
    edge = np.zeros_like(fg)
    edge[:-1] |= parts[:-1] != parts[1:]
    edge[1:] |= parts[:-1] != parts[1:]
    edge[:, :-1] |= parts[:, :-1] != parts[:, 1:]
    edge[:, 1:] |= parts[:, :-1] != parts[:, 1:]
    dist = distance_transform_edt(~edge)
    print(json.dumps({"rig": name, "per_part_iou": res, "wrong": int(wrong.sum()), "pixels": int(fg.sum()),
                      "wrong_within_1px_of_a_boundary": int((wrong & (dist <= 1)).sum()),
                      "wrong_within_2px": int((wrong & (dist <= 2)).sum())}), flush=True)
