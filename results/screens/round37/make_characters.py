# One-off helper of round 37: the per-character screen's character files, as benchmarks/rig_quality.py makes them (seed S:
# character S + 7, 300 samples at 64²). python make_characters.py OUT_DIR clothed:6 mono:7 parts:4 clothed:13 mono:14 parts:5
"""Dataset A files of single characters, one per PAINT:SEED."""
import sys
from pathlib import Path

import deeprig_lite  # noqa
from deeprig_lite import characters

out = Path(sys.argv[1])
out.mkdir(parents=True, exist_ok=True)
for spec in sys.argv[2:]:
    paint, seed = spec.split(":")
    characters.make_dataset_a(out / f"{paint}{seed}.npz", 300, characters.CharacterConfig(size=64, paint=paint, poses="alpha"),
                              seed=int(seed) + 7, force=True, quiet=True, same_character=True)
