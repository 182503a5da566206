# round 40 (results/rig_quality.md): Network B refitted longer after the motion event, replayed on finished rigs
"""Replay: the kept rig of a finished per-character run (after its motion event), Network B refitted `extra` more steps
(grouping.refit_network_b, stacked or sparse renderer); held-out L2 before/after and seconds per step."""
import os, sys, glob, json, time, copy
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
import deeprig_lite, torch
from deeprig_lite import runs, training, grouping, procedure, skinning, config as runtime
runtime.setup_torch(int(os.environ.get("T", "2")))
extra = int(os.environ.get("EXTRA", "300"))
for d in sys.argv[1:]:
    run = (glob.glob(d + "/character_*/") or [d])[0]
    rig, cfg = runs.load_run(run)
    data = training.Batches(cfg)
    test = training.stack_of(data.test)
    batch_stack = lambda k: training.stack_of(data.batch(k))
    def held_out(r):
        with torch.no_grad():
            return float(procedure.l2(r.procedure(test).output, test[:, 1:]))
    row = {"run": d.split("/")[-1], "mse_kept": held_out(rig)}
    for layout in ("stacked", "sparse"):
        r = copy.deepcopy(rig)
        orig = skinning.render_eq32  # each arm's layout forced (the refit itself renders "sparse" from round 40 on)
        grouping.skinning.render_eq32 = lambda *a, layout=layout, **k: orig(*a, **{**k, "layout": layout})
        t0 = time.perf_counter()
        grouping.refit_network_b(r, batch_stack, 100_000, steps=extra)
        row[f"s_per_step_{layout}"] = (time.perf_counter() - t0) / extra
        grouping.skinning.render_eq32 = orig
        row[f"mse_{layout}"] = held_out(r)
    print(json.dumps(row), flush=True)
