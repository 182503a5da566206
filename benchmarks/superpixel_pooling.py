"""What superpixel pooling does to trained rigs (results/rig_quality.md, round 8): the same Network A
evaluated per pixel and with its logits averaged over the bind image's superpixels at several scales.

    python benchmarks/rig_quality.py --out runs/rq          # keep the benchmark's runs, then
    python benchmarks/superpixel_pooling.py runs/rq [more folders] [--scales 0 5 20 50]

Each folder is a `rig_quality.py --out` folder: its `streaming/` run is evaluated on the benchmark's
64 held-out characters (`--seed` as in that run), its `character/` run on the held-out poses of
`character.npz`. Nothing is retrained; prints part mIoU, grouped channels and (per character) the
held-out reconstruction MSE for each scale (0 = per pixel).

    python benchmarks/superpixel_pooling.py --ceiling 6 [--paints parts clothed mono] [--scales 5]

The most that pooling lets any rig score (round 29): each superpixel of a character's bind image given wholly to the true
part that holds most of its pixels, the part mIoU of that labelling, per paint, on the per-character regime's characters
(seeds 7, 8, ...: `rig_quality.py`'s, the same characters in every paint).
"""

import argparse
from pathlib import Path

import deeprig_lite  # noqa: F401  (thread policy before torch)
from rig_quality import character_figures, character_test_set, held_out_set, streaming_figures  # this folder's benchmark

import numpy as np
import torch

from deeprig_lite import characters, metrics, networks, procedure, runs


def pooling_ceiling(bind: torch.Tensor, parts: torch.Tensor, scale: float) -> float:
    """Part mIoU of the best labelling superpixel pooling allows: each of `bind (1, C, S, S)`'s superpixels at `scale` given to
    the true part (`parts (1, S, S)`, -1 outside) that holds most of its pixels."""
    seg = networks.bind_segments(bind, scale)[0].reshape(-1)  # (S*S,)
    par = parts[0].reshape(-1)
    fg = par >= 0
    P = int(par.max()) + 1
    counts = torch.bincount(seg[fg] * P + par[fg], minlength=(int(seg.max()) + 1) * P).view(-1, P)  # (segments, P)
    best = torch.where(fg, counts.argmax(1)[seg], -1).view(parts.shape[1:])  # (S, S) each superpixel's majority part
    return metrics.part_metrics(procedure.one_hot(best.clamp_min(0)[None], P)[0], parts[0], P=P)["part_miou"]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="*", type=Path)
    ap.add_argument("--ceiling", type=int, default=0, help="the pooling's ceiling on this many per-character characters")
    ap.add_argument("--paints", nargs="+", default=["parts", "clothed", "mono"], choices=characters.PAINTS[:4])
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--scales", nargs="+", type=float, default=[0.0, 5.0, 20.0, 50.0])
    ap.add_argument("--held-out", type=int, default=64)
    args = ap.parse_args(argv)
    for paint in args.paints if args.ceiling else []:
        for scale in args.scales:
            if scale <= 0:
                continue
            got = [pooling_ceiling(d["bind"], d["parts"], scale) for d in
                   (characters.generate(1, characters.CharacterConfig(size=args.size, paint=paint), seed=7 + c, same_character=True)
                    for c in range(args.ceiling))]
            print(f"pooling ceiling, {paint}, scale {scale:g}: part mIoU {np.mean(got):.3f} (per character "
                  f"{' '.join(f'{x:.3f}' for x in got)})", flush=True)
    for folder in args.folders:
        if (folder / "streaming" / "config.json").exists():
            rig, cfg = runs.load_run(folder / "streaming")
            held = held_out_set(cfg.size, args.held_out, cfg.seed)
            for scale in args.scales:
                rig.net_a.config.segments = scale
                fig = streaming_figures(rig, held)
                print(f"{folder} streaming scale {scale:g}: part mIoU {fig['part_miou']:.3f}, grouped {fig['grouped']:.2f}")
        if (folder / "character" / "config.json").exists():
            rig, cfg = runs.load_run(folder / "character")
            test = character_test_set(folder / "character.npz", cfg.test_fraction, cfg.seed)
            for scale in args.scales:
                rig.net_a.config.segments = scale
                fig = character_figures(rig, test)
                print(f"{folder} character scale {scale:g}: part mIoU {fig['part_miou']:.3f}, grouped {fig['grouped']:.0f}, "
                      f"held-out MSE {fig['mse']:.5f}")


if __name__ == "__main__":
    main()
