"""Round 40's end-to-end rows: each paired run's benchmark JSON (the last line of its log) with its motion event's log
(the run's last history record). python rows.py WORK > ../round40_e2e.jsonl"""
import glob
import json
import sys

for log in sorted(glob.glob(f"{sys.argv[1]}/*_*.log")):
    arm, case = log.split("/")[-1][:-4].split("_", 1)
    lines = [ln for ln in open(log) if ln.startswith("{")]
    if not lines:
        continue
    bench = json.loads(lines[-1])
    history = glob.glob(log[:-4] + "/*/history.jsonl")
    event = {k: v for k, v in json.loads(open(history[0]).read().splitlines()[-1]).items() if k.startswith("motion_")} \
        if history else {}
    paint = case.rstrip("0123456789")
    keys = ("part_miou", "mse", "mse_ratio", "rig_psnr_gap", "steps", "motion_ceiling_part_miou")
    print(json.dumps({"arm": arm, "case": case, **{k: bench.get(f"{paint}_character_{k}", bench.get(f"character_{k}"))
                                                   for k in keys}, **event}))
