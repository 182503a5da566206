"""The motion event's rounds and its judge against the true parts: on a per-character run's trained rig, the rig's own
labels, each round of `grouping.motion_clusters` (each from the last one's channels, as `grouping.after_training` runs
them) and the ground-truth parts, each scored by part mIoU and by two fits on the event's judging samples, each with the
labelling's transforms refitted (`procedure.refine_transforms`, `--steps`):

- render: the mean squared error of the rendered targets (Eq. 3.2 with the labels' hard weights; the judge before round 30);
- bind: `grouping.motion_fit`, each character pixel's residual under its own channel's transform, in the bind image
  (the event's judge).

    python benchmarks/motion_judge.py RUN_DIR [RUN_DIR ...] [--rounds 3] [--steps 20 60] [--first 0] [--out rows.jsonl]

A judge fit for the event ranks the true parts (with their true transforms) first and the labellings in their mIoU order.
RUN_DIR is a run on one character's Dataset A file (`benchmarks/rig_quality.py --out`): the ground truth is read from it;
its checkpoint's last training step (the rig before any event after training) is what the rounds start from.
"""

import argparse
import json
import time

import deeprig_lite  # noqa: F401  (thread policy before torch)
import torch

from deeprig_lite import dataset, grouping, metrics, procedure, runs, skinning, transforms


def render_fit(bind, labels, tinv, targets, m, steps, composite):
    """The rendered targets' mean squared error with the hard weights of `labels` and the transforms refitted."""
    w = procedure.one_hot(labels, m)
    t = procedure.refine_transforms(bind, w, tinv, targets, steps, composite=composite)
    with torch.no_grad():
        return float((skinning.render_eq32(bind, w, t, composite=composite) - targets).square().mean())


def event_samples(run_dir, first: int = 0) -> tuple:
    """A per-character run's trained rig (its last training step), its config, its file's arrays, and the samples its
    motion event reads from training batch `first` on (`grouping.SAMPLES` + `grouping.CHECK_SAMPLES`) as tensors and as
    an input stack `(N, n+1, C, S, S)`. The file must have ground-truth parts."""
    rig, cfg = runs.load_run(run_dir, trained=True)
    arrays = dataset.load(cfg.data)
    if "parts" not in arrays:
        raise SystemExit(f"{run_dir}: its file has no ground-truth parts (Dataset A's files have)")
    train_idx, _ = dataset.split_indices(len(arrays["bind"]), cfg.test_fraction, seed=cfg.seed)
    n_samples = grouping.SAMPLES + grouping.CHECK_SAMPLES
    idx = [train_idx[(first * cfg.batch_size + i) % len(train_idx)] for i in range(n_samples)]  # the event's samples
    s = dataset.to_tensors(arrays, idx)
    return rig, cfg, arrays, s, torch.cat([s["bind"][:, None], s["targets"]], 1)


def emit(row: dict, out: str | None) -> None:
    """Print `row` as a JSON line, and append it to the file `out` too where one is named."""
    print(json.dumps(row), flush=True)
    if out:
        with open(out, "a") as f:
            f.write(json.dumps(row) + "\n")


def judge_run(run_dir, steps: list, rounds: int = grouping.ROUNDS, first: int = 0) -> dict:
    rig, cfg, arrays, s, stack = event_samples(run_dir, first)
    bind, targets, true_tinv = stack[:1, 0], stack[:, 1:], transforms.invert(s["target_transforms"])
    parts = s["parts"][:1]  # (1, S, S), -1 background
    w, tinv = grouping.rig_start(rig.eval(), stack)  # (1, m, S, S), (N, n, m, 2, 3) as the event starts
    m, P = w.shape[1], true_tinv.shape[2]
    fit_on, check = slice(0, grouping.SAMPLES), slice(grouping.SAMPLES, None)
    labels = procedure.labels(w)
    labellings = {"rig": (labels, tinv, m, 0.0)}
    regrouped = grouping.regroupings(bind, labels, tinv, targets[fit_on], m, seed=first, composite=rig.composite)  # the event's
    for k in range(rounds):
        t0 = time.perf_counter()
        labels, t, _ = next(regrouped)
        labellings[f"round {k + 1}"] = (labels, t, m, time.perf_counter() - t0)
    labellings["true parts"] = (parts.clamp_min(0), true_tinv, P, 0.0)
    row = {"run": str(run_dir), "paint": arrays["meta"].get("params", {}).get("paint"), "first": first}
    for name, (lab, start, k, seconds) in labellings.items():
        r = {"part_miou": round(metrics.part_metrics(procedure.one_hot(lab, k)[0], parts[0])["part_miou"], 4)}
        for n in steps:
            r[f"render_{n}"] = round(render_fit(bind, lab, start[check], targets[check], k, n, rig.composite) * 1e3, 4)
            r[f"bind_{n}"] = round(grouping.motion_fit(bind, lab, start[check], targets[check], k, n, rig.composite) * 1e3, 4)
        row[name] = {**r, **({"seconds": round(seconds, 3)} if seconds else {})}  # ms: a tiny round takes < 0.05 s
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="run directories on one character's Dataset A file")
    ap.add_argument("--steps", type=int, nargs="+", default=[grouping.CHECK_STEPS], help="refinement steps of each fit")
    ap.add_argument("--rounds", type=int, default=grouping.ROUNDS, help="rounds of grouping.motion_clusters")
    ap.add_argument("--first", type=int, default=0, help="the training batch the event's samples start at")
    ap.add_argument("--out", help="append the JSON lines to this file too")
    args = ap.parse_args(argv)
    for run in args.runs:
        emit(judge_run(run, args.steps, args.rounds, args.first), args.out)


if __name__ == "__main__":
    main()
