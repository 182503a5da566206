"""Round 43: the colour events (`refinement.after_training`, the recipe's settings) replayed unjudged on the kept rig of
finished per-character runs trained with them off, beside the gate's reading of that rig (`refinement.colour_names_parts`):
part mIoU and held-out L2 before and after, what the events made and their seconds. For the paints round 42's replay did
not cover (patterned: the gate passes 71 % of fresh characters read with their true parts).
    python replay.py RUN_DIR ... > rows.jsonl   (rows: results/screens/round43_replay.jsonl)"""
import copy
import json
import os
import sys
import time
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "..", "benchmarks"))
from dataclasses import replace
from deeprig_lite import grouping, recipes, refinement, runs, training, config as runtime
import rig_quality as rq

runtime.setup_torch(int(os.environ.get("T", "2")))
events = recipes.TrainConfig(recipe="parts", data="x.npz").resolved().events  # what a per-character run's events are
for run in sys.argv[1:]:
    rig, cfg = runs.load_run(run)
    data = training.Batches(cfg)
    bs = lambda k: training.stack_of(data.batch(k))  # noqa: E731
    test = rq.character_test_set(cfg.data, cfg.test_fraction, cfg.seed)
    bind = test["bind"][:1]
    gate = refinement.colour_names_parts(bind, grouping.rig_weights(rig, bind))
    before = rq.character_figures(rig, test)
    r = copy.deepcopy(rig)
    t0 = time.perf_counter()
    ev = refinement.after_training(r, replace(cfg, events=events), bs, 100_000)
    after = rq.character_figures(r, test)
    print(json.dumps({"run": run, "data": str(cfg.data), "colour_share": round(float(gate["colour_share"][0]), 4),
                      "hue_spread": round(float(gate["hue_spread"][0]), 5), "names_parts": bool(gate["names_parts"][0]),
                      "miou_before": round(before["part_miou"], 4), "miou_after": round(after["part_miou"], 4),
                      "mse_before": before["mse"], "mse_after": after["mse"], **ev,
                      "events_seconds": round(time.perf_counter() - t0, 1)}), flush=True)
