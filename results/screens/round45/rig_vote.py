"""Round 45: the colour regions' vote (`refinement.region_vote`) replayed on finished per-character rigs: part mIoU of the
rig's weights (as a finished rig gives them, without the vote) and of the same weights voted, on the character's held-out
split, beside the reading that gates it (`refinement.votes`: no colour region holding more than two channels) and the colour
events' (`refinement.colour_names_parts`). The vote is applied whether or not its reading passes, to show what it would do
on every paint; footage has no ground truth (the share of pixels it moves).
    python rig_vote.py RUN_DIR ... > rows.jsonl   (rows: results/screens/round45_rig_vote.jsonl; the rigs: rigs.txt)"""
import json
import os
import sys
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "..", "benchmarks"))
import torch
from deeprig_lite import metrics, refinement, runs, config as runtime
import rig_quality as rq

runtime.setup_torch(int(os.environ.get("T", "1")))
for run in sys.argv[1:]:
    rig, cfg = runs.load_run(run)
    rig.vote = False
    test = rq.character_test_set(cfg.data, cfg.test_fraction, cfg.seed)
    bind, parts = test["bind"][:1], test.get("parts", [None])[0]
    with torch.no_grad():
        w = metrics.learned_weights(rig.eval(), bind)  # (1, m, S, S)
    g = refinement.colour_names_parts(bind, w)
    v = refinement.region_vote(bind, w)
    row = {"run": run, "votes": bool(refinement.votes(bind, w)[0]), "names_parts": bool(g["names_parts"][0]),
           "per_colour": int(g["channels_per_colour"][0]),
           "moved": round(float((v.argmax(1) != w.argmax(1)).float().mean()), 4)}
    if parts is not None:
        row.update(before=round(metrics.part_metrics(w[0], parts)["part_miou"], 4),
                   vote=round(metrics.part_metrics(v[0], parts)["part_miou"], 4))
    print(json.dumps(row), flush=True)
