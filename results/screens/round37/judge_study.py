# One-off measurement of round 37: the motion judge's fit of several rigs of one character against their part mIoU.
# python judge_study.py clothed:6 prior=RUN cold=RUN ... (STEPS=150 for longer refinement; character files as for zero_shot.py)
"""Does the motion judge (grouping.motion_fit) rank rigs of one character as their part mIoU does? Each candidate rig's
labels, with its own Network B's transforms as the start, judged on the same check samples of the character's file
(training split, from batch 0 as the motion event reads them). One JSON line per character: each candidate's fit and
figures."""
import json
import sys
import os
import deeprig_lite  # noqa
import torch
from deeprig_lite import dataset, grouping, procedure, recipes, runs
sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[3] / "benchmarks"))
import motion_event as me
CHARACTERS = os.environ.get("CHARACTERS", "characters")
rq = me._benchmark("rig_quality")
spec, cands = sys.argv[1], sys.argv[2:]
paint, seed = spec.split(":")
seed = int(seed)
data = f"{CHARACTERS}/{paint}{seed}.npz" if not paint.endswith(".npz") else paint
arrays = dataset.load(data)
cfg = recipes.TrainConfig(data=data, seed=seed if not paint.endswith(".npz") else 0, m=15).resolved()
cfg.size = arrays["bind"].shape[1]
train_idx, _ = dataset.split_indices(len(arrays["bind"]), cfg.test_fraction, seed=cfg.seed)
N = grouping.SAMPLES + grouping.CHECK_SAMPLES
s = dataset.to_tensors(arrays, [train_idx[i % len(train_idx)] for i in range(N)])
stack = torch.cat([s["bind"][:, None], s["targets"]], 1)
check = slice(grouping.SAMPLES, None)
bind = stack[:1, 0]
row = {"character": spec, "candidates": {}}
for name in cands:
    label, path = name.split("=")
    rig, _ = runs.load_run(path)
    w, tinv = grouping.rig_start(rig, stack)
    labels = procedure.labels(w)
    fit = grouping.motion_fit(bind, labels, tinv[check], stack[check, 1:], 15, composite=rig.composite,
                              **({"steps": int(os.environ["STEPS"])} if "STEPS" in os.environ else {}))
    row["candidates"][label] = {"fit": round(fit, 7), **me.figures(rig, cfg, arrays, rq)}
    print(label, row["candidates"][label], flush=True)
print(json.dumps(row), flush=True)
