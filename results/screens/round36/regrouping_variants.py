# One-off screen script of round 36 (results/rig_quality.md, "Round 36"), run with the library at commit e53dc10 on
# the pre-event checkpoints of per-character runs (motion_judge.event_samples). It patches grouping in place to try
# variants; none of them was adopted, so none is in the library. One thread: DEEPRIG_THREADS=1 OMP_WAIT_POLICY=PASSIVE.
# python round36_regrouping_variants.py VARIANT[,VARIANT...] OUT.jsonl RUN_DIR [RUN_DIR ...]
"""Rounds of motion_clusters with a schedule of fragment sizes, on trained rigs: part mIoU and the judge's fit per variant,
plus the oracle ceiling of each cell size (each fragment of the rig's labels given its majority true part)."""
import sys
import time
import deeprig_lite  # noqa
import torch
from deeprig_lite import grouping, metrics, procedure
from common import event_start, mj  # beside this script
VARIANTS = {"18x3": ([18, 18, 18], 16, 30), "18-12-8": ([18, 12, 8], 16, 30), "18x5": ([18] * 5, 16, 30), "12x3": ([12, 12, 12], 16, 30),
            "26-18-12": ([26, 18, 12], 16, 30), "s32": ([18, 18, 18], 32, 30), "st60": ([18, 18, 18], 16, 60), "s8": ([18, 18, 18], 8, 30),
            "18-18-8": ([18, 18, 8], 16, 30), "18-12-8-8": ([18, 12, 8, 8], 16, 30)}
VARIANTS.update({"f18x3": ([-18, -18, -18], 16, 30), "18-f12-f8": ([18, -12, -8], 16, 30), "f12x3": ([-12, -12, -12], 16, 30),
                 "18x3s": ([18, 18, 18], 16, 30), "st60s": ([18, 18, 18], 16, 60), "st100": ([18, 18, 18], 16, 100)})
_fragments = grouping.fragments


def free_fragments(labels, inside, m, cell, iterations=15, generator=None):
    """k-means cells of all the character's pixels, by position, ignoring the channels; each cell's parent the channel most
    of its pixels carry."""
    one = torch.where(inside, torch.zeros_like(labels), labels)
    frag, _ = _fragments(one, inside, 1, cell, iterations, generator)
    K = int(frag.max()) + 1
    votes = torch.zeros(K, m).index_put_((frag[inside], labels[inside]), torch.ones(int(inside.sum())), accumulate=True)
    return frag, votes.argmax(1)


VARIANTS.update({"bi18x3": ([18, 18, 18], 16, 30), "bi-st60": ([18, 18, 18], 16, 60), "bit18x3": ([18, 18, 18], 16, 30),
                 "bi18x3s": ([18, 18, 18], 16, 30), "18x3t": ([18, 18, 18], 16, 30), "bi18x3t": ([18, 18, 18], 16, 30)})
import torch.nn.functional as F  # noqa: E402
from deeprig_lite import procedure as _p  # noqa: E402
_refine = _p.refine_transforms
STATE = {}


def best_init_refine(bind, hard, tinv_k, targets, steps, composite="normalized", **kw):
    """Each fragment's motion starts from the channel transform (of all m, or touching ones) that explains its pixels best
    under the rig's current transforms, not from its own channel's."""
    t_ch = STATE["t"]  # (N, n, m, 2, 3) the channels' transforms this round
    frag_hard = hard[0]  # (K, S, S)
    with torch.no_grad():
        r = 0
        for k in range(0, len(targets), 8):
            r = r + grouping.residuals(bind, targets[k:k + 8], t_ch[k:k + 8]).sum((0, 1))  # (m, S, S)
        per = torch.einsum("msx,ksx->km", r, frag_hard)
        size = frag_hard.flatten(1).sum(1).clamp_min(1)[:, None]
        per = per / size  # (K, m)
        if STATE.get("touching"):
            lab = STATE["lab"][0]
            oh = F.max_pool2d(_p.one_hot(lab[None], t_ch.shape[2])[0][None].float(), 3, 1, 1)[0]  # (m, S, S) dilated channels
            near = torch.einsum("msx,ksx->km", oh, frag_hard) > 0
            per = torch.where(near, per, torch.inf)
        best = per.argmin(1)  # (K,)
    return _refine(bind, hard, t_ch[:, :, best], targets, steps, composite=composite, **kw)


