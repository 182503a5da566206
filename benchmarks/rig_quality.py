"""Rig quality (issue: make the learned weights isolate body parts): both regimes within their budgets.

    python benchmarks/rig_quality.py [--recipe NAME] [--minutes 10]      # full size (default)
    python benchmarks/rig_quality.py --set composite=normalized          # a recipe with TrainConfig fields changed
    DEEPRIG_SMOKE=1 python benchmarks/rig_quality.py                      # a quick check of the code path

1. Streaming Dataset A at 64², m = 15, for `--minutes` on this machine: held-out part mIoU (characters
   never seen in training), grouped channels per character, largest-channel share.
2. Per-character: one Dataset A character, 300 samples of it (10 % held out), for `--minutes`:
   part mIoU of its weights, and the reconstruction MSE of its held-out poses against the
   true-parts ceiling (idealised weights and ground-truth transforms through the same renderer as the rig).
In both, the rig PSNR on novel poses (bar 3; `metrics.rig_error`): the learned weights (soft, and as a cut-out
rig of their labels) and the idealised weights, each by exact LBS against the ground-truth render.
Ends with one JSON line: `streaming_part_miou`, `streaming_grouped`, `character_part_miou`,
`character_mse`, `seconds` (and more).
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

from deeprig_lite import characters, dataset, metrics, procedure, recipes, skinning, training, transforms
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


def held_out_set(size: int, n: int, seed: int) -> dict:
    """The streaming regime's held-out characters: a seed the training stream never uses (with `state`, to render new poses)."""
    return characters.generate(n, characters.CharacterConfig(size=size), seed=424_242 + seed, return_state=True)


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


def character_rig_figures(rig, size: int, seed: int, poses: int) -> dict:
    """Rig PSNR of the per-character regime's weights on `poses` novel poses of its character, drawn afresh
    (`generate` draws the character first, so one sample of the dataset's seed is the same character)."""
    one = characters.generate(1, characters.CharacterConfig(size=size), seed=seed, return_state=True, same_character=True)
    state = one.pop("state")
    w = metrics.learned_weights(rig, one["bind"])
    ev = metrics.evaluate_weights(w, one, poses=poses, state=state)
    return {k: ev[k] for k in ("part_miou", *RIG_KEYS)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recipe", default=recipes.DEFAULT_RECIPE, choices=sorted(recipes.RECIPES))
    ap.add_argument("--minutes", type=float, default=0.2 if SMOKE else 10.0, help="budget of each regime")
    ap.add_argument("--size", type=int, default=32 if SMOKE else 64)
    ap.add_argument("--held-out", type=int, default=8 if SMOKE else 64)
    ap.add_argument("--samples", type=int, default=40 if SMOKE else 300, help="per-character regime: samples")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--poses", type=int, default=2 if SMOKE else 10,
                    help="novel poses per held-out character for the rig PSNR (per character: 32 times as many)")
    ap.add_argument("--out", help="keep the runs here (default: a temporary folder)")
    ap.add_argument("--regimes", nargs="+", default=["streaming", "character"])
    ap.add_argument("--set", nargs="+", default=[], metavar="FIELD=VALUE",
                    help="override TrainConfig fields (JSON values: reseed.every=0 composite=normalized)")
    args = ap.parse_args(argv)
    overrides = parse_overrides(args.set)
    work = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="rig_quality_"))
    t_all = time.perf_counter()
    res = {"recipe": args.recipe, **({"set": overrides} if overrides else {}), "size": args.size, "minutes": args.minutes,
           "threads": overrides.get("threads") or torch.get_num_threads()}  # the threads the runs train with
    S = args.size

    if "streaming" in args.regimes:
        run = work / "streaming"
        shutil.rmtree(run, ignore_errors=True)
        cfg = recipes.TrainConfig(recipe=args.recipe, size=S, m=15, epochs=1_000_000, max_minutes=args.minutes, seed=args.seed,
                                   snapshot=False, **overrides)
        t0 = time.perf_counter()
        r = training.train(cfg, run, quiet=True)
        t_train = time.perf_counter() - t0
        fig = streaming_figures(r["rig"], held_out_set(S, args.held_out, args.seed), args.poses)
        res.update(streaming_part_miou=round(fig["part_miou"], 4), streaming_grouped=round(fig["grouped"], 3),
                   streaming_split=round(fig["split"], 3), streaming_largest_share=round(fig["largest_share"], 4),
                   **{f"streaming_{k}": round(fig[k], 2) for k in RIG_KEYS},
                   streaming_steps=r["step"], streaming_seconds=round(t_train, 1))
        print(f"streaming: {r['step']} steps, held-out part mIoU {fig['part_miou']:.3f}, grouped {fig['grouped']:.2f}, "
              f"largest share {fig['largest_share']:.3f}; rig PSNR {fig['rig_psnr']:.2f} dB (cut-out {fig['rig_psnr_hard']:.2f}, "
              f"idealised {fig['ideal_psnr']:.2f})", flush=True)

    if "character" in args.regimes:
        data = work / "character.npz"
        characters.make_dataset_a(data, args.samples, characters.CharacterConfig(size=S), seed=args.seed + 7, force=True, quiet=True,
                                  same_character=True)
        run = work / "character"
        shutil.rmtree(run, ignore_errors=True)
        cfg = recipes.TrainConfig(recipe=args.recipe, data=str(data), m=15, epochs=1_000_000, max_minutes=args.minutes,
                                   seed=args.seed, snapshot=False, **overrides)
        t0 = time.perf_counter()
        r = training.train(cfg, run, quiet=True)
        t_train = time.perf_counter() - t0
        fig = character_figures(r["rig"], character_test_set(data, cfg.test_fraction, args.seed))
        rigf = character_rig_figures(r["rig"], S, args.seed + 7, 32 * args.poses)
        mse, ceiling = fig["mse"], fig["ceiling_mse"]
        res.update(character_part_miou=round(fig["part_miou"], 4), character_mse=round(mse, 6), character_ceiling_mse=round(ceiling, 6),
                   character_mse_ratio=round(mse / ceiling, 2), character_grouped=fig["grouped"],
                   **{f"character_{k}": round(rigf[k], 2) for k in RIG_KEYS}, character_steps=r["step"],
                   character_seconds=round(t_train, 1))
        print(f"per-character: {r['step']} steps, part mIoU {fig['part_miou']:.3f}, held-out MSE {mse:.5f} "
              f"(ceiling {ceiling:.5f}, ratio {mse / ceiling:.2f}); rig PSNR {rigf['rig_psnr']:.2f} dB "
              f"(cut-out {rigf['rig_psnr_hard']:.2f}, idealised {rigf['ideal_psnr']:.2f})", flush=True)
    res["seconds"] = round(time.perf_counter() - t_all, 1)
    if not args.out:
        shutil.rmtree(work, ignore_errors=True)
    print(json.dumps(res))


if __name__ == "__main__":
    main()
