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
