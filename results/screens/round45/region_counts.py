"""Round 45, tried first: can the bind image alone say whether its colours name the parts? The number of its colour
regions (`refinement.colour_regions`, chromaticity joined within `step`) that cover 1 % of the character, on Dataset A's
characters of every paint (200 a paint, seed 500): quantiles (min, p10, median, p90, max).
    python region_counts.py"""
import os
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
import torch
from deeprig_lite import characters, refinement, config as runtime

runtime.setup_torch(2)
for paint in ("parts", "clothed", "patterned", "mono"):
    s = characters.generate(200, characters.CharacterConfig(paint=paint), seed=500)
    for step in (0.02, 0.04, 0.06):
        ids = refinement.colour_regions(s["bind"], step)
        counts = []
        for b in range(len(ids)):
            _, c = ids[b][ids[b] >= 0].unique(return_counts=True)
            counts.append(int((c >= 0.01 * c.sum()).sum()))
        q = torch.tensor(counts, dtype=torch.float).quantile(torch.tensor([0.0, 0.1, 0.5, 0.9, 1.0]))
        print(paint, step, [int(x) for x in q])
