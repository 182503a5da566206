"""Round 43: the colour events' gate (`refinement.colour_names_parts`) on fresh Dataset A characters of every paint,
read with their true parts as the weights (what a rig that found the parts would give), out of the sample its
thresholds were chosen on: how often each paint passes, and the spread of its two readings.
    python gate_truth.py [N] [SEED] > rows.jsonl   (rows: results/screens/round43_gate_truth.jsonl)"""
import json
import os
import sys
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
import torch
from deeprig_lite import characters, refinement, config as runtime

runtime.setup_torch(int(os.environ.get("T", "2")))
N, seed = (int(sys.argv[1]), int(sys.argv[2])) if len(sys.argv) > 2 else (200, 500)
for paint in ("parts", "clothed", "patterned", "mono"):
    s = characters.generate(N, characters.CharacterConfig(paint=paint), seed=seed)
    gate = refinement.colour_names_parts(s["bind"], characters.idealised_weights(s["parts"]))
    share, spread = gate["colour_share"], gate["hue_spread"]
    q = lambda v: [round(float(x), 4) for x in v.quantile(torch.tensor([0.0, 0.1, 0.5, 0.9, 1.0]))]  # noqa: E731
    print(json.dumps({"paint": paint, "characters": N, "seed": seed, "pass": int(gate["names_parts"].sum()),
                      "share_min_p10_median_p90_max": q(share), "hue_spread_min_p10_median_p90_max": q(spread),
                      "fail_share": int((share < refinement.NAMES_PARTS).sum()), "fail_flat": int((spread > refinement.FLAT).sum())}),
          flush=True)
