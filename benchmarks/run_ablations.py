"""Ablations of §3.4.1, §5.1.1, §5.1.2 made quantitative: pose variance, and choosing m.

    python benchmarks/run_ablations.py                      # full size: writes results/ablations/
    DEEPRIG_SMOKE=1 python benchmarks/run_ablations.py --out /tmp/abl   # a quick check of the code path

Pose variance (Fig. 5-3): streaming Dataset A that differs only in pose variance — low (coupling 1:
forearms, hands, shins and feet rigid with their parents), moderate (α = 35°, independent joints)
and high (α = 90°) — each trained for `--minutes`, then measured on held-out characters: part mIoU,
grouped channels, split parts, disconnected channels, reconstruction PSNR of held-out stacks of
the run's own pose distribution.

Choosing m (Fig. 5-2): m in `--ms` on the 15-part Dataset A, same budget: part mIoU, grouped
channels, channels that carry mass (>= 2 % of the character), held-out reconstruction loss. The
rule for a character without ground truth: the smallest m after which a further step in m lowers
the reconstruction loss by less than `--elbow` of the loss at the smallest m.
Writes `pose_variance.json`, `choosing_m.json` and figures into `--out`.
"""

import argparse
import json
import sys
import time
from pathlib import Path

import deeprig_lite  # noqa: F401  (thread policy before torch)
import torch

from deeprig_lite import characters, metrics, recipes, training, viz
from deeprig_lite.config import SMOKE

POSE_VARIANTS = {"low": dict(alpha=35.0, coupling=1.0), "moderate": dict(alpha=35.0, coupling=0.0), "high": dict(alpha=90.0, coupling=0.0)}


def train_and_measure(out_dir: Path, m: int, size: int, minutes: float, alpha: float, coupling: float, seed: int, held_out: int,
                      recipe: str) -> dict:
    cfg = recipes.TrainConfig(recipe=recipe, size=size, m=m, alpha=alpha, coupling=coupling, epochs=1_000_000,
                              max_minutes=minutes, seed=seed, snapshot=False)
    return measure(cfg, out_dir, held_out)


def measure(cfg: recipes.TrainConfig, out_dir: Path, held_out: int) -> dict:
    """Train `cfg` (streaming) into `out_dir`, then measure its rig on `held_out` characters the stream never draws."""
    import shutil

    shutil.rmtree(out_dir, ignore_errors=True)
    size, m, alpha, coupling, seed = cfg.size, cfg.m, cfg.alpha, cfg.coupling, cfg.seed
    t0 = time.perf_counter()
    r = training.train(cfg, out_dir, quiet=True)
    secs = time.perf_counter() - t0
    held = characters.generate(held_out, characters.CharacterConfig(size=size, alpha=alpha, coupling=coupling), seed=515_151 + seed)
    stack = torch.cat([held["bind"][:, None], held["targets"]], 1)
    rig = r["rig"].eval()
    with torch.no_grad():
        out = rig.procedure(stack)
    ev = metrics.evaluate_weights(out.weights, held, poses=0)
    rec = metrics.reconstruction(out.output, held["targets"])
    share = metrics.collapse_metrics(out.weights, held["bind"][:, 3])
    return {"m": m, "alpha": alpha, "coupling": coupling, "steps": r["step"], "train_seconds": round(secs, 1),
            "part_miou": ev["part_miou"], "grouped_channels": ev["grouped_channels"], "split_parts": ev["split_parts"],
            "disconnected_channels": ev["disconnected_channels"], "unused_channels": ev["unused_channels"],
            "channels_carrying_mass": share["channels_2pct"], "largest_share": share["collapse"], "recon_mse": rec["mse"],
            "recon_psnr": rec["psnr"], "recon_ssim": rec["ssim"], "_weights": out.weights[:4], "_bind": held["bind"][:4],
            "_parts": held["parts"][:4]}


