# One-off measurement of round 36 (results/rig_quality.md, "Round 36"): the fragments' resolution cap from the
# ground truth alone, on eight fresh Dataset A characters. python fragment_cap.py (library at e53dc10).
"""The fragments' resolution cap from the ground truth alone: k-means cells of the character's pixels (by position, as
grouping.fragments cuts them), each given its majority true part; part mIoU at 64² and 128²."""
import json
import statistics as st
import deeprig_lite  # noqa
import torch
from deeprig_lite import characters, grouping, metrics, procedure
out = {}
for size, cells in ((64, (18, 12, 8, 4)), (128, (72, 36, 18))):
    for cell in cells:
        v = []
        for seed in range(8):
            s = characters.generate(1, characters.CharacterConfig(size=size, n=1, paint="parts"), seed=100 + seed)
            parts, inside = s["parts"][0], s["parts"][0] >= 0
            frag, _ = grouping.fragments(torch.zeros_like(parts), inside, 1, cell, generator=torch.Generator().manual_seed(seed))
            K = int(frag.max()) + 1
            votes = torch.zeros(K, 15).index_put_((frag[inside], parts[inside]), torch.ones(int(inside.sum())), accumulate=True)
            lab = torch.where(inside, votes.argmax(1)[frag.clamp_min(0)], torch.zeros_like(frag))[None]
            v.append(metrics.part_metrics(procedure.one_hot(lab, 15)[0], parts)["part_miou"])
        out[f"{size}px cell {cell}"] = round(st.mean(v), 4)
        print(size, cell, round(st.mean(v), 4), round(min(v), 3), flush=True)
print(json.dumps(out))
