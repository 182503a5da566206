"""Replay of the shipped `parts` recipe: fixed-step runs whose weights must not change when the code is
restructured (issue: one module, one job).

    git stash; python benchmarks/replay.py --save /tmp/before.npz; git stash pop   # the reference, on the code before a change
    python benchmarks/replay.py --compare /tmp/before.npz    # after it: print the largest differences (exit 1 if any)

A change meant to keep the recipe's behaviour bit for bit (a restructure) must pass the comparison against a reference
recorded on the commit before it, on the same machine. The restructure into recipes / model / reseeding / refinement / runs
did (results/rig_quality.md, round 24; the log of its reference, recorded on ba7c9b3, is in git history at
results/replay/ba7c9b3.json up to commit 04a6fc6). Changes since then changed the bits on purpose (the motion event; the
faster step of 62c9150 rounds differently), so no reference is kept in the repository: one lasts only until the next
change of the recipe's arithmetic.
A new reference's weights replay bit for bit (checked on 04a6fc6: `--save` then `--compare`, "bit-identical").

Two runs, fixed seeds, a step budget (so a run is bit-reproducible): the stream of Dataset A characters at 64²
for 200 steps (re-seeding events at steps 50, 100 and 150, split trials from step 100, the moving average from
step 160, then the events after training) and one character's file (96 samples) for 150 steps (re-seeding until
half the run). Recorded per run: the kept rig's parameters and its attachment weights of 16 held-out
characters (with the boundary band's re-cut), and the events' log.
"""

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import deeprig_lite  # noqa: F401  (thread policy before torch)
import numpy as np

from deeprig_lite import characters, metrics, recipes, runs, training


TIMES = ("seconds", "split_seconds", "events_seconds", "motion_seconds")  # wall times: not compared
RETIRED = ("param/net_a.active",)  # recorded before the restructure: a buffer Network A no longer has (all true)


def replay(work: Path) -> tuple:
    """Train both runs in `work`; returns {name: {key: array}} and the events' logs."""
    out, logs = {}, {}
    held = characters.generate(16, characters.CharacterConfig(size=64), seed=777)
    data = work / "character.npz"
    characters.make_dataset_a(data, 96, characters.CharacterConfig(size=64), seed=7, force=True, quiet=True, same_character=True)
    cfgs = {"stream": recipes.TrainConfig(recipe="parts", size=64, m=15, max_steps=200, seed=0, snapshot=False),
            "file": recipes.TrainConfig(recipe="parts", data=str(data), m=15, max_steps=150, seed=0, snapshot=False)}
    for name, cfg in cfgs.items():
        t0 = time.perf_counter()
        r = training.train(cfg, work / name, quiet=True)
        rig, _ = runs.load_run(work / name)
        arrays = {f"param/{k}": v.detach().cpu().numpy() for k, v in rig.state_dict().items()}
        arrays["weights"] = metrics.learned_weights(rig, held["bind"]).numpy()
        out[name] = arrays
        logs[name] = [{k: v for k, v in h.items() if k not in TIMES} for h in r["history"]]
        steps = [json.loads(line) for line in (work / name / "steps.jsonl").read_text().splitlines()]
        events = {k: [(s["step"], s[k]) for s in steps if k in s] for k in ("reseeded", "split_trial")}
        print(f"{name}: {r['step']} steps in {time.perf_counter() - t0:.0f} s; re-seeded {events['reseeded']}; trials "
              f"{[(s, t['kept']) for s, t in events['split_trial']]}; last record "
              f"{ {k: logs[name][-1].get(k) for k in ('part_miou', 'test_loss', 'final_splits', 'final_recuts')} }", flush=True)
    return out, logs


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--save", help="write the replay's arrays to this .npz (and its log beside it, .json)")
    ap.add_argument("--compare", help="compare with a saved replay")
    args = ap.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="replay_"))
    try:
        out, logs = replay(work)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    flat = {f"{name}/{k}": v for name, arrays in out.items() for k, v in arrays.items()}
    if args.save:
        np.savez_compressed(args.save, **flat)
        Path(args.save).with_suffix(".json").write_text(json.dumps(logs, indent=1, default=str))
        print(f"saved {len(flat)} arrays to {args.save}")
    if args.compare:
        ref = np.load(args.compare)
        ref_files = [k for k in ref.files if not k.endswith(RETIRED)]
        missing = sorted(set(ref_files) ^ set(flat))
        if missing:
            print(f"arrays in one replay only: {missing}")
        worst = {}
        for k in sorted(set(ref_files) & set(flat)):
            a, b = ref[k], flat[k]
            worst[k] = float(np.abs(a.astype(np.float64) - b.astype(np.float64)).max()) if a.shape == b.shape else float("inf")
        for name in out:
            params = max(v for k, v in worst.items() if k.startswith(f"{name}/param/"))
            print(f"{name}: largest parameter difference {params:.3g}, largest weight difference {worst[f'{name}/weights']:.3g}")
        same = not missing and all(v == 0 for v in worst.values())
        print("bit-identical" if same else "DIFFERENT")
        ref_log = Path(args.compare).with_suffix(".json")
        if ref_log.exists():
            old = [[{k: v for k, v in h.items() if k not in TIMES} for h in hs] for hs in json.loads(ref_log.read_text()).values()]
            new = list(json.loads(json.dumps(logs, default=str)).values())
            print("history records: " + ("the same" if old == new else f"DIFFERENT:\n{old}\n{new}"))
        return 0 if same else 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
