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
import torch

from deeprig_lite import characters, dataset, metrics, procedure, training


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", type=Path)
    ap.add_argument("--scales", nargs="+", type=float, default=[0.0, 5.0, 20.0, 50.0])
    ap.add_argument("--held-out", type=int, default=64)
    args = ap.parse_args(argv)
    for folder in args.folders:
        if (folder / "streaming" / "config.json").exists():
            rig, cfg = training.load_run(folder / "streaming")
            held = characters.generate(args.held_out, characters.CharacterConfig(size=cfg.size), seed=424_242 + cfg.seed)
            for scale in args.scales:
                rig.net_a.config.segments = scale
                ev = metrics.evaluate_weights(metrics.learned_weights(rig, held["bind"]), held, poses=0)
                print(f"{folder} streaming scale {scale:g}: part mIoU {ev['part_miou']:.3f}, grouped {ev['grouped_channels']:.2f}")
        if (folder / "character" / "config.json").exists():
            rig, cfg = training.load_run(folder / "character")
            arrays = dataset.load(folder / "character.npz")
            _, test_idx = dataset.split_indices(len(arrays["bind"]), cfg.test_fraction, seed=cfg.seed)
            test = dataset.to_tensors(arrays, test_idx)
            stack = torch.cat([test["bind"][:, None], test["targets"]], 1)
            first = {k: (v[:1] if torch.is_tensor(v) and v.ndim > 1 else v) for k, v in test.items()}
            for scale in args.scales:
                rig.net_a.config.segments = scale
                with torch.no_grad():
                    out = rig.procedure(stack)
                ev = metrics.evaluate_weights(out.weights[:1], first, poses=0)
                mse = float(procedure.l2(out.output, test["targets"]))
                print(f"{folder} character scale {scale:g}: part mIoU {ev['part_miou']:.3f}, grouped {ev['grouped_channels']:.0f}, "
                      f"held-out MSE {mse:.5f}")


if __name__ == "__main__":
    main()
