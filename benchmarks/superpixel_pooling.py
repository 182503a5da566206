"""What superpixel pooling does to trained rigs (results/rig_quality.md, round 8): the same Network A
evaluated per pixel and with its logits averaged over the bind image's superpixels at several scales.

    python benchmarks/rig_quality.py --out runs/rq          # keep the benchmark's runs, then
    python benchmarks/superpixel_pooling.py runs/rq [more folders] [--scales 0 5 20 50]

Each folder is a `rig_quality.py --out` folder: its `streaming/` run is evaluated on the benchmark's
64 held-out characters (`--seed` as in that run), its `character/` run on the held-out poses of
`character.npz`. Nothing is retrained; prints part mIoU, grouped channels and (per character) the
held-out reconstruction MSE for each scale (0 = per pixel).
"""

import argparse
from pathlib import Path

import deeprig_lite  # noqa: F401  (thread policy before torch)
from rig_quality import character_figures, character_test_set, held_out_set, streaming_figures  # this folder's benchmark

from deeprig_lite import runs


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", type=Path)
    ap.add_argument("--scales", nargs="+", type=float, default=[0.0, 5.0, 20.0, 50.0])
    ap.add_argument("--held-out", type=int, default=64)
    args = ap.parse_args(argv)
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
