"""Memory and time of `deeprig-lite weights --image` on large pictures (the reader of `deeprig_lite.images`).

    python benchmarks/bench_images.py [--sides 1000 4000] [--m 15]

A Dataset A character is drawn big (nearest-neighbour, ~80 % of the canvas's height) on a transparent square canvas of
each side, and `weights --image` runs on it in a fresh process: its peak resident memory (VmHWM) and wall time,
beside a process that only loads the run (what any command costs). The run is a 2-step streamed run at 64² with m
channels: its quality does not matter here, only the shapes. Ends with one JSON line.
"""

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import deeprig_lite  # noqa: F401  (thread policy before torch)
from PIL import Image

from deeprig_lite import characters, images, recipes, training

# the process's own peak (VmHWM: ru_maxrss would carry this parent's peak across fork and exec)
PEAK = "print('PEAK', next(ln.split()[1] for ln in open('/proc/self/status') if ln.startswith('VmHWM')))"
LOAD_ONLY = "import sys; from deeprig_lite import runs; runs.load_run(sys.argv[1]); " + PEAK
COMMAND = "import sys; from deeprig_lite import cli; code = cli.main(sys.argv[1:]); " + PEAK + "; sys.exit(code)"


def peak_mb(code: str, args: list) -> tuple:
    """`(peak resident MB, seconds)` of a fresh Python process running `code` with `args`."""
    t = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(out.stderr[-2000:])
    line = [ln for ln in out.stdout.splitlines() if ln.startswith("PEAK")][-1]
    return int(line.split()[1]) / 1024, time.perf_counter() - t


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sides", type=int, nargs="+", default=[1000, 4000])
    ap.add_argument("--m", type=int, default=15)
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="bench_images_"))
    run = tmp / "run"
    training.train(recipes.TrainConfig(max_steps=2, m=args.m, snapshot=False, test_samples=4, steps_per_epoch=2), run, quiet=True)
    rgba = images.straight_rgba(characters.generate(1, characters.CharacterConfig(size=64), seed=3)["bind"][0])  # (64, 64, 4)
    base, base_s = peak_mb(LOAD_ONLY, [str(run)])
    print(f"loading the run alone: peak {base:.0f} MB, {base_s:.1f} s")
    result = {"load_only_peak_mb": round(base)}
    for side in args.sides:
        up = Image.fromarray(rgba).resize((int(side * 1.1),) * 2, Image.NEAREST)  # the 64² frame's character is ~73 % of it
        canvas = Image.new("RGBA", (side, side), (0, 0, 0, 0))
        canvas.paste(up, (-side // 20, -side // 20))
        path = tmp / f"c{side}.png"
        canvas.save(path)
        mb, s = peak_mb(COMMAND, ["weights", "--run", str(run), "--image", str(path), "--out", str(tmp / f"w{side}.npz")])
        weights_mb = args.m * side * side * 4 / 2 ** 20
        print(f"{side}x{side}: weights --image peak {mb:.0f} MB ({mb - base:+.0f} MB over loading the run; the float32 weights "
              f"array it writes would be {weights_mb:.0f} MB), {s:.1f} s; file {(tmp / f'w{side}.npz').stat().st_size / 2 ** 20:.0f} MB")
        result[f"peak_mb_{side}"] = round(mb)
        result[f"seconds_{side}"] = round(s, 1)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
