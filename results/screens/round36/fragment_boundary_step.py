# One-off screen script of round 36 (results/rig_quality.md, "Round 36"), run with the library at commit e53dc10 on
# the pre-event checkpoints of per-character runs (motion_judge.event_samples). It patches grouping in place to try
# variants; none of them was adopted, so none is in the library. One thread: DEEPRIG_THREADS=1 OMP_WAIT_POLICY=PASSIVE.
# python fragment_boundary_step.py CELL:MARGIN:REFITS:SAMPLES[,...] OUT.jsonl RUN_DIR [...]
"""A boundary step by motion after the event's rounds, at the fragment level: the final channels cut into small fragments,
each moved to the touching channel whose refitted motion explains its pixels best. Part mIoU per variant."""
import sys
import time
import deeprig_lite  # noqa
import torch
import torch.nn.functional as F
from deeprig_lite import grouping, procedure
from common import event_start, mj  # beside this script
grouping.SAMPLES, grouping.CHECK_SAMPLES = 32, 16


def frag_step(lab, r, inside, m, cell, margin, gen):
    """Cut lab's channels into `cell`-pixel fragments; each goes to the touching channel of least mean residual `r (m,S,S)`
    over its pixels where that beats its own channel's by `margin` (relative)."""
    frag, parent = grouping.fragments(lab[0], inside, m, cell, generator=gen)
    K = len(parent)
    member = procedure.one_hot(frag.clamp_min(0)[None], K)[0] * (frag >= 0)  # (K, S, S)
    size = member.flatten(1).sum(1).clamp_min(1)
    per = torch.einsum("msx,ksx->km", r, member) / size[:, None]  # (K, m)
    near_ch = F.max_pool2d(procedure.one_hot(lab, m), 3, 1, 1)[0]  # (m, S, S) each channel dilated by a pixel
    near = torch.einsum("msx,ksx->km", near_ch, member) > 0
    per = torch.where(near, per, torch.inf)
    best = per.argmin(1)
    own = per.gather(1, parent[:, None])[:, 0]
    move = per.min(1).values < (1 - margin) * own
    new_ch = torch.where(move, best, parent)
    return torch.where(inside, new_ch[frag.clamp_min(0)], lab[0])[None]


names = sys.argv[1].split(",")
out = sys.argv[2]
for run in sys.argv[3:]:
    rig, arrays, stack, bind, parts, tinv, m, lab0, inside, miou, row = event_start(run)
    fit_on = slice(0, 16)
    g = grouping.regroupings(bind, lab0, tinv, stack[fit_on, 1:], m, seed=0, composite=rig.composite)
    for _ in range(3):
        lab, t, _ = next(g)
    row["18x3"] = miou(lab)
    t0 = time.perf_counter()
    for name in names:
        cell_s, margin_s, outer_s, pool_s = name.split(":")
        cell, margin, outer = float(cell_s), float(margin_s), int(outer_s)
        sl = {"fit": fit_on, "all": slice(0, 48)}[pool_s]
        cur, per = lab, []
        for o in range(outer):
            tc = procedure.refine_transforms(bind, procedure.one_hot(cur, m), t[sl], stack[sl, 1:], 60, composite=rig.composite)
            with torch.no_grad():
                r = 0
                for k in range(0, len(tc), 8):
                    r = r + grouping.residuals(bind, stack[sl][k:k + 8, 1:], tc[k:k + 8]).sum((0, 1))
                cur = frag_step(cur, r, inside, m, cell, margin, torch.Generator().manual_seed(100 + o))
            per.append(miou(cur))
        row[name] = {"rounds": per, "changed": round(float((cur[0] != lab[0])[inside].float().mean()), 4)}
    row["seconds"] = round(time.perf_counter() - t0, 1)
    mj.emit(row, out)
