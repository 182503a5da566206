"""What several test modules share: a tiny training configuration, a run's per-step log, a character as a picture file holds it."""

import json
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
# the events after training and the band's re-cut off unless a test turns them on: they change the rig after the run,
# which the tests of training would count
SMALL = dict(size=16, n=2, m=4, batch_size=4, steps_per_epoch=4, test_samples=4, snapshot=False, checkpoint_every=3,
             events=dict(splits=0, recuts=0), a_band=0)


def losses(run) -> list:
    """The records of a run's `steps.jsonl`."""
    return [json.loads(line) for line in (Path(run) / "steps.jsonl").read_text().splitlines()]


def straight_rgba(bind) -> np.ndarray:
    """A premultiplied `(4, S, S)` tensor -> straight RGBA uint8 `(S, S, 4)`, as a picture file holds it."""
    import torch

    a = bind[3:].clamp(min=1e-6)
    rgb = torch.where(bind[3:] > 0, bind[:3] / a, torch.zeros_like(bind[:3]))
    return (torch.cat([rgb, bind[3:]]).clamp(0, 1).permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
