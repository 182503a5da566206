"""Round 44: a finished per-character run's rig at its last training step (before the events after training), scored as
`benchmarks/rig_quality.py` scores the rig a run keeps, with the kept rig's pooling gate off (always pooled: the recipe for
files) and at the stream's 0.1; and the kept rig: what each event after training and the gate changed.
    python trained_rig.py RUN_DIR ... > rows.jsonl   (rows: results/screens/round44_trained_rig.jsonl)"""
import json
import os
import sys
from pathlib import Path
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, str(Path(__file__).resolve().parents[3] / "benchmarks"))
import rig_quality as bench  # noqa: E402
from deeprig_lite import runs, config as runtime  # noqa: E402

runtime.setup_torch(int(os.environ.get("T", "2")))
for run in sys.argv[1:]:
    rig, cfg = runs.load_run(run, trained=True)
    kept, _ = runs.load_run(run)
    test = bench.character_test_set(cfg.data, cfg.test_fraction, cfg.seed)
    row = {"run": run}
    for name, gate in (("trained_gate0", 0.0), ("trained_gate01", 0.1)):
        rig.gate = gate
        f = bench.character_figures(rig, test)
        row.update({name: round(f["part_miou"], 4), f"{name}_mse_ratio": round(f["mse"] / f["ceiling_mse"], 3)})
    f = bench.character_figures(kept, test)
    row.update({"kept": round(f["part_miou"], 4), "kept_mse_ratio": round(f["mse"] / f["ceiling_mse"], 3)})
    print(json.dumps(row), flush=True)
