# One-off screen script of round 36 (results/rig_quality.md, "Round 36"), run with the library at commit e53dc10 on
# the pre-event checkpoints of per-character runs (motion_judge.event_samples). It patches grouping in place to try
# variants; none of them was adopted, so none is in the library. One thread: DEEPRIG_THREADS=1 OMP_WAIT_POLICY=PASSIVE.
# python pixel_boundary_step.py LAMBDA:REFITS:SAMPLES[,...] OUT.jsonl RUN_DIR [...]
"""A boundary step by motion after the event's rounds, on trained rigs: pixels near a channel boundary move to the touching
channel whose refitted motion explains them best (Potts smoothing, ICM). Part mIoU per variant."""
import sys
import time
import deeprig_lite  # noqa
import torch
import torch.nn.functional as F
from deeprig_lite import grouping, procedure
from common import event_start, mj  # beside this script
grouping.SAMPLES, grouping.CHECK_SAMPLES = 32, 16


def neighbour_counts(lab, m, k=3):
    """(m, S, S): how many of each pixel's k x k neighbours (itself included) carry each label."""
    oh = procedure.one_hot(lab, m)  # (1, m, S, S)
    return F.avg_pool2d(oh, k, 1, k // 2, count_include_pad=False)[0] * k * k


def band_step(lab, r, inside, m, lam, iters=5, k=3):
    """ICM: each inside pixel takes argmin_j r[j] + lam * (#neighbours not j), among labels present around it."""
    for _ in range(iters):
        cnt = neighbour_counts(lab, m, k)  # (m, S, S)
        present = cnt > 0
        energy = r + lam * (k * k - cnt)
        energy = torch.where(present, energy, torch.inf)
        new = torch.where(inside, energy.argmin(0), lab[0])[None]
        if torch.equal(new, lab):
            break
        lab = new
    return lab


names = sys.argv[1].split(",")
out = sys.argv[2]
for run in sys.argv[3:]:
    rig, arrays, stack, bind, parts, tinv, m, lab0, inside, miou, row = event_start(run)
    fit_on, check = slice(0, 16), slice(16, 48)  # fit fragments on 16 (as the event); residuals for the band on 32
    g = grouping.regroupings(bind, lab0, tinv, stack[fit_on, 1:], m, seed=0, composite=rig.composite)
    for _ in range(3):
        lab, t, _ = next(g)
    row["18x3"] = miou(lab)
    t0 = time.perf_counter()
    for name in names:
        lam_s, it_s, pool_s = name.split(":")  # lambda (x1e-3), outer refits, which samples the residual reads
        lam, outer = float(lam_s) * 1e-3, int(it_s)
        sl = {"fit": fit_on, "all": slice(0, 48)}[pool_s]
        cur, tc = lab, t
        for _ in range(outer):
            tc = procedure.refine_transforms(bind, procedure.one_hot(cur, m), tc[sl], stack[sl, 1:], 60, composite=rig.composite)
            with torch.no_grad():
                r = grouping.residuals(bind, stack[sl, 1:], tc).mean((0, 1))  # (m, S, S)
                cur = band_step(cur, r, inside, m, lam)
            tc = t
        row[name] = {"miou": miou(cur), "changed": round(float((cur[0] != lab[0])[inside].float().mean()), 4)}
    row["seconds"] = round(time.perf_counter() - t0, 1)
    mj.emit(row, out)
