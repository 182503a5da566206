# One-off screen script of round 36 (results/rig_quality.md, "Round 36"), run with the library at commit e53dc10 on
# the pre-event checkpoints of per-character runs (motion_judge.event_samples). It patches grouping in place to try
# variants; none of them was adopted, so none is in the library. One thread: DEEPRIG_THREADS=1 OMP_WAIT_POLICY=PASSIVE.
# python round_votes.py OUT.jsonl RUN_DIR [...]
"""The motion event's rounds voted: per-pixel majority of the labels of several rounds (channels aligned to the last
round's by overlap), against the last round's labels alone. Part mIoU on trained rigs, two seeds."""
import sys
import deeprig_lite  # noqa
import torch
from scipy.optimize import linear_sum_assignment
from deeprig_lite import grouping, procedure
from common import event_start, mj  # beside this script


def align(lab, ref, m, inside):
    """lab's channels renumbered to match ref's by the most overlapping pixels (Hungarian)."""
    ov = torch.zeros(m, m).index_put_((lab[inside], ref[inside]), torch.ones(int(inside.sum())), accumulate=True)
    r, c = linear_sum_assignment(-ov.numpy())
    perm = torch.empty(m, dtype=torch.long)
    perm[torch.as_tensor(r)] = torch.as_tensor(c)
    return torch.where(inside, perm[lab], lab)


def vote(labs, m, inside):
    ref = labs[-1]
    counts = sum(procedure.one_hot(align(l, ref, m, inside)[None], m)[0] for l in labs)  # (m, S, S)
    counts = counts + 0.5 * procedure.one_hot(ref[None], m)[0]  # ties go to the last round
    return torch.where(inside, counts.argmax(0), ref)


out = sys.argv[1]
for run in sys.argv[2:]:
    rig, arrays, stack, bind, parts, tinv, m, lab0, inside, miou, row = event_start(run)
    for seed in (0, 10):
        g = grouping.regroupings(bind, lab0, tinv, stack[:16, 1:], m, seed=seed, composite=rig.composite)
        labs = [next(g)[0][0] for _ in range(5)]
        row[f"seed{seed}"] = {"rounds": [miou(l) for l in labs], "vote123": miou(vote(labs[:3], m, inside)),
                              "vote345": miou(vote(labs[2:], m, inside)), "vote12345": miou(vote(labs, m, inside)),
                              "vote23": miou(vote(labs[1:3], m, inside))}
    mj.emit(row, out)
