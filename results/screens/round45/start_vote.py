"""Round 45: round 44's start rig (a stream's rig, never trained on the character) on the per-character benchmark files,
without and with the colour regions' vote (`refinement.votes`, `refinement.region_vote`), as `train --start` would keep it
now (its Network A is frozen, so this is what a run from it scores).
    python start_vote.py STREAM_RUN FILE.npz ... > rows.jsonl   (rows: results/screens/round45_start_vote.jsonl)"""
import json
import os
import sys
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
from deeprig_lite import dataset, grouping, metrics, runs, config as runtime

runtime.setup_torch(int(os.environ.get("T", "2")))
rig, _ = runs.load_run(sys.argv[1])
for f in sys.argv[2:]:
    d = dataset.to_tensors(dataset.load(f), [0])
    row = {"stream": sys.argv[1], "data": f}
    for vote in (False, True):
        rig.vote = vote
        z = metrics.part_metrics(grouping.rig_weights(rig, d["bind"])[0], d["parts"][0], P=len(d["parents"]))
        row["vote" if vote else "off"] = round(z["part_miou"], 4)
    print(json.dumps(row), flush=True)
