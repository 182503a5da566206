# One-off measurement of round 37 (results/rig_quality.md, "Round 37"): a stream run's kept rig on the streaming
# benchmark's 64 held-out characters in three paints. python prior_held_out.py RUN_DIR
"""Held-out figures of a stream run's kept rig on the benchmark's 64 held-out characters in each paint."""
import json
import sys
import deeprig_lite  # noqa
from deeprig_lite import runs
sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[3] / "benchmarks"))
import rig_quality as rq
rig, cfg = runs.load_run(sys.argv[1])
out = {}
for paint in ("parts", "clothed", "mono"):
    f = rq.streaming_figures(rig, rq.held_out_set(64, 64, 0, paint), 10)
    out[paint] = {k: round(v, 4) for k, v in f.items()}
    print(paint, out[paint], flush=True)
print(json.dumps(out))
