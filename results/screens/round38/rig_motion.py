"""Round 38: the same per-pixel motion labelling (mean over the training poses of grouping.residuals, argmin) with the trained
rig's Network B transforms instead of the true ones, beside the rig's own labels and the ceiling (true transforms)."""

from pathlib import Path
import sys
import json
import torch
import deeprig_lite  # noqa: F401  (thread policy before torch)
import common
from deeprig_lite import runs, dataset, grouping, metrics

sys.path.insert(0, str(Path(__file__).resolve().parents[3] / "benchmarks"))
import rig_quality as rq

torch.set_num_threads(1)
for name in sys.argv[1:] or common.RUNS:
    paint, seed, run_dir, data = common.rig_paths(name)
    rig, cfg = runs.load_run(run_dir)
    arr = dataset.load(data)
    tr, te = dataset.split_indices(300, 0.1, seed=seed)
    t = dataset.to_tensors(arr, tr)
    stack = torch.cat([t["bind"][:, None], t["targets"]], 1)
    w, tinv = grouping.rig_start(rig, stack)
    m = w.shape[1]
    parts = torch.as_tensor(t["parts"][0])
    with torch.no_grad():
        cost = sum(
            grouping.residuals(t["bind"][:1], t["targets"][i : i + 16], tinv[i : i + 16]).sum((0, 1)) for i in range(0, len(tinv), 16)
        )
    oh = lambda lab: torch.nn.functional.one_hot(lab, m).permute(2, 0, 1).float()
    score = lambda lab: metrics.part_metrics(oh(lab), parts, P=15)["part_miou"]
    test = rq.character_test_set(data, 0.1, seed)
    print(
        json.dumps(
            {
                "rig": name,
                "rig_labels": round(rq.character_figures(rig, test)["part_miou"], 3),
                "motion_labels_rig_T": round(score(cost.argmin(0)), 3),
                "motion_ceiling_true_T": round(rq.motion_ceiling(data, 0.1, seed)[1], 3),
            }
        ),
        flush=True,
    )
