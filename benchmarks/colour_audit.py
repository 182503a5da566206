"""Which of the `parts` recipe's colour-reading steps help on characters whose colours do not name their parts: a finished
run's rig judged with and without each, paired on the same held-out characters in several paints (evaluation only).

    python benchmarks/colour_audit.py RUN_DIR [RUN_DIR ...] [--paints parts clothed patterned mono] [--held-out 64]

For a streamed run (its `config.json` has no dataset file) the held-out characters are `rig_quality.held_out_set`'s; for a
run on one character's file, that file's held-out poses (its own paint). Variants of the rig the run keeps:
- `kept`: as it ships (the events after training, then the boundary band's re-cut);
- `no band`: without the band's re-cut (`refinement.band_recut`, which reads colour);
- `no events`: the moving average before the events after training (`refinement`: colour cuts and re-cuts), with the band;
- `no events, no band`;
- `no superpixels`: the kept rig with Network A's logits left per pixel (the superpixels are Felzenszwalb's colour graph;
  the network was trained pooled, so this reads what it learned before the pooling);
- `no motion`: where the run kept the motion event's rig (`grouping`, one character's file), the rig before it (the last
  step's, with the run's superpixels and band).
Prints a table of part mIoU per variant and paint, and one JSON line.
"""

import argparse
import copy
import importlib.util
import json
from pathlib import Path

import deeprig_lite  # noqa: F401  (thread policy before torch)
import torch

from deeprig_lite import dataset, metrics, runs


def _rig_quality():
    spec = importlib.util.spec_from_file_location("rig_quality", Path(__file__).with_name("rig_quality.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def variants(run_dir) -> dict:
    """The rigs to compare (`RigModel`s in eval mode), by name, and the run's config."""
    kept, cfg = runs.load_run(run_dir)
    ck = torch.load(Path(run_dir) / "checkpoints" / "last.pt", map_location="cpu", weights_only=False)
    out = {"kept": kept}
    no_band = copy.deepcopy(kept)
    no_band.band = 0
    out["no band"] = no_band
    if ck["kept"]["from"] == "events after training":
        before = copy.deepcopy(kept)
        before.load_state_dict({**ck["model"], **(ck["average"] or {})})
        out["no events"] = before
        plain = copy.deepcopy(before)
        plain.band = 0
        out["no events, no band"] = plain
    if ck["kept"]["from"] == "motion relabelling":
        out["no motion"] = runs.load_run(run_dir, trained=True)[0]
    if kept.net_a.config.segments > 0:
        flat = copy.deepcopy(no_band)
        flat.net_a.config.segments = 0.0
        out["no superpixels"] = flat
    return {k: v.eval() for k, v in out.items()}, cfg


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="run directories (deeprig-lite train / benchmarks/rig_quality.py --out)")
    ap.add_argument("--paints", nargs="+", default=["parts", "clothed", "patterned", "mono"])
    ap.add_argument("--held-out", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0, help="the streamed runs' held-out seed (rig_quality's --seed)")
    args = ap.parse_args(argv)
    rq = _rig_quality()
    table = {}
    for run in args.runs:
        rigs, cfg = variants(run)
        if cfg.data:  # one character's file: its held-out poses, in its own paint
            arrays = dataset.load(cfg.data)
            _, test_idx = dataset.split_indices(len(arrays["bind"]), cfg.test_fraction, seed=cfg.seed)
            sets = {arrays["meta"]["params"].get("paint", "parts"): dataset.to_tensors(arrays, test_idx)}
        else:
            sets = {p: rq.held_out_set(cfg.size, args.held_out, args.seed, p) for p in args.paints}
        for paint, held in sets.items():
            for name, rig in rigs.items():
                w = metrics.learned_weights(rig, held["bind"])
                one = {k: v for k, v in held.items() if k != "state"}
                if cfg.data:  # one character: its weights are judged once
                    w, one = w[:1], {k: (v[:1] if torch.is_tensor(v) and v.ndim > 1 else v) for k, v in one.items()}
                miou = metrics.evaluate_weights(w, one, poses=0)["part_miou"]
                table.setdefault(str(run), {}).setdefault(paint, {})[name] = round(miou, 4)
        for paint, row in table[str(run)].items():
            print(f"{run} ({paint}): " + ", ".join(f"{k} {v:.3f}" for k, v in row.items()), flush=True)
    print(json.dumps(table))


if __name__ == "__main__":
    main()
