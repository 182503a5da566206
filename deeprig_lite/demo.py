"""`deeprig-lite demo`: the main job end to end — train on streamed Dataset A characters for a bounded
time, evaluate on held-out characters the model never saw, and write the figures, the metrics and
an animation of a character rigged from its generated weights.

Writes into the output folder (default `runs/demo/`): `run/` (the training run), `weights.png`,
`loss.png`, `metrics.json` (`learned`, `bone_heat`, `ideal`), `animation.gif`, `animation.mp4`.
"""

import json
import shutil
import time
from pathlib import Path

import torch

from . import characters, metrics, recipes, rigging, training, viz

SUMMARY_KEYS = ("part_miou", "grouped_channels", "split_parts", "psnr", "ssim", "rig_psnr", "rig_psnr_hard", "disp_mean")


def weights_figure(sample: dict, weights: torch.Tensor, path: Path, k: int = 4):
    """bind | generated weights, each channel coloured as the part it is matched to (grey: unmatched) | ground-truth parts
    in the same colours, for k characters (`viz.weights_and_parts`)."""
    import matplotlib.pyplot as plt

    k = min(k, len(weights))
    fig, axs = plt.subplots(k, 3, figsize=(6.6, 2.2 * k + 0.2), squeeze=False)
    for i in range(k):
        viz.show(axs[i, 0], sample["bind"][i], "bind" if i == 0 else None)
        viz.weights_and_parts(axs[i, 1], axs[i, 2], weights[i], sample["parts"][i], sample["bind"][i, 3],
                              titles=("generated weights", "ground-truth parts") if i == 0 else ("", None))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def animation(sample: dict, weights: torch.Tensor, i: int, path_stem: Path, frames: int = 24) -> list:
    """A held-out character rigged from its generated weights (joints and hierarchy read off the
    weights) walking, beside the same walk with the idealised rig. Writes .gif and .mp4."""
    bind = sample["bind"][i]
    learned = rigging.Rig.from_weights(bind, weights[i])
    ideal_w = characters.idealised_weights(sample["parts"][i:i + 1])[0]
    ideal = rigging.Rig(bind, ideal_w, characters.skeleton_of(sample, i))
    walk = rigging.walk_cycle(characters.PART_NAMES, frames)  # (frames, P) for the true skeleton
    ideal_frames = ideal.render(walk)
    # drive each learned channel with the angle of the part it covers most (its matched part)
    parts = sample["parts"][i]
    lab = learned.weights.argmax(0)
    owner = [int(torch.bincount(parts[(lab == c) & (parts >= 0)], minlength=len(characters.PART_NAMES)).argmax())
             if ((lab == c) & (parts >= 0)).any() else 0 for c in range(learned.skeleton.P)]
    # local angles: a channel's world rotation should follow its part's; subtract the parent's
    world_angle = _world_angles(walk, characters.PARENTS)  # (frames, P)
    wa = world_angle[:, owner]  # (frames, m)
    local = wa.clone()
    for c, p in enumerate(learned.skeleton.parents):
        if p >= 0:
            local[:, c] = wa[:, c] - wa[:, p]
    learned_frames = learned.render(local)
    both = torch.cat([learned_frames, ideal_frames], -1)  # side by side
    paths = []
    for suffix in (".gif", ".mp4"):
        paths.append(rigging.write_animation(both, path_stem.with_suffix(suffix), scale=3))
    return paths


def _world_angles(local: torch.Tensor, parents) -> torch.Tensor:
    out = local.clone()
    for j, p in enumerate(parents):
        if p >= 0:
            out[:, j] = out[:, p] + local[:, j]
    return out


def run_demo(out="runs/demo", minutes: float = 10.0, held_out: int = 16, seed: int = 0, fresh: bool = False,
             quiet: bool = False, recipe: str | None = None, size: int = 64, max_steps: int | None = None,
             poses: int = 10) -> dict:
    """Train, evaluate, and write the demo's files; returns the metrics dict."""
    out = Path(out)
    run_dir = out / "run"
    if fresh and out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    resume = (run_dir / "checkpoints" / "last.pt").exists()
    cfg = recipes.TrainConfig(recipe=recipe or recipes.DEFAULT_RECIPE, size=size, m=15, max_minutes=minutes,
                               max_steps=max_steps, seed=seed, epochs=100000)
    t0 = time.perf_counter()
    if not quiet:
        print(f"deeprig-lite demo: {'resuming' if resume else 'training'} recipe {cfg.recipe!r} on streamed Dataset A "
              f"characters at {size}² for up to {minutes} min -> {out}/", flush=True)
    result = training.train(cfg, run_dir, resume=resume, quiet=quiet)
    rig = result["rig"].eval()
    # held-out characters: a seed the training stream never uses
    sample = characters.generate(held_out, characters.CharacterConfig(size=size), seed=77_777 + seed, return_state=True)
    state = sample.pop("state")
    res = metrics.compare_methods(rig, sample, state=state, poses=poses)
    res["run"] = {"recipe": cfg.recipe, "steps": result["step"], "stopped": result["stopped"],
                  "train_seconds": result["history"][-1]["seconds"] if result["history"] else 0.0,
                  "held_out_characters": held_out, "size": size, "wall_seconds": round(time.perf_counter() - t0, 1)}
    (out / "metrics.json").write_text(json.dumps(res, indent=2))
    w = metrics.learned_weights(rig, sample["bind"])
    weights_figure(sample, w, out / "weights.png")
    if (run_dir / "loss.png").exists():
        shutil.copy(run_dir / "loss.png", out / "loss.png")
    animation(sample, w, 0, out / "animation")
    if not quiet:
        print(summary_table(res))
        print(f"wrote {out}/: weights.png, loss.png, metrics.json, animation.gif, animation.mp4")
    return res


def summary_table(res: dict) -> str:
    rows = [f"{'weights':>10} " + " ".join(f"{k:>16}" for k in SUMMARY_KEYS)]
    for name in ("learned", "bone_heat", "ideal"):
        if name in res:
            rows.append(f"{name:>10} " + " ".join(f"{res[name].get(k, float('nan')):16.3f}" for k in SUMMARY_KEYS))
    return "\n".join(rows)
