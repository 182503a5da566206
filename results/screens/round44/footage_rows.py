"""Round 44: the held-out reconstruction (L2 on the file's test split, as training evaluates it) of finished runs on the
pose2sim footage: the rig at the end of training (always pooled, and with the stream's pooling gate: what `--start` keeps
now) and the rig the run kept (after its motion event, where kept).
    python footage_rows.py RUN_DIR ... > rows.jsonl   (rows: results/screens/round44_footage.jsonl)"""
import json
import os
import sys
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
import torch
from deeprig_lite import dataset, procedure, runs, config as runtime

runtime.setup_torch(int(os.environ.get("T", "2")))


def held_out_l2(rig, stack):
    with torch.no_grad():
        return float(procedure.l2(rig.procedure(stack).output, stack[:, 1:]))


for run in sys.argv[1:]:
    rig, cfg = runs.load_run(run, trained=True)
    kept, _ = runs.load_run(run)
    arrays = dataset.load(cfg.data)
    _, test_idx = dataset.split_indices(len(arrays["bind"]), cfg.test_fraction, seed=cfg.seed)
    t = dataset.to_tensors(arrays, test_idx)
    stack = torch.cat([t["bind"][:, None], t["targets"]], 1)  # (N, n+1, 4, S, S)
    row = {"run": run, "start": cfg.start, "seed": cfg.seed}
    for name, gate in (("trained_gate0", 0.0), ("trained_gate01", 0.1)):
        rig.gate = gate
        row[name] = round(held_out_l2(rig, stack), 6)
    last = json.loads((open(os.path.join(run, "history.jsonl")).read().splitlines()[-1]))
    row.update({"kept": round(held_out_l2(kept, stack), 6), "steps": last["step"], "motion_kept": last.get("motion_kept")})
    print(json.dumps(row), flush=True)
