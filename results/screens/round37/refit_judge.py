# One-off measurement of round 37: rigs' weights judged by held-out reconstruction after refitting Network B alone.
# python refit_judge.py FILE.npz SEED name=RUN ... (SEED: the run's seed, which fixes its test split)
"""A rig's weights on a character's file judged by reconstruction after Network B alone is refitted to them (Network A's
weights held fixed, `grouping.refit_network_b`): the held-out MSE after 0, 300 and 1000 refit steps. Separates how good
the weights are from how well the rig's Network B knows this character's motion. One JSON line per rig."""
import json
import sys
import deeprig_lite  # noqa
import torch
from deeprig_lite import dataset, grouping, recipes, runs
sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[3] / "benchmarks"))
import motion_event as me
rq = me._benchmark("rig_quality")
data, seed, rigs = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
arrays = dataset.load(data)
cfg = recipes.TrainConfig(data=data, m=15, seed=seed).resolved()
cfg.size = arrays["bind"].shape[1]
train_idx, _ = dataset.split_indices(len(arrays["bind"]), cfg.test_fraction, seed=cfg.seed)
def batch_stack(k):
    s = dataset.to_tensors(arrays, [train_idx[(k * cfg.batch_size + i) % len(train_idx)] for i in range(cfg.batch_size)])
    return torch.cat([s["bind"][:, None], s["targets"]], 1)
for name in rigs:
    label, path = name.split("=")
    rig, _ = runs.load_run(path)
    row = {"data": data, "rig": label, "path": path, "refit": {}}
    done = 0
    for steps in (0, 300, 1000):
        if steps > done:
            grouping.refit_network_b(rig, batch_stack, done, steps - done)
            done = steps
        row["refit"][steps] = me.figures(rig, cfg, arrays, rq)
    print(json.dumps(row), flush=True)
