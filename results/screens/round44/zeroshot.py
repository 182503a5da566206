"""Round 44: a stream's rig, never trained on a character, on per-character benchmark files: part mIoU of its weights
(band and pooling gate as the rig was made), beside what the per-character run on that file (the file's name without
.npz, where it exists) finished with.
    python zeroshot.py STREAM_RUN FILE.npz ... > rows.jsonl   (rows: results/screens/round44_zeroshot.jsonl)"""
import json
import os
import sys
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
from deeprig_lite import dataset, grouping, metrics, runs, config as runtime

runtime.setup_torch(int(os.environ.get("T", "2")))
rig, _ = runs.load_run(sys.argv[1])
for f in sys.argv[2:]:
    d = dataset.to_tensors(dataset.load(f), [0])
    z = metrics.part_metrics(grouping.rig_weights(rig, d["bind"])[0], d["parts"][0], P=len(d["parents"]))
    history = f[:-4] + "/history.jsonl"
    run = json.loads(open(history).read().splitlines()[-1]).get("part_miou") if os.path.exists(history) else None
    print(json.dumps({"stream": sys.argv[1], "data": f, "start_part_miou": round(z["part_miou"], 4),
                      "grouped": z["grouped_channels"], "run_part_miou": None if run is None else round(run, 4)}), flush=True)
