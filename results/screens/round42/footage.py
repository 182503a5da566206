"""Round 42 on real footage: the colour events after the motion event, judged by the character's motion, as
`training.train` now runs them on one character's file, replayed on a finished per-character rig of the pose2sim clip
(no ground truth: held-out L2 before and after, what the events changed and whether the judge kept it).
    python footage.py RUN_DIR"""
import copy
import json
import os
import sys
import time
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
import torch
from deeprig_lite import grouping, procedure, refinement, runs, training, config as runtime
runtime.setup_torch(int(os.environ.get("T", "2")))
rig, cfg = runs.load_run(sys.argv[1])
cfg = cfg.__class__(**{**cfg.to_dict(), "events": dict(splits=3, recuts=12, weak_share=0.03, merge_ratio=1.5, motion=1)}).resolved()
data = training.Batches(cfg)
bs = lambda k: training.stack_of(data.batch(k))
test = training.stack_of(data.test)
held_out = lambda r: float(procedure.l2(r.eval().procedure(test).output, test[:, 1:]))
with torch.no_grad():
    row = {"run": sys.argv[1], "mse_before": held_out(rig)}
before_labels = procedure.labels(grouping.rig_weights(rig, test[:1, 0]))
before = copy.deepcopy(rig.state_dict())
t0 = time.perf_counter()
ev = refinement.after_training(rig, cfg, bs, 100_000)
row.update(ev, events_seconds=round(time.perf_counter() - t0, 1))
changed = procedure.labels(grouping.rig_weights(rig, test[:1, 0]))
row["changed_share"] = float((changed != before_labels)[0][procedure.bind_foreground(test[:1])[0, 0] > 0.5].float().mean())
if ev["final_splits"] or ev["final_recuts"]:
    row.update(grouping.judged_change(rig, before, bs, 200_000))
with torch.no_grad():
    row["mse_after"] = held_out(rig)
print(json.dumps(row), flush=True)
