# One-off measurement of round 36 (results/rig_quality.md, "Round 36"): round 29's stream rig (seed 0, /tmp/r29/s0/streaming)
# on the per-character runs' held-out characters, against their own rigs. python stream_prior.py RUN_DIR [...] (library at 65e25fc).
"""The stream's rig (round 29, seed 0: trained on many Dataset A characters) on the per-character benchmark's characters,
never trained on them, against their own per-character rigs (after the event)."""
import sys
import json
import deeprig_lite  # noqa
from deeprig_lite import runs, metrics
sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[3] / "benchmarks"))
import motion_event as me
rq = me._benchmark("rig_quality")
stream, _ = runs.load_run("/tmp/r29/s0/streaming")
stream.eval()
for run in sys.argv[1:]:
    rig, cfg = runs.load_run(run)
    test = rq.character_test_set(cfg.data, cfg.test_fraction, cfg.seed)
    own = metrics.part_metrics(metrics.learned_weights(rig.eval(), test["bind"][:1])[0], test["parts"][0])["part_miou"]
    prior = metrics.part_metrics(metrics.learned_weights(stream, test["bind"][:1])[0], test["parts"][0])["part_miou"]
    print(json.dumps({"run": run, "own_rig_after_event": round(own, 4), "stream_rig_never_trained_on_it": round(prior, 4)}), flush=True)
