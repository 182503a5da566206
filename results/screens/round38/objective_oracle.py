"""Round 38 oracle: which objective's optimum is the true partition when the transforms are the true ones?
Free per-pixel logits (no Network A), fitted to one character's training poses (Adam, 8 samples a step) with the
transforms held at the truth; part mIoU of the argmax labels (channel j moves as part j, so no matching is needed, but
Hungarian matching is used as everywhere)."""

import sys
import json
import time
import torch
import torch.nn.functional as F
import deeprig_lite  # noqa: F401  (thread policy before torch)
import common
from deeprig_lite import grouping, skinning, characters, procedure

torch.set_num_threads(1)


name = sys.argv[1]
c = common.training_poses(name)
bind, parts, tinv, T, t = c["bind"], c["parts"], c["tinv"], c["targets"], c["split"]
N, P = len(T), 15
inside = grouping._inside(bind)[0]
out = {"rig": name}


def fit(kind, steps=800, lr=0.1):
    g = torch.Generator().manual_seed(0)
    logits = (0.01 * torch.randn(1, P, 64, 64, generator=torch.Generator().manual_seed(1))).requires_grad_(True)
    opt = torch.optim.Adam([logits], lr=lr)
    for s in range(steps):
        i = torch.randint(0, N, (8,), generator=g)
        if kind == "soft":
            w = torch.softmax(logits, 1)
        elif kind == "anneal":
            tau = 1.0 * (0.05 / 1.0) ** (s / (steps - 1))
            w = torch.softmax(logits / tau, 1)
        elif kind == "hard_st":
            soft = torch.softmax(logits, 1)
            hard = F.one_hot(soft.argmax(1), P).permute(0, 3, 1, 2).float()
            w = hard + soft - soft.detach()
        loss = procedure.l2(skinning.render_eq32(bind, w, tinv[i], composite="normalized"), T[i])
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        fit_l2 = float(procedure.l2(skinning.render_eq32(bind, torch.softmax(logits, 1), tinv[:64], composite="normalized"), T[:64]))
    out[kind + "_l2"] = round(fit_l2 * 1e3, 3)
    return common.miou(logits[0].argmax(0).detach().numpy(), parts, P)[0]


ideal = characters.idealised_weights(t["parts"][:1])
with torch.no_grad():
    out["truth_l2"] = round(float(procedure.l2(skinning.render_eq32(bind, ideal, tinv[:64], composite="normalized"), T[:64])) * 1e3, 3)
    r = torch.cat([grouping.residuals(bind, T[k : k + 16], tinv[k : k + 16]) for k in range(0, N, 16)])  # (N, n, P, S, S)
    mean_r = r.mean((0, 1))  # (P, S, S)
    out["per_pixel_residual"] = round(common.miou(mean_r.argmin(0).numpy(), parts, P)[0], 3)
    for k in (3, 5):
        sm = F.avg_pool2d(mean_r[None] * inside, k, 1, k // 2) / F.avg_pool2d(inside[None, None].float(), k, 1, k // 2).clamp_min(1e-6)
        out[f"residual_smoothed{k}"] = round(common.miou(sm[0].argmin(0).numpy(), parts, P)[0], 3)
    med = r.median(0).values.median(0).values
    out["per_pixel_residual_median"] = round(common.miou(med.argmin(0).numpy(), parts, P)[0], 3)
for kind in sys.argv[2:]:
    t0 = time.time()
    out[kind] = round(fit(kind), 3)
    out[kind + "_s"] = round(time.time() - t0)
print(json.dumps(out), flush=True)
