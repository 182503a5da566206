"""Round 43: round 42's judge by motion (`grouping.judged_change`, removed this round: run it at commit 25aa282) on the
colour events replayed unjudged on finished per-character rigs (here the first five patterned rigs): part mIoU before and
after the events, the judge's two fits, its verdict and their ratio.
    git worktree add /tmp/at 25aa282; PYTHONPATH=/tmp/at python judge_patterned.py RUN_DIR ... > rows.jsonl
(rows: results/screens/round43_judge_patterned.jsonl)"""
import copy
import json
import os
import sys
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "..", "benchmarks"))
from dataclasses import replace
from deeprig_lite import grouping, recipes, refinement, runs, training, config as runtime
import rig_quality as rq

runtime.setup_torch(int(os.environ.get("T", "2")))
events = recipes.TrainConfig(recipe="parts", data="x.npz").resolved().events
for run in sys.argv[1:]:
    rig, cfg = runs.load_run(run)
    data = training.Batches(cfg)
    bs = lambda k: training.stack_of(data.batch(k))  # noqa: E731
    test = rq.character_test_set(cfg.data, cfg.test_fraction, cfg.seed)
    before = copy.deepcopy(rig.state_dict())
    m0 = rq.character_figures(rig, test)["part_miou"]
    refinement.after_training(rig, replace(cfg, events=events), bs, 100_000)
    m1 = rq.character_figures(rig, test)["part_miou"]
    out = grouping.judged_change(rig, before, bs, 200_000)
    print(json.dumps({"run": run, "miou_before": round(m0, 4), "miou_after": round(m1, 4), **out,
                      "ratio": round(out["colour_fit"] / out["colour_fit_before"], 3)}), flush=True)
