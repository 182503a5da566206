"""Round 39 (issue 40): the steps a time budget gives with one renderer layout in training (DEEPRIG_THREADS threads,
default one), events after training off.

    DEEPRIG_THREADS=1 OMP_WAIT_POLICY=PASSIVE python speed.py LAYOUT RUN_DIR MINUTES [CHARACTER_FILE | stream] [SEED]

Run two at once ("stacked" and "sparse"): one JSON row each."""

import json
import os
import sys
import time

import deeprig_lite  # noqa: F401  (thread policy before torch)
from deeprig_lite import procedure, recipes, training

layout = sys.argv[1]
defaults = procedure.training_loss.__defaults__  # (regularizer, hints, generator, composite, layout)
procedure.training_loss.__defaults__ = (*defaults[:-1], layout)  # the training renderer's layout
data = sys.argv[4] if len(sys.argv) > 4 and sys.argv[4] != "stream" else None
events = dict(splits=0, recuts=0, motion=False) if data else dict(splits=0, recuts=0)
cfg = recipes.TrainConfig(data=data, size=64, m=15, epochs=1_000_000, max_minutes=float(sys.argv[3]), snapshot=False,
                          threads=int(os.environ.get("DEEPRIG_THREADS", "1")),
                          seed=int(sys.argv[5]) if len(sys.argv) > 5 else 0, events=events)
t = time.perf_counter()
r = training.train(cfg, sys.argv[2], quiet=True)
hist = [h for h in r["history"] if "train_loss" in h]
print(json.dumps({"layout": layout, "data": data or "stream", "seed": cfg.seed, "threads": cfg.threads, "steps": r["step"],
                  "seconds": round(time.perf_counter() - t, 1), "evaluations": len(hist), "part_miou": round(hist[-1]["part_miou"], 4),
                  "test_loss": hist[-1].get("test_loss")}), flush=True)
