"""Round 41 (issue 40): the per-character step on two cores as two processes of one thread (DDP, gloo), the global batch
kept at the recipe's 8 (4 per rank), against one process of two threads. Rank 0 prints one JSON row.

    python ddp.py --data FILE --out DIR --minutes M --threads 2                      # one process, two threads
    python -m torch.distributed.run --nproc_per_node=2 ddp.py --data FILE --out DIR --minutes M --threads 1 --batch 4
    python ddp.py --data FILE --out DIR --minutes M --processes 2                    # the library's own processes (8 = 4 + 4)

(The torchrun lines are the first screen's, before `batch_size` meant a step's samples over all ranks: there `--batch` is
per rank.)
"""

import argparse
import json
import time

import deeprig_lite  # noqa: F401  (thread policy before torch)

from deeprig_lite import recipes, training


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", help="a dataset file (per character); without it, the stream")
    ap.add_argument("--out", required=True)
    ap.add_argument("--minutes", type=float, default=2.0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=8, help="samples per rank per step")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--processes", type=int, default=1, help="TrainConfig.processes (the threads: each its share)")
    ap.add_argument("--motion", type=int, default=0, help="the motion event after training (0: off, to time the steps)")
    a = ap.parse_args()
    rank, world = training.dist_info()
    events = recipes.Events(motion=a.motion) if a.data else recipes.Events()
    cfg = recipes.TrainConfig(recipe="parts", data=a.data, m=15, epochs=1_000_000, max_minutes=a.minutes, seed=a.seed,
                              batch_size=a.batch, threads=None if a.processes > 1 else a.threads, snapshot=False, events=events,
                              processes=a.processes)
    t0 = time.perf_counter()
    r = training.train(cfg, a.out, quiet=True)
    wall = time.perf_counter() - t0
    if rank == 0:
        last = [h for h in r["history"] if "test_loss" in h or "part_miou" in h]
        h = last[-1] if last else {}
        world = max(world, a.processes)
        per_rank = a.batch // world if a.processes > 1 else a.batch
        print(json.dumps({"world": world, "threads": a.threads, "processes": a.processes, "batch_per_rank": per_rank,
                          "minutes": a.minutes, "steps": r["step"], "samples": r["step"] * per_rank * world, "wall": round(wall, 1),
                          "data": a.data, "seed": a.seed, **{k: h[k] for k in ("test_loss", "part_miou", "seconds") if k in h},
                          "kept": {k: v for k, v in r["history"][-1].items()
                                   if k in ("test_loss", "part_miou", "motion_kept", "motion_b_steps", "grouped_channels")}}),
              flush=True)

if __name__ == "__main__":
    main()
