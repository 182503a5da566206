"""Round 45: the colour regions' vote (`refinement.region_vote`, where `refinement.votes`) on finished
stream rigs, off and on, on the benchmark's held-out characters of each paint (`rig_quality.held_out_set`): part mIoU and
how many characters the vote ran on.
    python stream_vote.py N RUN_DIR ... > rows.jsonl   (rows: results/screens/round45_stream_vote.jsonl)"""
import json
import os
import sys
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "..", "benchmarks"))
import torch
from deeprig_lite import metrics, refinement, runs, config as runtime
import rig_quality as rq

runtime.setup_torch(int(os.environ.get("T", "1")))
N = int(sys.argv[1])
for run in sys.argv[2:]:
    rig, cfg = runs.load_run(run)
    for paint in ("parts", "clothed", "patterned", "mono"):
        held = rq.held_out_set(cfg.size, N, 0, paint)
        row = {"run": run, "paint": paint, "characters": N}
        for vote in (False, True):
            rig.vote = vote
            w = metrics.learned_weights(rig, held["bind"])
            ev = metrics.evaluate_weights(w, {k: v for k, v in held.items() if k != "state"}, poses=0)
            row["vote" if vote else "off"] = round(ev["part_miou"], 4)
        with torch.no_grad():
            rig.vote = False
            w = metrics.learned_weights(rig, held["bind"])
        row["voted"] = int(refinement.votes(held["bind"], w).sum())
        print(json.dumps(row), flush=True)
