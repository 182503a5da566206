"""Round 45, screened, not adopted: after the vote, a colour region no channel calls home gets the smaller of two channels
at home in one region (its pixels there go to the larger). Labels only; part mIoU before/after on finished rigs.
    python reassign_screen.py RUN_DIR ... > rows.jsonl   (rows: results/screens/round45_reassign_screen.jsonl)"""
import json
import os
import sys
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "..", "benchmarks"))
import torch
from deeprig_lite import runs, refinement, metrics, procedure, config as runtime
import rig_quality as rq
runtime.setup_torch(1)

def reassign(region, lab, m):
    inside = region >= 0
    ids, counts = region[inside].unique(return_counts=True)
    big = ids[counts >= refinement.REGION_SHARE * inside.sum()]
    held = torch.stack([torch.bincount(lab[region == r], minlength=m).float() for r in big], 1)  # (m, R)
    share = held / held.sum(0)
    home = share.argmax(1)
    homes = {k: [c for c in range(m) if share[c, k] > 0 and home[c] == k] for k in range(len(big))}
    orphans = sorted([k for k in homes if not homes[k]], key=lambda k: -held[:, k].sum())
    doubles = sorted([k for k in homes if len(homes[k]) >= 2], key=lambda k: -held[:, k].sum())
    new = lab.clone()
    for k in orphans:
        if not doubles:
            break
        q = doubles.pop(0)
        hs = sorted(homes[q], key=lambda c: held[c, q])
        y, keep = hs[0], hs[-1]
        new[(region == big[q]) & (lab == y)] = keep
        new[(region == big[k])] = y
    return new

for run in sys.argv[1:]:
    rig, cfg = runs.load_run(run)
    test = rq.character_test_set(cfg.data, cfg.test_fraction, cfg.seed)
    b, par = test["bind"][:1], test["parts"][0]
    rig.vote = True
    with torch.no_grad():
        w = metrics.learned_weights(rig.eval(), b)
    m = w.shape[1]
    if not bool(refinement.votes(b, w)[0]):
        print(json.dumps({"run": run, "votes": False}), flush=True)
        continue
    lab = w[0].argmax(0)
    region = refinement.colour_regions(b)[0]
    new = torch.where(region >= 0, reassign(region, torch.where(region >= 0, lab, 0), m), lab)
    before = metrics.part_metrics(w[0], par)["part_miou"]
    after = metrics.part_metrics(procedure.one_hot(new[None], m)[0], par)["part_miou"]
    print(json.dumps({"run": run, "voted": round(before, 4), "reassigned": round(after, 4)}), flush=True)
