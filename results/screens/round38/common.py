"""Round 38's scripts: the trained rigs they read (round 37's paired screen, `results/screens/round37/paired_screen.sh`: its
`cold_PAINTSEED` runs, the shipped per-character recipe, 10 minutes, seed S on character S + 7) and the part mIoU of labels."""

import os

import numpy as np
from scipy.optimize import linear_sum_assignment

RIGS = os.environ.get("RIGS", "screen")  # round 37's WORK folder
RUNS = ["cold_clothed6", "cold_clothed13", "cold_mono7", "cold_mono14", "cold_parts4", "cold_parts5"]


def rig_paths(name: str) -> tuple:
    """`cold_clothed6` -> (paint, seed, the run's folder, its character file)."""
    tag = name.split("_")[1]
    paint, seed = tag.rstrip("0123456789"), int(tag[len(tag.rstrip("0123456789")) :])
    return paint, seed, f"{RIGS}/{name}/character_0_{paint}", f"{RIGS}/{name}/character_0_{paint}.npz"


def miou(lab: np.ndarray, parts: np.ndarray, m: int, P: int = 15) -> tuple:
    """Hungarian-matched part mIoU of labels `(S, S)` in [0, m) against the true parts (-1 background): (mIoU, {channel: part})."""
    fg = parts >= 0
    C = np.zeros((m, P))
    np.add.at(C, (lab[fg], parts[fg]), 1)
    iou = C / np.maximum(C.sum(1)[:, None] + C.sum(0)[None] - C, 1)
    r, c = linear_sum_assignment(-iou)
    return float(iou[r, c].mean()), dict(zip(r.tolist(), c.tolist()))


def training_poses(name: str) -> dict:
    """A rig's character file, its training split (the run's own: 10 % held out, seeded by the run's seed): `bind (1, 4, S, S)`,
    `targets (N, n, 4, S, S)`, the true inverse transforms `tinv (N, n, P, 2, 3)`, the true `parts (S, S)` (numpy), and the
    run's `paint`, `seed`, `run_dir`, `data`."""
    import torch  # noqa: F401  (after deeprig_lite, which the scripts import first)
    from deeprig_lite import dataset, transforms

    paint, seed, run_dir, data = rig_paths(name)
    arr = dataset.load(data)
    train_idx, _ = dataset.split_indices(len(arr["bind"]), 0.1, seed=seed)
    t = dataset.to_tensors(arr, train_idx)
    return {"bind": t["bind"][:1], "targets": t["targets"], "tinv": transforms.invert(t["target_transforms"]),
            "parts": t["parts"][0].numpy(), "paint": paint, "seed": seed, "run_dir": run_dir, "data": data, "split": t}


def motion_cost(bind, targets, tinv, chunk: int = 16):
    """The mean over the poses of `grouping.residuals`: `(m, S, S)`, how badly each channel's motion explains each bind pixel."""
    import torch

    from deeprig_lite import grouping

    with torch.no_grad():
        cost = [grouping.residuals(bind, targets[k:k + chunk], tinv[k:k + chunk]) for k in range(0, len(targets), chunk)]
        return torch.cat(cost).mean((0, 1))  # (m, S, S)
