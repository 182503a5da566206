"""Round 38 (issue 40): the steps a time budget gives the library of one checkout (DEEPRIG_THREADS threads, default one),
events after training off.

    DEEPRIG_THREADS=1 OMP_WAIT_POLICY=PASSIVE python speed.py CHECKOUT RUN_DIR MINUTES [CHARACTER_FILE | stream] [SEED]

Run two at once (an old checkout, e.g. a `git worktree` of the commit before, and the new one): one JSON row each."""

import json
import os
import sys
import time

sys.path.insert(0, sys.argv[1])  # that checkout's deeprig_lite
import deeprig_lite  # noqa: E402  (thread policy before torch)
from deeprig_lite import recipes, training  # noqa: E402

assert deeprig_lite.__file__.startswith(sys.argv[1]), deeprig_lite.__file__
data = sys.argv[4] if len(sys.argv) > 4 and sys.argv[4] != "stream" else None
events = dict(splits=0, recuts=0, motion=False) if data else dict(splits=0, recuts=0)
cfg = recipes.TrainConfig(data=data, size=64, m=15, epochs=1_000_000, max_minutes=float(sys.argv[3]), snapshot=False,
                          threads=int(os.environ.get("DEEPRIG_THREADS", "1")),
                          seed=int(sys.argv[5]) if len(sys.argv) > 5 else 0, events=events)
t = time.perf_counter()
r = training.train(cfg, sys.argv[2], quiet=True)
hist = [h for h in r["history"] if "train_loss" in h]
print(json.dumps({"code": sys.argv[1], "data": data or "stream", "seed": cfg.seed, "threads": cfg.threads, "steps": r["step"],
                  "seconds": round(time.perf_counter() - t, 1), "evaluations": len(hist), "part_miou": round(hist[-1]["part_miou"], 4)}),
      flush=True)
