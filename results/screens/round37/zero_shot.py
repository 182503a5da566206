# One-off measurement of round 37: a stream run's kept rig on the per-character screen's characters, never trained on them.
# python zero_shot.py RUN_DIR clothed:6 mono:7 ... (character files from make_characters.py in $CHARACTERS, default ./characters)
"""A run's kept rig (never trained on the character) on the per-character screen's characters: the benchmark's figures."""
import json
import sys
import os
import deeprig_lite  # noqa
from deeprig_lite import runs
sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[3] / "benchmarks"))
import rig_quality as rq
CHARACTERS = os.environ.get("CHARACTERS", "characters")
rig, cfg = runs.load_run(sys.argv[1])
for spec in sys.argv[2:]:
    paint, seed = spec.split(":")
    seed = int(seed)
    data = f"{CHARACTERS}/{paint}{seed}.npz"
    fig = rq.character_figures(rig, rq.character_test_set(data, 0.1, seed))
    rigf = rq.character_rig_figures(rig, 64, seed + 7, 320, paint)
    print(json.dumps({"run": sys.argv[1], "paint": paint, "seed": seed, "part_miou": round(fig["part_miou"], 4),
                      "mse": fig["mse"], "ceiling_mse": fig["ceiling_mse"],
                      "rig_psnr_gap": round(rigf["ideal_psnr"] - rigf["rig_psnr"], 2)}), flush=True)
