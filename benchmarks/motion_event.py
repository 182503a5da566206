"""The motion event after a per-character run, on the run's own trained rig: the rig before and after the event
(`grouping.after_training`, the channels regrouped from fragments by their motions).

    python benchmarks/motion_event.py RUN_DIR [RUN_DIR ...] [--figure weights.png] [--out rows.jsonl] [--first 0 40 80]

RUN_DIR is a run on one character's dataset file (`deeprig-lite train --data`, `benchmarks/rig_quality.py --out`). Its
checkpoint's last training step (the rig before any event) gets the event once per draw. The rig before and after is
judged by the held-out reconstruction MSE of the run's test split (Network B through Eq. 3.2's renderer) and, where the
file has ground-truth parts (Dataset A), by `benchmarks/rig_quality.py`'s figures: held-out part mIoU, grouped channels,
the MSE over the true-parts ceiling, and the rig PSNR gap to idealised weights on 320 novel poses. Real footage (Dataset B)
has no ground truth: its MSE and the weights figure (`--figure`: the bind image and the labels before and after) are
what can be compared. One JSON line per run and draw: `--first` K starts the event's samples at training batch K (a draw
of the event's own noise).
"""

import argparse
import copy
import importlib.util
import time
from pathlib import Path

import deeprig_lite  # noqa: F401  (thread policy before torch)
import torch

from deeprig_lite import dataset, grouping, procedure, runs, viz


def _benchmark(name: str):
    """benchmarks/NAME.py as a module."""
    spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name(f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def trained_rig(run_dir):
    """The rig of a run's last training step (before any event after training), its config and the dataset arrays."""
    if not runs.read_config(run_dir).data:
        raise SystemExit(f"{run_dir}: the motion event is for runs on one character's file; this run streamed Dataset A")
    rig, cfg = runs.load_run(run_dir, trained=True)
    return rig, cfg, dataset.load(cfg.data)


def event(rig, cfg, arrays, first: int = 0) -> tuple:
    """A copy of `rig` after the motion event on the run's training samples in order from batch `first` (batches of the
    run's size); returns the rig and the event's log."""
    train_idx, _ = dataset.split_indices(len(arrays["bind"]), cfg.test_fraction, seed=cfg.seed)

    def batch_stack(k):
        s = dataset.to_tensors(arrays, [train_idx[(k * cfg.batch_size + i) % len(train_idx)] for i in range(cfg.batch_size)])
        return torch.cat([s["bind"][:, None], s["targets"]], 1)

    rig = copy.deepcopy(rig)
    out = grouping.after_training(rig, batch_stack, first)
    return rig.eval(), out


def figures(rig, cfg, arrays, rq) -> dict:
    """Held-out MSE, and with ground truth the benchmark's per-character figures."""
    test = rq.character_test_set(cfg.data, cfg.test_fraction, cfg.seed)
    stack = torch.cat([test["bind"][:, None], test["targets"]], 1)
    with torch.no_grad():
        out = {"mse": round(float(procedure.l2(rig.procedure(stack).output, test["targets"])), 7)}
    if "parts" in test:
        f = rq.character_figures(rig, test)
        meta = arrays["meta"]
        g = rq.character_rig_figures(rig, cfg.size, meta["seed"], 320, meta["params"].get("paint", "parts"))
        out.update({"part_miou": round(f["part_miou"], 4), "grouped": f["grouped"], "mse_ratio": round(f["mse"] / f["ceiling_mse"], 3),
                    "rig_psnr_gap": round(g["ideal_psnr"] - g["rig_psnr"], 3)})
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="run directories on one character's file")
    ap.add_argument("--figure", help="write the bind image and the labels before and after here (one row per draw)")
    ap.add_argument("--out", help="append the JSON lines to this file too")
    ap.add_argument("--first", type=int, nargs="+", default=[0], help="training batches the event's samples start at (draws)")
    args = ap.parse_args(argv)
    rq, emit = _benchmark("rig_quality"), _benchmark("motion_judge").emit
    panels, titles = [], []
    for run in args.runs:
        rig, cfg, arrays = trained_rig(run)
        trained = figures(rig, cfg, arrays, rq)
        bind = dataset.to_tensors(arrays, [0])["bind"]
        with torch.no_grad():
            trained_weights = rig.attachment_weights(bind)
        for first in args.first:
            row = {"run": str(run), "paint": arrays["meta"].get("params", {}).get("paint"), "first": first, "trained": trained}
            t0 = time.perf_counter()
            moved, log = event(rig, cfg, arrays, first=first)
            row["event"] = {**figures(moved, cfg, arrays, rq), "kept": log["motion_kept"], "rounds": log["motion_rounds"],
                            "changed": log["motion_changed"], "seconds": round(time.perf_counter() - t0, 1)}
            with torch.no_grad():
                weights = {"trained": trained_weights, "event": moved.attachment_weights(bind)}
            emit(row, args.out)
            panels += [viz.to_display(bind[0])] + [viz.colorize_weights(procedure.hard_weights(w)[0], bind[0, 3]) for w in weights.values()]
            titles += [f"{Path(run).name} ({first})"] + [f"{k}: MSE {row[k]['mse'] * 1e3:.2f}e-3" for k in weights]
    if args.figure:
        fig, _ = viz.image_grid(panels, titles, ncols=3, size=2.4)
        fig.savefig(args.figure, dpi=100, bbox_inches="tight")
        print(f"wrote {args.figure}")


if __name__ == "__main__":
    main()
