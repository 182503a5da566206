"""Round 45: the colour events' gate (`refinement.colour_names_parts`) read both ways, round 43's (`colour_share`, code at
10772ab, re-implemented below: the share of the boundary between the rig's channels that lies between channels of unlike
median colour) and this round's (`channels_per_colour`: the most channels one colour region of the bind image holds).
    python gate.py truth [N] [SEED] > rows.jsonl    Dataset A's characters of every paint, read with their true parts
    python gate.py RUN_DIR ... > rows.jsonl         finished per-character rigs, as `training.train` reads them
(rows: results/screens/round45_gate_truth.jsonl, round45_gate.jsonl; the rigs: rigs.txt)"""
import json
import os
import sys
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
import torch
from deeprig_lite import characters, dataset, grouping, refinement, runs, config as runtime


def colour_share(bind, weights, step=0.05):  # round 43's reading (refinement.colour_share at 10772ab)
    B, m = weights.shape[:2]
    lab, colour = refinement._labelled_colours(bind, weights)
    median = refinement._channel_medians(colour, lab, m)
    apart = (median[:, :, None] - median[:, None]).norm(dim=-1) > step
    between, boundary = lab.new_zeros(B), lab.new_zeros(B)
    batch = torch.arange(B)[:, None, None]
    for a, b in ((lab[:, :, 1:], lab[:, :, :-1]), (lab[:, 1:], lab[:, :-1])):
        edge = (a >= 0) & (b >= 0) & (a != b)
        between = between + (edge & apart[batch, a.clamp_min(0), b.clamp_min(0)]).flatten(1).sum(1)
        boundary = boundary + edge.flatten(1).sum(1)
    return between / boundary.clamp_min(1)


def read(bind, weights):
    g = refinement.colour_names_parts(bind, weights)
    share = colour_share(bind, weights)
    old = (share >= 0.95) & (g["hue_spread"] <= refinement.FLAT)
    return share, g, old


runtime.setup_torch(int(os.environ.get("T", "2")))
if sys.argv[1] == "truth":
    N, seed = (int(sys.argv[2]), int(sys.argv[3])) if len(sys.argv) > 3 else (200, 500)
    for paint in ("parts", "clothed", "patterned", "mono"):
        s = characters.generate(N, characters.CharacterConfig(paint=paint), seed=seed)
        share, g, old = read(s["bind"], characters.idealised_weights(s["parts"]))
        per = g["channels_per_colour"]
        print(json.dumps({"paint": paint, "characters": N, "seed": seed, "pass_round43": int(old.sum()),
                          "pass": int(g["names_parts"].sum()),
                          "channels_per_colour": {int(k): int((per == k).sum()) for k in per.unique()},
                          "fail_flat": int((g["hue_spread"] > refinement.FLAT).sum())}), flush=True)
    sys.exit()
for run in sys.argv[1:]:
    rig, cfg = runs.load_run(run)
    bind = dataset.to_tensors(dataset.load(cfg.data), [0])["bind"]  # (1, 4, S, S)
    share, g, old = read(bind, grouping.rig_weights(rig, bind))
    name = os.path.basename(str(cfg.data))
    paint = "footage" if "pose2sim" in name else next(p for p in ("parts", "clothed", "patterned", "mono") if p in name)
    print(json.dumps({"run": run, "paint": paint, "colour_share": round(float(share[0]), 4), "pass_round43": bool(old[0]),
                      "channels_per_colour": int(g["channels_per_colour"][0]), "hue_spread": round(float(g["hue_spread"][0]), 5),
                      "names_parts": bool(g["names_parts"][0])}), flush=True)