VARIANTS.update({"geo18x3": ([18, 18, 18], 16, 30), "mix18x3": ([18, 18, 18], 16, 30)})
from deeprig_lite import transforms as _tr  # noqa: E402
_costs = grouping.fragment_costs


def geo_costs(bind, frag, tinv, targets, chunk=8, mix=False):
    """cost[a, b]: the mean over poses of the squared distance between where a's and b's motions carry a's pixels, plus
    the same over b's pixels (pixels²)."""
    K = tinv.shape[2]
    S = frag.shape[-1]
    A = _tr.invert(tinv)  # (N, n, K, 2, 3) forward maps
    xy = _tr.pixel_grid(S, S, torch.float32)  # (S, S, 2)
    ph = torch.cat([xy, torch.ones(S, S, 1)], -1)  # (S, S, 3)
    member = (_p.one_hot(frag.clamp_min(0)[None], K, torch.float32)[0] * (frag >= 0))  # (K, S, S)
    size = member.flatten(1).sum(1)
    M = torch.einsum("ksx,sxi,sxj->kij", member, ph, ph) / size.clamp_min(1)[:, None, None]  # (K, 3, 3)
    total = torch.zeros(K, K)
    for a in range(K):
        D = A[:, :, a:a + 1] - A  # (N, n, K, 2, 3)
        ca = torch.einsum("tnkij,jl,tnkil->k", D, M[a], D)  # over a's pixels
        cb = torch.einsum("tnkij,kjl,tnkil->k", D, M, D)  # over each b's pixels
        total[a] = (ca + cb) / (A.shape[0] * A.shape[1])
    total = 0.5 * (total + total.T)
    if mix:
        res, _ = _costs(bind, frag, tinv, targets, chunk)
        off = ~torch.eye(K, dtype=torch.bool)
        total = total / total[off].median().clamp_min(1e-12) + res / res[off].abs().median().clamp_min(1e-12)
    return total, size


names = sys.argv[1].split(",")
grouping.SAMPLES, grouping.CHECK_SAMPLES = 32, 16
out = sys.argv[2]
for run in sys.argv[3:]:
    rig, arrays, stack, bind, parts, tinv, m, lab0, inside, miou, row = event_start(run)
    check = slice(32, 48)
    P = int(parts.max()) + 1
    for cell in (18, 12, 8):
        frag, parent = _fragments(lab0[0], inside, m, cell, generator=torch.Generator().manual_seed(0))
        K = len(parent)
        ones = torch.ones(int(inside.sum()))
        votes = torch.zeros(K, P + 1).index_put_((frag[inside], parts[inside].clamp_min(-1) + 1), ones, accumulate=True)
        maj = votes[:, 1:].argmax(1)
        lab = torch.where(inside, maj[frag.clamp_min(0)], torch.zeros_like(frag))[None]
        row[f"oracle{cell}"] = round(metrics.part_metrics(procedure.one_hot(lab, P)[0], parts)["part_miou"], 4)
    for name in names:
        t0 = time.perf_counter()
        lab, t, per = lab0, tinv, []
        cells, samples, steps = VARIANTS[name]
        fit_on = slice(0, samples)
        for k, cell in enumerate(cells):
            grouping.fragments = free_fragments if cell < 0 else _fragments
            geo = lambda *a, **kw: geo_costs(*a, **kw, mix=name.startswith("mix"))  # noqa: E731
            grouping.fragment_costs = geo if name[:3] in ("geo", "mix") else _costs
            STATE.update(t=t[fit_on], lab=lab, touching=name.startswith("bit"))
            grouping.procedure.refine_transforms = best_init_refine if name.startswith("bi") else _refine
            cell = abs(cell)
            seed = k + {"s": 10, "t": 20}.get(name[-1], 0)  # the fragments' seeds: 0, 1, 2 or 10, 11, 12 or 20, 21, 22
            lab, moved = grouping.motion_clusters(bind, lab, t[fit_on], stack[fit_on, 1:], m, cell=cell, steps=steps,
                                                  composite=rig.composite, generator=torch.Generator().manual_seed(seed))
            t = t[:, :, moved]
            per.append(miou(lab))
        grouping.procedure.refine_transforms = _refine
        fit = grouping.motion_fit(bind, lab, t[check], stack[check, 1:], m, composite=rig.composite)
        row[name] = {"rounds": per, "fit": round(fit * 1e3, 4), "seconds": round(time.perf_counter() - t0, 1)}
    mj.emit(row, out)
