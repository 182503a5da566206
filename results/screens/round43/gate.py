"""Round 43: the colour events' gate (`refinement.colour_names_parts`: the bind image painted flat, every two neighbouring
channels of different colour) on finished per-character rigs, as `training.train` reads it after the motion event (the
rig kept, one sample of its file). Where round 42 replayed the colour events on the rig (`round42_colour_events.jsonl`),
the row carries their part mIoU change unjudged and whether round 42's judge by motion kept them.
    python gate.py RUN_DIR ... > rows.jsonl; python gate.py --summary rows.jsonl
(rows: results/screens/round43_gate.jsonl; the rigs: rigs.txt)"""
import json
import os
import sys
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
from deeprig_lite import dataset, grouping, refinement, runs, config as runtime

if sys.argv[1] == "--summary":
    rows = [json.loads(line) for f in sys.argv[2:] for line in open(f)]
    for r in rows:
        print(f"{r['run']:48s} {r['paint']:8s} share {r['colour_share']:.3f} hue spread {r['hue_spread']:.4f} "
              f"{'names its parts' if r['names_parts'] else '-'}" + ("" if r["gain"] is None else f"  unjudged {r['gain']:+.3f}"))
    for paint in ("parts", "clothed", "patterned", "mono", "footage"):
        rs = [r for r in rows if r["paint"] == paint]
        replayed = [r for r in rs if r["gain"] is not None]
        line = f"{paint}: {sum(r['names_parts'] for r in rs)} of {len(rs)} pass"
        if replayed:
            n = len(replayed)
            line += (f"; replayed {n}: unjudged {sum(r['gain'] for r in replayed) / n:+.3f}, judged (round 42) "
                     f"{sum(r['gain'] * r['judge_kept'] for r in replayed) / n:+.3f}, gated "
                     f"{sum(r['gain'] * r['names_parts'] for r in replayed) / n:+.3f}")
        print(line)
    sys.exit()
runtime.setup_torch(int(os.environ.get("T", "2")))
here = os.path.dirname(os.path.abspath(__file__))
replay = {}
for line in open(os.path.join(here, "..", "round42_colour_events.jsonl")):
    r = json.loads(line)
    replay[r["run"]] = (round(r["miou_after"] - r["miou_before"], 4), r["jr_after"] < r["jr_before"])
for run in sys.argv[1:]:
    rig, cfg = runs.load_run(run)
    bind = dataset.to_tensors(dataset.load(cfg.data), [0])["bind"]  # (1, 4, S, S)
    gate = refinement.colour_names_parts(bind, grouping.rig_weights(rig, bind))
    name = os.path.basename(str(cfg.data))
    paint = "footage" if "pose2sim" in name else next(p for p in ("parts", "clothed", "patterned", "mono") if p in name)
    gain, kept = replay.get(run, (None, None))
    print(json.dumps({"run": run, "data": str(cfg.data), "paint": paint, "colour_share": round(float(gate["colour_share"][0]), 4),
                      "hue_spread": round(float(gate["hue_spread"][0]), 5), "names_parts": bool(gate["names_parts"][0]),
                      "gain": gain, "judge_kept": kept}), flush=True)
