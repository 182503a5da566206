"""The motion event's last stage alone, round by round, on per-character runs' trained rigs: the rig's own labels, then
`grouping.motion_clusters` `--rounds` times, each round from the last one's channels (as `grouping._cluster_stage` runs
it), each scored by part mIoU against the file's ground truth and by the event's judge (`grouping.motion_fit`, on 16
other samples).

    python benchmarks/motion_clusters.py RUN_DIR [RUN_DIR ...] [--rounds 3] [--out rows.jsonl]

RUN_DIR is a run on one character's Dataset A file (`benchmarks/rig_quality.py --out`); its checkpoint's last training
step (the rig before any event after training) is what the rounds start from. The rounds fit on the first 16 of its
training samples and are judged on samples 32-47 (the event's layout: `grouping.CLUSTER_SAMPLES`, `grouping.SAMPLES`).
"""

import argparse
import functools
import importlib.util
import time
from pathlib import Path

import deeprig_lite  # noqa: F401  (thread policy before torch)
import torch

from deeprig_lite import grouping, metrics, procedure


@functools.lru_cache(maxsize=1)
def _motion_judge():
    """benchmarks/motion_judge.py, loaded once: the event's samples of a run and the JSON lines."""
    spec = importlib.util.spec_from_file_location("motion_judge", Path(__file__).with_name("motion_judge.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def rounds_on(run_dir, rounds: int) -> dict:
    rig, cfg, arrays, s, stack = _motion_judge().event_samples(run_dir)  # stack (N, n+1, C, S, S): the event's samples
    bind, parts = stack[:1, 0], s["parts"][0]
    w, tinv = grouping.rig_start(rig.eval(), stack)  # (1, m, S, S), (N, n, m, 2, 3)
    m = w.shape[1]
    fit_on, check = slice(0, grouping.CLUSTER_SAMPLES), slice(grouping.SAMPLES, None)
    labels = procedure.labels(w)

    def scored(lab, t):
        fit = grouping.motion_fit(bind, lab, t[check], stack[check, 1:], m, composite=rig.composite)
        return {"part_miou": round(metrics.part_metrics(procedure.one_hot(lab, m)[0], parts)["part_miou"], 4), "fit": round(fit * 1e3, 4)}

    row = {"run": str(run_dir), "paint": arrays["meta"].get("params", {}).get("paint"), "rig": scored(labels, tinv)}
    t = tinv
    for k in range(rounds):
        t0 = time.perf_counter()
        labels, moved = grouping.motion_clusters(bind, labels, t[fit_on], stack[fit_on, 1:], m, composite=rig.composite,
                                                 generator=torch.Generator().manual_seed(k))
        t = t[:, :, moved]
        row[f"round {k + 1}"] = {**scored(labels, t), "seconds": round(time.perf_counter() - t0, 1)}
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="run directories on one character's Dataset A file")
    ap.add_argument("--rounds", type=int, default=grouping.CLUSTER_ROUNDS, help="rounds of motion_clusters")
    ap.add_argument("--out", help="append the JSON lines to this file too")
    args = ap.parse_args(argv)
    emit = _motion_judge().emit
    for run in args.runs:
        emit(rounds_on(run, args.rounds), args.out)


if __name__ == "__main__":
    main()
