"""Rig quality: how well the learned weights isolate body parts, in both regimes, on paints that name the parts and ones
that do not (`characters.PAINTS`).

    python benchmarks/rig_quality.py [--recipe NAME] [--minutes 10]      # full size (default): 1 + 4 x 3 runs of 10 minutes
    python benchmarks/rig_quality.py --set composite=normalized          # a recipe with TrainConfig fields changed
    python benchmarks/rig_quality.py --characters 2 --character-paints parts clothed --minutes 3   # a cheaper screen
    DEEPRIG_SMOKE=1 python benchmarks/rig_quality.py                      # a quick check of the code path

1. Streaming Dataset A at 64², m = 15, trained for `--minutes` on characters in `--train-paint` (default: the parts paint),
   judged on 64 held-out characters (never seen in training) in each paint of `--paints`: the same characters and poses,
   repainted, so the paints' figures are paired. Part mIoU, grouped channels per character, largest-channel share.
2. Per character: `--characters` Dataset A characters (seeds seed + 7, + 8, ...), 300 samples of each (10 % held out), each
   painted in each of `--character-paints` and trained for `--minutes`: part mIoU of its weights, and the reconstruction MSE
   of its held-out poses against the true-parts ceiling (idealised weights and ground-truth transforms through the same
   renderer as the rig), and what motion alone labels with the true transforms (`motion_ceiling`: the reference for part
   mIoU, `*_motion_ceiling_part_miou`). The mean over the characters, and the worst. Each trains as `deeprig-lite train
   --data` does: on two processes of one thread where the machine has two cores or more (`training.auto_processes`;
   `--set processes=1` for one, `*_processes` says which). With `--character-start RUN` (or `stream`: this benchmark's
   streaming run) each character starts from that run's rig, as `train --data --start RUN` does, and
   `*_start_part_miou` is what that rig alone gives the character, never trained on it.
In both, the rig PSNR on novel poses (`metrics.rig_error`): the learned weights (soft, and as a cut-out rig of their labels)
and the idealised weights, each by exact LBS against the ground-truth render; `*_rig_psnr_gap` is idealised minus learned.
Ends with one JSON line: `streaming_part_miou`, `clothed_streaming_part_miou`, `mono_streaming_part_miou`, ...,
`character_part_miou` (mean), `character_part_miou_worst`, `clothed_character_part_miou`, `mono_character_part_miou`,
`character_mse`, `seconds` (and more); a paint's keys are prefixed with its name, the parts paint's are not. With `--mocap`,
`mocap_character_*`: the same characters in the parts paint, their 300 samples posed by motion capture (`characters.POSES`:
the held-out MSE is then on real motion; the rig PSNR's novel poses stay the α sampler's).
"""

import argparse
import json
import shutil
import tempfile
import time
from dataclasses import fields
from pathlib import Path

import deeprig_lite  # noqa: F401  (thread policy before torch)
import torch

from deeprig_lite import characters, dataset, grouping, metrics, procedure, recipes, runs, skinning, training, transforms
from deeprig_lite.config import SMOKE


def parse_overrides(items: list) -> dict:
    """`["composite=normalized", "reseed.every=0"]` -> TrainConfig keyword arguments (values read as
    JSON where they parse, else as strings; `GROUP.FIELD` for the fields of `reseed` and `events`); an
    unknown field is a clear error."""
    groups = {"reseed": recipes.Reseeding, "events": recipes.Events}
    names = {f.name for f in fields(recipes.TrainConfig)} - set(groups)
    names |= {f"{g}.{f.name}" for g, cls in groups.items() for f in fields(cls)}
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in names:
            raise SystemExit(f"--set takes FIELD=VALUE with a TrainConfig field (or reseed.FIELD, events.FIELD), got {item!r}")
        try:
            value = json.loads(value)
        except json.JSONDecodeError:
            pass
        group, _, name = key.rpartition(".")
        if group:
            out.setdefault(group, {})[name] = value
        else:
            out[key] = value
    return out


RIG_KEYS = ("rig_psnr", "rig_psnr_hard", "ideal_psnr")


def held_out_set(size: int, n: int, seed: int, paint: str = "parts") -> dict:
    """The streaming regime's held-out characters: a seed the training stream never uses (with `state`, to render new poses);
    every paint gives the same characters in the same poses."""
    return characters.generate(n, characters.CharacterConfig(size=size, paint=paint), seed=424_242 + seed, return_state=True)


