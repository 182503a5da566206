# One-off measurement of round 37: a per-character run on the pose2sim footage, cold or from the prior (needs the library
# at commit a48a2d5, which had TrainConfig.start_from). python pose2sim_run.py ARM FILE OUT PRIOR
"""One per-character run on the pose2sim footage (Dataset B), 10 minutes, one thread: `cold` (the shipped recipe) or
`gentle` (start_from the stream prior, Adam at 1e-4, no re-seeding); then its held-out MSE, and the prior's own."""
import json
import sys
import deeprig_lite  # noqa
from deeprig_lite import dataset, recipes, runs, training
sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[3] / "benchmarks"))
import motion_event as me
rq = me._benchmark("rig_quality")
arm, data, out, prior = sys.argv[1:5]
extra = dict(start_from=prior, lr=1e-4, reseed=recipes.Reseeding(every=0)) if arm == "gentle" else {}
cfg = recipes.TrainConfig(data=data, m=15, epochs=1_000_000, max_minutes=10, seed=0, snapshot=False, threads=1, **extra)
r = training.train(cfg, out, quiet=True)
arrays = dataset.load(data)
rig, rcfg = runs.load_run(out)
row = {"arm": arm, "steps": r["step"], "kept": me.figures(rig, rcfg, arrays, rq)}
trained, _ = runs.load_run(out, trained=True)
row["trained"] = me.figures(trained, rcfg, arrays, rq)
if arm == "gentle":
    p, _ = runs.load_run(prior)
    row["prior"] = me.figures(p, rcfg, arrays, rq)
print(json.dumps(row), flush=True)
