"""Round 42 replay: the stream's colour events after training (`refinement.after_training`, the stream's settings) on the
kept rig of a finished per-character run (after its motion event), then three judges of their labels against the rig's
own: `grouping.motion_fit` from Network B's transforms with 60 refinement steps (j60), with 200 (j200), and after Network B
is refitted 200 steps (jr, then 60: what `grouping.judged_change` adopted). Part mIoU and held-out L2 before and after,
and the seconds of each piece. Run on round 39's and 41's rigs, two shards at once at one thread each:
    T=1 python colour_events.py $(head -12 rigs.txt) > a.jsonl & T=1 python colour_events.py $(tail -12 rigs.txt) > b.jsonl
(rows: results/screens/round42_colour_events.jsonl; `python summarise.py a.jsonl b.jsonl`; 64 copies of the character per
round, as the events ran before `refinement.after_training` read one sample of one character)."""
import os
import sys
import json
import time
import copy
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
import torch
sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "..", "benchmarks"))
from dataclasses import replace
from deeprig_lite import runs, training, procedure, refinement, recipes, grouping, config as runtime
import rig_quality as rq
runtime.setup_torch(int(os.environ.get("T", "1")))
stream_events = recipes.TrainConfig(recipe="parts").resolved().events
def judge(q, stack, steps):
    q.eval()
    w, tinv = grouping.rig_start(q, stack)
    t0 = time.perf_counter()
    v = grouping.motion_fit(stack[:1, 0], procedure.labels(w), tinv, stack[:, 1:], w.shape[1], steps=steps, composite=q.composite)
    return v, time.perf_counter() - t0
for run in sys.argv[1:]:
    name = run.split("/r")[1].replace("/", "_")
    rig, cfg = runs.load_run(run)
    data = training.Batches(cfg)
    bs = lambda k: training.stack_of(data.batch(k))
    test = rq.character_test_set(cfg.data, cfg.test_fraction, cfg.seed)
    before = rq.character_figures(rig, test)
    r = copy.deepcopy(rig)
    t0 = time.perf_counter()
    ev = refinement.after_training(r, replace(cfg, events=stream_events), bs, 100_000)
    secs = time.perf_counter() - t0
    after = rq.character_figures(r, test)
    stacks, k = [], 300_000
    while sum(len(s) for s in stacks) < grouping.CHECK_SAMPLES:
        stacks.append(bs(k))
        k += 1
    stack = torch.cat(stacks)[:grouping.CHECK_SAMPLES]
    row = {"run": run, "name": name, "miou_before": round(before["part_miou"], 4), "miou_after": round(after["part_miou"], 4),
           "mse_before": before["mse"], "mse_after": after["mse"], "splits": ev["final_splits"], "recuts": ev["final_recuts"],
           "events_seconds": round(secs, 1)}
    for steps in (60, 200):
        (row[f"j{steps}_before"], tb), (row[f"j{steps}_after"], ta) = judge(rig, stack, steps), judge(r, stack, steps)
        row[f"j{steps}_seconds"] = round(ta, 1)
    rb = copy.deepcopy(rig)  # the rig's own Network B refitted as long, for a fair pair
    t1 = time.perf_counter()
    grouping.refit_network_b(r, bs, 200_000, steps=200)
    row["refit_seconds"] = round(time.perf_counter() - t1, 1)
    grouping.refit_network_b(rb, bs, 200_000, steps=200)
    row["mse_refit_after"], row["mse_refit_before"] = rq.character_figures(r, test)["mse"], rq.character_figures(rb, test)["mse"]
    (row["jr_before"], _), (row["jr_after"], _) = judge(rb, stack, 60), judge(r, stack, 60)
    print(json.dumps(row), flush=True)