def streaming_figures(rig, held: dict, poses: int = 10) -> dict:
    """Part mIoU, grouped channels, split parts and the largest channel's share of a rig on held-out characters,
    and its rig PSNR on `poses` novel poses of each."""
    held = dict(held)
    state = held.pop("state")
    w = metrics.learned_weights(rig, held["bind"])
    ev = metrics.evaluate_weights(w, held, poses=poses, state=state)
    return {"part_miou": ev["part_miou"], "grouped": ev["grouped_channels"], "split": ev["split_parts"],
            "largest_share": metrics.collapse_metrics(w, held["bind"][:, 3])["collapse"], **{k: ev[k] for k in RIG_KEYS if k in ev}}


def character_test_set(data, test_fraction: float, seed: int) -> dict:
    """The per-character regime's held-out poses: the test split of its dataset file, as training makes it."""
    arrays = dataset.load(data)
    _, test_idx = dataset.split_indices(len(arrays["bind"]), test_fraction, seed=seed)
    return dataset.to_tensors(arrays, test_idx)


def character_figures(rig, test: dict) -> dict:
    """Part mIoU and grouped channels of the character's weights, the held-out reconstruction MSE and its
    true-parts ceiling (idealised weights, ground-truth transforms, through the same renderer as the rig)."""
    stack = torch.cat([test["bind"][:, None], test["targets"]], 1)
    with torch.no_grad():
        out = rig.procedure(stack)
    ideal = characters.idealised_weights(test["parts"])
    ceiling = procedure.l2(skinning.render_eq32(test["bind"], ideal, transforms.invert(test["target_transforms"]),
                                                composite=rig.composite), test["targets"])
    ev = metrics.evaluate_weights(out.weights[:1], {k: (v[:1] if torch.is_tensor(v) and v.ndim > 1 else v) for k, v in test.items()},
                                  poses=0)
    return {"part_miou": ev["part_miou"], "grouped": ev["grouped_channels"], "mse": float(procedure.l2(out.output, test["targets"])),
            "ceiling_mse": float(ceiling)}


def motion_ceiling(data, test_fraction: float, seed: int, chunk: int = 16) -> tuple:
    """What motion alone can label on a character, given its true transforms: each bind pixel goes to the part whose true
    motion carries it to its own colour in the training poses (the mean over poses of `grouping.residuals`, the bind-image
    judge's data term; no smoothing: a 3x3 or 5x5 mean of it lowered the figure on six characters, round 38). A rig's
    transforms are learned and worse, so its motion cannot label better than this; the per-character regime's reference
    for part mIoU, as the idealised weights are for the MSE. -> (labels `(S, S)`, part mIoU)."""
    arrays = dataset.load(data)
    train_idx, _ = dataset.split_indices(len(arrays["bind"]), test_fraction, seed=seed)
    t = dataset.to_tensors(arrays, train_idx)
    bind, targets, tinv = t["bind"][:1], t["targets"], transforms.invert(t["target_transforms"])  # one character in every sample
    with torch.no_grad():
        cost = sum(grouping.residuals(bind, targets[i:i + chunk], tinv[i:i + chunk]).sum((0, 1))
                   for i in range(0, len(targets), chunk))  # (P, S, S)
    labels = cost.argmin(0)
    hard = torch.nn.functional.one_hot(labels, cost.shape[0]).permute(2, 0, 1).float()  # (P, S, S)
    return labels, metrics.part_metrics(hard, t["parts"][0], P=len(t["parents"]))["part_miou"]


def character_rig_figures(rig, size: int, seed: int, poses: int, paint: str = "parts") -> dict:
    """Rig PSNR of the per-character regime's weights on `poses` novel poses of its character, drawn afresh
    (`generate` draws the character first, so one sample of the dataset's seed is the same character)."""
    one = characters.generate(1, characters.CharacterConfig(size=size, paint=paint), seed=seed, return_state=True, same_character=True)
    state = one.pop("state")
    w = metrics.learned_weights(rig, one["bind"])
    ev = metrics.evaluate_weights(w, one, poses=poses, state=state)
    return {k: ev[k] for k in ("part_miou", *RIG_KEYS)}


