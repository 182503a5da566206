"""Where a `parts` training step's time goes: the whole training loop profiled, then one step's operators.

    python benchmarks/profile_step.py [--steps 300] [--data FILE]

Part 1 runs `training.train` on the stream (or one character's file with `--data`) for `--steps` steps, the `parts`
recipe without its events after training, under torch.profiler, and prints the loop's time by the parts the trainer names
(`training.phase`): waiting for the next batch (made and superpixelled on the prefetch thread), forward (Network A,
Network B, the Eq. 3.2 renderer), backward, Adam, re-seeding (its split gains and trials), the moving average, the epoch
ends (evaluation, history, figures), checkpoints; then a few operators, and the prefetch thread's work timed alone.
Part 2 profiles steps at 64² (and the stream's 32² curriculum) with `torch.profiler`: forward and backward by
operator. Ends with one JSON line (ms per step by phase).
"""

import argparse
import json
import tempfile
import time

import deeprig_lite  # noqa: F401  (thread policy before torch)
import torch

import timing
from deeprig_lite import networks, recipes, training

# the names `training.train` and `procedure.procedure_a` give the parts of a step (torch.profiler.record_function)
LOOP = ("batch", "forward", "backward", "adam", "reseeding", "average", "epoch end", "checkpoint")
INSIDE = ("network A", "network B", "renderer")  # inside "forward" (and inside the evaluation and the re-seeding's gains)
OPS = ("aten::grid_sampler_2d_backward", "aten::grid_sampler_2d", "aten::convolution_backward", "aten::mkldnn_convolution",
       "aten::bmm", "aten::copy_", "aten::index_add_", "aten::index")


def loop_profile(cfg: recipes.TrainConfig) -> tuple:
    """torch.profiler of one `training.train` call: (seconds, steps, {name: ms a step}, the profiler's averages)."""
    with tempfile.TemporaryDirectory() as tmp, torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        t0 = time.perf_counter()
        result = training.train(cfg, tmp, quiet=True)
        total = time.perf_counter() - t0
    steps = result["step"]
    averages = {e.key: e for e in prof.key_averages()}
    per = {k: averages[k].cpu_time_total / 1e3 / steps if k in averages else 0.0 for k in (*LOOP, *INSIDE)}
    return total, steps, per, averages


def operator_profile(S: int, steps: int = 10, top: int = 14) -> None:
    """torch.profiler of `steps` steps of the `parts` rig at side S on a streamed batch: the top operators by self time."""
    step, _, _ = timing.parts_step(S, seed=3)
    for _ in range(3):
        step()
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        for _ in range(steps):
            step()
    print(f"\n## one step at {S}² (B=8, n=4, m=15), {steps} steps: operators by self CPU time")
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=top, max_name_column_width=40))


def batch_cost(cfg: recipes.TrainConfig, steps: int = 20) -> dict:
    """What the prefetch thread does per step, timed alone: a streamed batch at each side and its superpixels (ms)."""
    data = training.Batches(cfg)
    out = {}
    for side in sorted({cfg.small_size, cfg.size} - {0}):
        small = side if side != cfg.size else 0
        t0 = time.perf_counter()
        for k in range(steps):
            b = data.batch(k, small=small)
        t1 = time.perf_counter()
        for _ in range(steps):
            networks.bind_segments(b["bind"], cfg.a_segments)
        t2 = time.perf_counter()
        out[f"batch_ms_{side}"], out[f"superpixels_ms_{side}"] = 1e3 * (t1 - t0) / steps, 1e3 * (t2 - t1) / steps
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--data", default=None, help="one character's dataset file (the per-character regime) instead of the stream")
    ap.add_argument("--no-operators", action="store_true")
    args = ap.parse_args(argv)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}")
    cfg = recipes.TrainConfig(data=args.data, max_steps=args.steps, events=recipes.Events(splits=0, recuts=0, motion=0)).resolved()
    total, steps, per, averages = loop_profile(cfg)
    step_ms = 1e3 * total / steps
    print(f"\n## the training loop ({args.data or 'stream'}, {steps} steps, "
          f"{'32² for the first half, then 64²' if cfg.small_size else f'{cfg.size}²'}): {step_ms:.1f} ms a step")
    print("| part | ms a step | share |\n|---|---|---|")
    for k in LOOP:
        print(f"| {k} | {per[k]:.1f} | {per[k] / step_ms:.0%} |")
    print(f"| the rest (logging, the loop) | {step_ms - sum(per[k] for k in LOOP):.1f} | |")
    for k in INSIDE:
        print(f"| of which {k} (training, evaluation, gains) | {per[k]:.1f} | {per[k] / step_ms:.0%} |")
    for k in OPS:
        if k in averages:
            ms = averages[k].self_cpu_time_total / 1e3 / steps
            print(f"| operator {k} (all of it) | {ms:.1f} | {ms / step_ms:.0%} |")
    made = batch_cost(cfg) if not args.data else {}
    if made:
        print("the prefetch thread's work, timed alone (ms a batch): " + ", ".join(f"{k} {v:.1f}" for k, v in made.items()))
    if not args.no_operators:
        operator_profile(64)
        if cfg.small_size:
            operator_profile(32)
    print(json.dumps({"loop_ms_per_step": round(step_ms, 2), **{k: round(v, 2) for k, v in {**per, **made}.items()}}))


if __name__ == "__main__":
    main()