def weights_figure(rows: dict, path: Path, title: str):
    import matplotlib.pyplot as plt

    names = list(rows)
    fig, axs = plt.subplots(3, len(names), figsize=(2.2 * len(names), 6.6), squeeze=False)
    for c, name in enumerate(names):
        w, b = rows[name]["_weights"], rows[name]["_bind"]
        for r in range(3):
            colours = viz.matched_palette(w[r], rows[name]["_parts"][r])[0]  # channels as their matched parts (grey: none)
            viz.show(axs[r, c], viz.colorize_weights(w[r], b[r, 3], colours), name if r == 0 else None)
        axs[2, c].set_xlabel(f"mIoU {rows[name]['part_miou']:.2f}")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def choose_m(ms, losses, elbow: float = 0.05) -> int:
    """The rule: the smallest m after which a further step lowers the loss by less than `elbow`
    of the loss at the smallest m (the elbow of reconstruction loss against m)."""
    ms, losses = list(ms), list(losses)
    for k in range(len(ms) - 1):
        if losses[k] - losses[k + 1] < elbow * losses[0]:
            return ms[k]
    return ms[-1]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--which", nargs="+", default=["pose", "m"], choices=["pose", "m", "ladder"],
                    help="ladder: the thesis recipe, then each of our additions in turn (recipes.LADDER), at one budget")
    ap.add_argument("--minutes", type=float, default=0.1 if SMOKE else 4.0, help="training budget of every run")
    ap.add_argument("--size", type=int, default=32 if SMOKE else 64)
    ap.add_argument("--ms", type=int, nargs="+", default=[5, 10, 15] if SMOKE else [5, 10, 13, 15, 20])
    ap.add_argument("--held-out", type=int, default=8 if SMOKE else 32)
    ap.add_argument("--recipe", default=recipes.DEFAULT_RECIPE, choices=sorted(recipes.RECIPES))
    ap.add_argument("--elbow", type=float, default=0.05)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="results/ablations")
    args = ap.parse_args(argv)
    out = Path(args.out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    command = "python benchmarks/run_ablations.py " + " ".join(argv if argv is not None else sys.argv[1:])
    t_all = time.perf_counter()
    summary = {}
    common = dict(size=args.size, minutes=args.minutes, seed=args.seed, held_out=args.held_out, recipe=args.recipe)
    if "pose" in args.which:
        rows = {}
        for name, kw in POSE_VARIANTS.items():
            rows[name] = train_and_measure(out / "runs" / f"pose_{name}", m=15, **kw, **common)
            print(f"pose variance {name:8s}: mIoU {rows[name]['part_miou']:.3f}, grouped {rows[name]['grouped_channels']:.2f}, "
                  f"split {rows[name]['split_parts']:.2f}, PSNR {rows[name]['recon_psnr']:.2f}", flush=True)
        weights_figure(rows, out / "pose_variance_weights.png", "pose variance: low (coupled) / moderate / high (cf. Fig. 5-3)")
        res = {"command": command, "minutes_per_run": args.minutes, "size": args.size, "recipe": args.recipe,
               "variants": {k: {kk: vv for kk, vv in v.items() if not kk.startswith("_")} for k, v in rows.items()}}
        (out / "pose_variance.json").write_text(json.dumps(res, indent=2))
        summary["pose"] = res
    if "m" in args.which:
        rows = {}
        for m in args.ms:
            rows[f"m={m}"] = train_and_measure(out / "runs" / f"m_{m}", m=m, alpha=35.0, coupling=0.0, **common)
            r = rows[f"m={m}"]
            print(f"m = {m:2d}: mIoU {r['part_miou']:.3f}, grouped {r['grouped_channels']:.2f}, "
                  f"carrying mass {r['channels_carrying_mass']:.1f}, unused {r['unused_channels']:.1f}, "
                  f"recon MSE {r['recon_mse']:.5f}, disconnected {r['disconnected_channels']:.2f}", flush=True)
        weights_figure(rows, out / "choosing_m_weights.png", "choosing m (cf. Fig. 5-2); m* = 15")
        losses = [rows[f"m={m}"]["recon_mse"] for m in args.ms]
        chosen = choose_m(args.ms, losses, args.elbow)
        carrying = {m: rows[f"m={m}"]["channels_carrying_mass"] for m in args.ms}
        res = {"command": command, "minutes_per_run": args.minutes, "size": args.size, "recipe": args.recipe, "true_m": 15,
               "rule": (f"smallest m after which the next m lowers the held-out reconstruction MSE by "
                        f"< {args.elbow:.0%} of the MSE at m={args.ms[0]}"),
               "chosen_m": chosen, "channels_carrying_mass_at_largest_m": carrying[args.ms[-1]],
               "variants": {k: {kk: vv for kk, vv in v.items() if not kk.startswith("_")} for k, v in rows.items()}}
        (out / "choosing_m.json").write_text(json.dumps(res, indent=2))
        summary["m"] = res
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(4.5, 3))
        ax.plot(args.ms, losses, "o-")
        ax.axvline(chosen, color="tab:orange", ls="--", label=f"rule: m = {chosen}")
        ax.axvline(15, color="k", lw=0.6, label="m* = 15")
        ax.set_xlabel("m")
        ax.set_ylabel("held-out reconstruction MSE")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "choosing_m_loss.png", dpi=100)
        plt.close(fig)
        print(f"rule chooses m = {chosen} (true m* = 15); channels carrying mass at m = {args.ms[-1]}: {carrying[args.ms[-1]]:.1f}")
    if "ladder" in args.which:
        import subprocess

        rows = {}
        for name, cfg in recipes.ladder(size=args.size, m=15, epochs=1_000_000, max_minutes=args.minutes, seed=args.seed,
                                        snapshot=False):
            rows[name] = measure(cfg, out / "runs" / f"ladder_{len(rows)}", args.held_out)
            r = rows[name]
            print(f"{name:46s}: {r['steps']:5d} steps, mIoU {r['part_miou']:.3f}, grouped {r['grouped_channels']:.2f}, "
                  f"recon PSNR {r['recon_psnr']:.2f} dB", flush=True)
        weights_figure(rows, out / "thesis_to_parts_weights.png", f"from the thesis's recipe to ours, {args.minutes:g} min each")
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip() or None
        res = {"command": command, "commit": commit, "minutes_per_run": args.minutes, "size": args.size, "seed": args.seed,
               "held_out": args.held_out, "threads": torch.get_num_threads(), "wall_minutes": round((time.perf_counter() - t_all) / 60, 1),
               "rungs": [name for name, _ in recipes.LADDER],
               "variants": {k: {kk: vv for kk, vv in v.items() if not kk.startswith("_")} for k, v in rows.items()}}
        (out / "thesis_to_parts.json").write_text(json.dumps(res, indent=2))
        summary["ladder"] = res
    wall = time.perf_counter() - t_all
    if not {"pose", "m"} & set(args.which):
        print(json.dumps({"wall_minutes": round(wall / 60, 1)}))
        return
    (out / "README.md").write_text(f"Produced by `{command}` in {wall / 60:.1f} min on this machine "
                                   f"({torch.get_num_threads()} threads); see pose_variance.json and choosing_m.json.\n")
    print(json.dumps({"wall_minutes": round(wall / 60, 1), **{k: v.get("chosen_m", None) for k, v in summary.items()}}))


if __name__ == "__main__":
    main()
