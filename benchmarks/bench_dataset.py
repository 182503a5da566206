"""Benchmark the Dataset A generator: samples per second (bind + n=4 targets + ground truth).

    python benchmarks/bench_dataset.py [--samples 1024] [--sizes 64 128]

Ends with one JSON line holding `samples_per_s_64`, `samples_per_s_128`.
"""

import argparse
import json
import time

import deeprig_lite  # noqa: F401  (thread policy before torch)
import torch

from deeprig_lite import characters


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=1024)
    ap.add_argument("--sizes", type=int, nargs="+", default=[64, 128])
    ap.add_argument("--chunk", type=int, default=256)
    args = ap.parse_args(argv)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, n=4, chunk={args.chunk}")
    result = {"threads": torch.get_num_threads()}
    for S in args.sizes:
        cfg = characters.CharacterConfig(size=S, n=4)
        characters.generate(min(64, args.samples), cfg, chunk=args.chunk)  # warm-up
        best = 0.0
        for rep in range(3):
            t0 = time.perf_counter()
            characters.generate(args.samples, cfg, seed=rep, chunk=args.chunk)
            best = max(best, args.samples / (time.perf_counter() - t0))
        # what streaming training needs: one batch of 8 per step (~150 ms at 64² here)
        t0 = time.perf_counter()
        for k in range(10):
            characters.generate(8, cfg, seed=k)
        b8 = (time.perf_counter() - t0) / 10 * 1e3
        print(f"S={S:4d}: {best:8.0f} samples/s (best of 3, {args.samples} samples); one batch of 8: {b8:.1f} ms")
        result[f"samples_per_s_{S}"] = round(best, 1)
        result[f"batch8_ms_{S}"] = round(b8, 2)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
