"""Redraw time of the posing widget at 128² (target: <= 50 ms per redraw on 2 CPU cores).

    python benchmarks/bench_widget.py [--size 128] [--redraws 30]

A Dataset A character with its idealised weights; each redraw = a new random pose, exact LBS
without autograd, PNG encoding, the skeleton overlay. Ends with one JSON line.
"""

import argparse
import json

import deeprig_lite  # noqa: F401  (thread policy before torch)
import numpy as np
import torch

from deeprig_lite import characters, rigging, widgets


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--redraws", type=int, default=30)
    args = ap.parse_args(argv)
    d = characters.generate(1, characters.CharacterConfig(size=args.size), seed=3)
    rig = rigging.Rig(d["bind"][0], characters.idealised_weights(d["parts"])[0], characters.skeleton_of(d, 0))
    w = widgets.pose_widget({"idealised": rig})
    result = {"size": args.size, "threads": torch.get_num_threads()}
    for name in widgets.SKINNING:
        w.skinning.value = name
        w.redraw_ms.clear()
        for _ in range(args.redraws):
            w.random_pose()
        ms = float(np.median(w.redraw_ms))
        print(f"{name:10s}: median redraw {ms:6.1f} ms, 90th percentile {np.percentile(w.redraw_ms, 90):6.1f} ms")
        result[f"redraw_ms_{widgets.SKINNING[name]}"] = round(ms, 2)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
