# One-off measurement of round 37: the motion event run on a stream prior's rig for each character, no training on it.
# python prior_event.py RUN_DIR clothed:6 ... (character files as for zero_shot.py)
"""The stream prior's kept rig on one character's file, then the motion event on it (no training on the character):
benchmarks/motion_event.py's figures before and after, one JSON line per character."""
import json
import sys
import time
import os
import deeprig_lite  # noqa
from deeprig_lite import dataset, recipes, runs
sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[3] / "benchmarks"))
import motion_event as me
CHARACTERS = os.environ.get("CHARACTERS", "characters")
rq = me._benchmark("rig_quality")
prior = sys.argv[1]
for spec in sys.argv[2:]:
    paint, seed = spec.split(":")
    seed = int(seed)
    data = f"{CHARACTERS}/{paint}{seed}.npz"
    rig, _ = runs.load_run(prior)
    cfg = recipes.TrainConfig(data=data, seed=seed, m=15).resolved()
    cfg.size = 64
    arrays = dataset.load(data)
    row = {"prior": prior, "paint": paint, "seed": seed, "prior_alone": me.figures(rig, cfg, arrays, rq)}
    t0 = time.perf_counter()
    moved, log = me.event(rig, cfg, arrays, first=0)
    row["event"] = {**me.figures(moved, cfg, arrays, rq), "kept": log["motion_kept"], "rounds": log["motion_rounds"],
                    "changed": log["motion_changed"], "seconds": round(time.perf_counter() - t0, 1)}
    print(json.dumps(row), flush=True)
