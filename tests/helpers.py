"""What several test modules share: a tiny training configuration, a run's per-step log, a character as a picture file holds it."""

import importlib.util
import json
import sys
from pathlib import Path

from deeprig_lite.images import straight_rgba  # noqa: F401  (the tests' pictures of characters)

ROOT = Path(__file__).resolve().parent.parent
# the events after training and the band's re-cut off unless a test turns them on: they change the rig after the run,
# which the tests of training would count
SMALL = dict(size=16, n=2, m=4, batch_size=4, steps_per_epoch=4, test_samples=4, snapshot=False, checkpoint_every=3,
             events=dict(splits=0, recuts=0), a_band=0, a_vote=False)


def losses(run) -> list:
    """The records of a run's `steps.jsonl`."""
    return [json.loads(line) for line in (Path(run) / "steps.jsonl").read_text().splitlines()]



def benchmark(name: str):
    """The script `benchmarks/NAME.py` as a module (with benchmarks/ on the path while it loads, for its own imports)."""
    folder = str(ROOT / "benchmarks")
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.path.insert(0, folder)
    try:
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(folder)
    return module