def prefix(paint: str) -> str:
    """A paint's prefix of the JSON keys: none for the parts paint (the keys of earlier rounds), `clothed_` for clothed, ..."""
    return "" if paint == "parts" else f"{paint}_"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recipe", default=recipes.DEFAULT_RECIPE, choices=sorted(recipes.RECIPES))
    ap.add_argument("--minutes", type=float, default=0.2 if SMOKE else 10.0, help="budget of each run")
    ap.add_argument("--size", type=int, default=32 if SMOKE else 64)
    ap.add_argument("--held-out", type=int, default=8 if SMOKE else 64)
    ap.add_argument("--samples", type=int, default=40 if SMOKE else 300, help="per-character regime: samples")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--poses", type=int, default=2 if SMOKE else 10,
                    help="novel poses per held-out character for the rig PSNR (per character: 32 times as many)")
    ap.add_argument("--out", help="keep the runs here (default: a temporary folder)")
    ap.add_argument("--regimes", nargs="+", default=["streaming", "character"], choices=["streaming", "character"])
    ap.add_argument("--train-paint", default="parts", choices=characters.PAINTS, help="the stream's paint in training")
    ap.add_argument("--paints", nargs="+", default=["parts", "clothed", "mono"], choices=characters.PAINTS[:4],
                    help="the streaming regime's held-out characters in these paints")
    ap.add_argument("--train-poses", default="alpha", choices=characters.POSES, help="the stream's target poses in training")
    ap.add_argument("--mocap", action="store_true",
                    help="per-character regime: also the characters in the parts paint posed by motion capture (`mocap_character_*`; "
                         "needs pybullet)")
    ap.add_argument("--characters", type=int, default=1 if SMOKE else 4, help="per-character regime: how many characters")
    ap.add_argument("--character-paints", nargs="+", default=["parts"] if SMOKE else ["parts", "clothed", "mono"],
                    choices=characters.PAINTS[:4], help="per-character regime: each character trained in each of these paints")
    ap.add_argument("--character-start", metavar="RUN|stream|none",
                    help="per-character regime: start each character from this run's rig (TrainConfig.start, `train --start`; "
                         "`stream`: this benchmark's streaming run; default `none`: from scratch, as `train --data` does)")
    ap.add_argument("--set", nargs="+", default=[], metavar="FIELD=VALUE",
                    help="override TrainConfig fields (JSON values: reseed.every=0 composite=normalized)")
    args = ap.parse_args(argv)
    overrides = parse_overrides(args.set)
    if "start" in overrides:
        raise SystemExit("the per-character regime's start rig is --character-start RUN, not --set start=")
    work = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="rig_quality_"))
    t_all = time.perf_counter()
    res = {"recipe": args.recipe, **({"set": overrides} if overrides else {}), "size": args.size, "minutes": args.minutes,
           "threads": overrides.get("threads") or torch.get_num_threads()}  # the threads the runs train with
    S = args.size

    if "streaming" in args.regimes:
        run = work / "streaming"
        shutil.rmtree(run, ignore_errors=True)
        cfg = recipes.TrainConfig(recipe=args.recipe, size=S, m=15, epochs=1_000_000, max_minutes=args.minutes, seed=args.seed,
                                  snapshot=False, paint=args.train_paint, poses=args.train_poses, **overrides)
        t0 = time.perf_counter()
        r = training.train(cfg, run, quiet=True)
        t_train = time.perf_counter() - t0
        res.update(streaming_train_paint=args.train_paint, streaming_train_poses=args.train_poses, streaming_steps=r["step"],
                   streaming_seconds=round(t_train, 1))
        for paint in args.paints:  # (the weights depend on the bind image alone: the held-out characters' poses do not matter)
            fig = streaming_figures(r["rig"], held_out_set(S, args.held_out, args.seed, paint), args.poses)
            key = f"{prefix(paint)}streaming"
            res.update({f"{key}_part_miou": round(fig["part_miou"], 4), f"{key}_grouped": round(fig["grouped"], 3),
                        f"{key}_split": round(fig["split"], 3), f"{key}_largest_share": round(fig["largest_share"], 4),
                        **{f"{key}_{k}": round(fig[k], 2) for k in RIG_KEYS},
                        f"{key}_rig_psnr_gap": round(fig["ideal_psnr"] - fig["rig_psnr"], 2)})
            print(f"streaming ({args.train_paint} in training), {paint} held out: {r['step']} steps, part mIoU {fig['part_miou']:.3f}, "
                  f"grouped {fig['grouped']:.2f}, largest share {fig['largest_share']:.3f}; rig PSNR {fig['rig_psnr']:.2f} dB "
                  f"(cut-out {fig['rig_psnr_hard']:.2f}, idealised {fig['ideal_psnr']:.2f})", flush=True)

    start = args.character_start or "none"
    if start == "stream" and "streaming" not in args.regimes:
        raise SystemExit("--character-start stream needs the streaming regime (--regimes streaming character)")
    start = {"stream": str(work / "streaming"), "none": None}.get(start, start)
    if "character" in args.regimes:
        res["character_start"] = start
        if start:
            runs.check_start(start, 15)
        start_rig = runs.load_run(start)[0] if start else None
        for paint, poses in [(p, "alpha") for p in args.character_paints] + ([("parts", "mocap")] if args.mocap else []):
            rows = []
            for c in range(args.characters):
                seed = args.seed + 7 + c  # the character (every paint: the same one, repainted)
                name = f"{paint}_mocap" if poses == "mocap" else paint
                data = work / f"character_{c}_{name}.npz"
                characters.make_dataset_a(data, args.samples, characters.CharacterConfig(size=S, paint=paint, poses=poses), seed=seed,
                                          force=True, quiet=True, same_character=True)
                run = work / f"character_{c}_{name}"
                shutil.rmtree(run, ignore_errors=True)
                cfg = recipes.TrainConfig(recipe=args.recipe, data=str(data), m=15, epochs=1_000_000, max_minutes=args.minutes,
                                          seed=args.seed, snapshot=False, start=start,
                                          **{"processes": None, **overrides})  # as `train --data`
                t0 = time.perf_counter()
                r = training.train(cfg, run, quiet=True)
                t_train = time.perf_counter() - t0
                test = character_test_set(data, cfg.test_fraction, args.seed)
                fig = character_figures(r["rig"], test)
                fig["motion_ceiling"] = motion_ceiling(data, cfg.test_fraction, args.seed)[1]
                if start_rig is not None:  # what the start rig alone gives this character, never trained on it
                    fig["start_part_miou"] = character_figures(start_rig, test)["part_miou"]
                rigf = character_rig_figures(r["rig"], S, seed, 32 * args.poses, paint)
                rows.append({**fig, **{k: rigf[k] for k in RIG_KEYS}, "steps": r["step"], "seconds": t_train,
                             "processes": runs.read_config(run).processes})
                print(f"per character {c} (seed {seed}), {name}: {r['step']} steps, part mIoU {fig['part_miou']:.3f}, held-out MSE "
                      f"{fig['mse']:.5f} (ceiling {fig['ceiling_mse']:.5f}, ratio {fig['mse'] / fig['ceiling_mse']:.2f}), "
                      f"motion with the true transforms labels {fig['motion_ceiling']:.3f}; rig PSNR {rigf['rig_psnr']:.2f} dB "
                      f"(cut-out {rigf['rig_psnr_hard']:.2f}, idealised {rigf['ideal_psnr']:.2f})"
                      + (f"; the start rig alone {fig['start_part_miou']:.3f}" if start_rig is not None else ""), flush=True)
            mean = lambda k: sum(row[k] for row in rows) / len(rows)
            key = "mocap_character" if poses == "mocap" else f"{prefix(paint)}character"
            res.update({f"{key}_part_miou": round(mean("part_miou"), 4),
                        f"{key}_part_miou_worst": round(min(r["part_miou"] for r in rows), 4),
                        f"{key}_part_mious": [round(r["part_miou"], 4) for r in rows], f"{key}_mse": round(mean("mse"), 6),
                        f"{key}_ceiling_mse": round(mean("ceiling_mse"), 6),
                        f"{key}_motion_ceiling_part_miou": round(mean("motion_ceiling"), 4),
                        **({f"{key}_start_part_miou": round(mean("start_part_miou"), 4)} if start_rig is not None else {}),
                        f"{key}_mse_ratio": round(sum(r["mse"] / r["ceiling_mse"] for r in rows) / len(rows), 2),
                        f"{key}_grouped": round(mean("grouped"), 2), **{f"{key}_{k}": round(mean(k), 2) for k in RIG_KEYS},
                        f"{key}_rig_psnr_gap": round(mean("ideal_psnr") - mean("rig_psnr"), 2),
                        f"{key}_steps": [r["steps"] for r in rows], f"{key}_seconds": round(max(r["seconds"] for r in rows), 1),
                        f"{key}_processes": [r["processes"] for r in rows]})
    res["seconds"] = round(time.perf_counter() - t_all, 1)
    if not args.out:
        shutil.rmtree(work, ignore_errors=True)
    print(json.dumps(res))


if __name__ == "__main__":
    main()
