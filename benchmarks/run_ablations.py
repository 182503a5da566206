"""Ablations of §3.4.1, §5.1.1, §5.1.2 made quantitative: pose variance, and choosing m, over several seeds.

    python benchmarks/run_ablations.py --seeds 0 1 2 --jobs 2      # full size: writes results/ablations/
    DEEPRIG_SMOKE=1 python benchmarks/run_ablations.py --out /tmp/abl   # a quick check of the code path

Pose variance (Fig. 5-3): streaming Dataset A that differs only in pose variance — low (coupling 1:
forearms, hands, shins and feet rigid with their parents), moderate (α = 35°, independent joints)
and high (α = 90°) — each trained for `--minutes`, then measured on held-out characters: part mIoU,
grouped channels, split parts, disconnected channels, reconstruction PSNR of held-out stacks of
the run's own pose distribution.

Choosing m (Fig. 5-2): m in `--ms` on the 15-part Dataset A, same budget: part mIoU, grouped
channels, channels that carry mass (>= 2 % of the character), held-out reconstruction loss. Two rules
for a character without ground truth, applied to every seed's sweep: the elbow (the smallest m after
which a further step in m lowers the reconstruction loss by less than `--elbow` of the loss at the
smallest m) and the count of channels carrying mass at the largest m.

Every run is the shipped recipe (`--recipe`) with its events after training, and is measured on held-out
characters in the parts paint and again repainted as clothes (`clothed_part_miou`: the same characters).
The moderate pose variant and m = 15 are one configuration: trained once per seed. `--jobs 2` trains two
runs at once, each on its own share of the cores. Writes `pose_variance.json`, `choosing_m.json` (each
with the commit, seeds, sizes and wall time; per variant every seed's row, their mean and range) and
figures into `--out`.
"""

import argparse
import json
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import deeprig_lite  # noqa: F401  (thread policy before torch)
import torch

from deeprig_lite import characters, config, metrics, recipes, training, viz
from deeprig_lite.config import SMOKE

POSE_VARIANTS = {"low": dict(alpha=35.0, coupling=1.0), "moderate": dict(alpha=35.0, coupling=0.0), "high": dict(alpha=90.0, coupling=0.0)}
FIGURES = ("part_miou", "clothed_part_miou", "grouped_channels", "split_parts", "disconnected_channels", "unused_channels",
           "channels_carrying_mass", "largest_share", "recon_mse", "recon_psnr", "recon_ssim", "steps")


def train_and_measure(out_dir: Path, m: int, size: int, minutes: float, alpha: float, coupling: float, seed: int, held_out: int,
                      recipe: str, threads: int | None = None) -> dict:
    cfg = recipes.TrainConfig(recipe=recipe, size=size, m=m, alpha=alpha, coupling=coupling, epochs=1_000_000,
                              max_minutes=minutes, seed=seed, snapshot=False, threads=threads)
    return measure(cfg, out_dir, held_out)


def _job(kw: dict) -> dict:
    """One run in a worker process (`--jobs`): its thread count set before anything runs."""
    if kw.get("threads"):
        config.setup_torch(kw["threads"])
    return train_and_measure(**kw)


def measure(cfg: recipes.TrainConfig, out_dir: Path, held_out: int) -> dict:
    """Train `cfg` (streaming) into `out_dir`, then measure its rig on `held_out` characters the stream never draws
    (the parts paint, and the same characters repainted as clothes)."""
    import shutil

    shutil.rmtree(out_dir, ignore_errors=True)
    size, m, alpha, coupling, seed = cfg.size, cfg.m, cfg.alpha, cfg.coupling, cfg.seed
    t0 = time.perf_counter()
    r = training.train(cfg, out_dir, quiet=True)
    secs = time.perf_counter() - t0
    held = characters.generate(held_out, characters.CharacterConfig(size=size, alpha=alpha, coupling=coupling), seed=515_151 + seed)
    clothed = characters.generate(held_out, characters.CharacterConfig(size=size, alpha=alpha, coupling=coupling, paint="clothed"),
                                  seed=515_151 + seed)
    stack = torch.cat([held["bind"][:, None], held["targets"]], 1)
    rig = r["rig"].eval()
    with torch.no_grad():
        out = rig.procedure(stack)
    ev = metrics.evaluate_weights(out.weights, held, poses=0)
    ev_clothed = metrics.evaluate_weights(metrics.learned_weights(rig, clothed["bind"]), clothed, poses=0)
    rec = metrics.reconstruction(out.output, held["targets"])
    share = metrics.collapse_metrics(out.weights, held["bind"][:, 3])
    return {"m": m, "alpha": alpha, "coupling": coupling, "seed": seed, "steps": r["step"], "train_seconds": round(secs, 1),
            "threads": torch.get_num_threads(), "part_miou": ev["part_miou"], "clothed_part_miou": ev_clothed["part_miou"],
            "grouped_channels": ev["grouped_channels"], "split_parts": ev["split_parts"],
            "disconnected_channels": ev["disconnected_channels"], "unused_channels": ev["unused_channels"],
            "channels_carrying_mass": share["channels_2pct"], "largest_share": share["collapse"], "recon_mse": rec["mse"],
            "recon_psnr": rec["psnr"], "recon_ssim": rec["ssim"], "_weights": out.weights[:4], "_bind": held["bind"][:4],
            "_parts": held["parts"][:4]}


def run_all(jobs: dict, workers: int) -> dict:
    """`{key: train_and_measure kwargs}` -> `{key: row}`, `workers` runs at once (1: in this process), each on an equal
    share of the cores."""
    if workers <= 1:
        return {k: train_and_measure(**kw) for k, kw in jobs.items()}
    threads = max(1, config.available_cores() // workers)
    with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool:
        futures = {k: pool.submit(_job, {**kw, "threads": threads}) for k, kw in jobs.items()}
        return {k: f.result() for k, f in futures.items()}


def across_seeds(rows: list) -> dict:
    """One variant's rows (one per seed) -> every seed's figures, and their mean, min and max."""
    public = [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows]
    agg = {stat: {k: fn([r[k] for r in public]) for k in FIGURES} for stat, fn in
           (("mean", lambda v: sum(v) / len(v)), ("min", min), ("max", max))}
    return {**{k: public[0][k] for k in ("m", "alpha", "coupling")}, **agg, "seeds": {str(r["seed"]): r for r in public}}


def commit_of_tree() -> str | None:
    """The commit these results were made by (`+dirty` where the working tree had uncommitted changes)."""
    here = Path(__file__).resolve().parent
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=here).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True,
                           cwd=here).stdout.strip()
    return (head + ("+dirty" if dirty else "")) or None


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


def mass_rule(carrying: float) -> int:
    """The second rule: m = the number of channels carrying mass at the largest m tried (rounded)."""
    return int(round(carrying))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--which", nargs="+", default=["pose", "m"], choices=["pose", "m", "ladder"],
                    help="ladder: the thesis recipe, then each of our additions in turn (recipes.LADDER), at one budget")
    ap.add_argument("--minutes", type=float, default=0.1 if SMOKE else 4.0, help="training budget of every run")
    ap.add_argument("--size", type=int, default=32 if SMOKE else 64)
    ap.add_argument("--ms", type=int, nargs="+", default=[5, 15] if SMOKE else [5, 10, 15, 20])
    ap.add_argument("--held-out", type=int, default=8 if SMOKE else 32)
    ap.add_argument("--recipe", default=recipes.DEFAULT_RECIPE, choices=sorted(recipes.RECIPES))
    ap.add_argument("--elbow", type=float, default=0.05)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], help="every variant is trained once per seed (the ladder: the first)")
    ap.add_argument("--jobs", type=int, default=1, help="runs trained at once, each on its share of the cores")
    ap.add_argument("--out", default="results/ablations")
    args = ap.parse_args(argv)
    if args.jobs < 1:
        ap.error(f"--jobs must be at least 1, got {args.jobs}")
    if len(args.ms) < 2 and "m" in args.which:
        ap.error("--ms needs at least two values of m (the rules compare neighbours)")
    out = Path(args.out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    command = "python benchmarks/run_ablations.py " + " ".join(argv if argv is not None else sys.argv[1:])
    t_all = time.perf_counter()
    common = dict(size=args.size, minutes=args.minutes, held_out=args.held_out, recipe=args.recipe)
    meta = lambda: {"command": command, "commit": commit_of_tree(), "recipe": args.recipe, "minutes_per_run": args.minutes,  # noqa: E731
                    "size": args.size, "held_out": args.held_out, "seeds": args.seeds, "jobs": args.jobs,
                    "wall_minutes": round((time.perf_counter() - t_all) / 60, 1)}

    # every (configuration, seed) once: the moderate pose variant is m = 15
    configs = {}
    if "pose" in args.which:
        configs.update({(15, kw["alpha"], kw["coupling"]): f"pose_{name}" for name, kw in POSE_VARIANTS.items()})
    if "m" in args.which:
        configs.update({(m, 35.0, 0.0): f"m_{m}" for m in args.ms if (m, 35.0, 0.0) not in configs})
    jobs = {(key, seed): dict(out_dir=out / "runs" / f"{name}_s{seed}", m=key[0], alpha=key[1], coupling=key[2], seed=seed, **common)
            for key, name in configs.items() for seed in args.seeds}
    done = run_all(jobs, args.jobs)
    rows = lambda key: [done[(key, seed)] for seed in args.seeds]  # noqa: E731

    def line(name, v):
        mean, lo, hi = v["mean"], v["min"], v["max"]
        return (f"{name:>9}: mIoU {mean['part_miou']:.3f} ({lo['part_miou']:.3f}-{hi['part_miou']:.3f}), clothed "
                f"{mean['clothed_part_miou']:.3f}, grouped {mean['grouped_channels']:.2f}, unused {mean['unused_channels']:.1f}, "
                f"carrying mass {mean['channels_carrying_mass']:.1f}, recon MSE {mean['recon_mse']:.5f}, PSNR {mean['recon_psnr']:.2f}")

    if "pose" in args.which:
        keys = {name: (15, kw["alpha"], kw["coupling"]) for name, kw in POSE_VARIANTS.items()}
        variants = {name: across_seeds(rows(key)) for name, key in keys.items()}
        for name, v in variants.items():
            print("pose " + line(name, v), flush=True)
        weights_figure({name: rows(key)[0] for name, key in keys.items()}, out / "pose_variance_weights.png",
                       f"pose variance: low (coupled) / moderate / high (cf. Fig. 5-3), seed {args.seeds[0]}")
        # paired per seed: does low variance leave channels unused, does high variance reconstruct worse?
        paired = {f"{a}-{b}": {k: [round(done[(keys[a], s)][k] - done[(keys[b], s)][k], 4) for s in args.seeds]
                               for k in ("part_miou", "unused_channels", "grouped_channels", "recon_psnr")}
                  for a, b in (("low", "moderate"), ("high", "moderate"))}
        res = {**meta(), "variants": variants, "paired_differences_per_seed": paired}
        (out / "pose_variance.json").write_text(json.dumps(res, indent=2))
    if "m" in args.which:
        variants = {f"m={m}": across_seeds(rows((m, 35.0, 0.0))) for m in args.ms}
        for name, v in variants.items():
            print(line(name, v), flush=True)
        weights_figure({f"m={m}": rows((m, 35.0, 0.0))[0] for m in args.ms}, out / "choosing_m_weights.png",
                       f"choosing m (cf. Fig. 5-2); m* = 15; seed {args.seeds[0]}")
        per_seed = {str(s): [done[((m, 35.0, 0.0), s)]["recon_mse"] for m in args.ms] for s in args.seeds}
        mean_losses = [variants[f"m={m}"]["mean"]["recon_mse"] for m in args.ms]
        chosen = choose_m(args.ms, mean_losses, args.elbow)
        res = {**meta(), "true_m": characters.P, "ms": args.ms,
               "rule": (f"smallest m after which the next m lowers the held-out reconstruction MSE by "
                        f"< {args.elbow:.0%} of the MSE at m={args.ms[0]}"),
               "chosen_m": chosen, "chosen_m_per_seed": {s: choose_m(args.ms, v, args.elbow) for s, v in per_seed.items()},
               "mass_rule": f"the number of channels carrying >= 2 % of a character at m={args.ms[-1]}, rounded",
               "mass_rule_per_seed": {str(s): mass_rule(done[((args.ms[-1], 35.0, 0.0), s)]["channels_carrying_mass"])
                                      for s in args.seeds},
               "best_m_by_part_miou": max(args.ms, key=lambda m: variants[f"m={m}"]["mean"]["part_miou"]),
               "variants": variants}
        (out / "choosing_m.json").write_text(json.dumps(res, indent=2))
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(4.5, 3))
        for v in per_seed.values():
            ax.plot(args.ms, v, "-", color="0.7", lw=0.8)
        ax.plot(args.ms, mean_losses, "o-", label=f"mean of {len(args.seeds)} seed(s)")
        ax.axvline(chosen, color="tab:orange", ls="--", label=f"rule on the mean: m = {chosen}")
        ax.axvline(characters.P, color="k", lw=0.6, label=f"m* = {characters.P}")
        ax.set_xlabel("m")
        ax.set_ylabel("held-out reconstruction MSE")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "choosing_m_loss.png", dpi=100)
        plt.close(fig)
        print(f"the elbow rule chooses m = {chosen} on the mean (per seed {res['chosen_m_per_seed']}); the mass rule per seed "
              f"{res['mass_rule_per_seed']}; the best part mIoU at m = {res['best_m_by_part_miou']} (true m* = {characters.P})")
    if "ladder" in args.which:
        lrows = {}
        for name, cfg in recipes.ladder(size=args.size, m=15, epochs=1_000_000, max_minutes=args.minutes, seed=args.seeds[0],
                                        snapshot=False):
            lrows[name] = measure(cfg, out / "runs" / f"ladder_{len(lrows)}", args.held_out)
            r = lrows[name]
            print(f"{name:46s}: {r['steps']:5d} steps, mIoU {r['part_miou']:.3f}, grouped {r['grouped_channels']:.2f}, "
                  f"recon PSNR {r['recon_psnr']:.2f} dB", flush=True)
        weights_figure(lrows, out / "thesis_to_parts_weights.png", f"from the thesis's recipe to ours, {args.minutes:g} min each")
        res = {**meta(), "seed": args.seeds[0], "threads": torch.get_num_threads(), "rungs": [name for name, _ in recipes.LADDER],
               "variants": {k: {kk: vv for kk, vv in v.items() if not kk.startswith("_")} for k, v in lrows.items()}}
        (out / "thesis_to_parts.json").write_text(json.dumps(res, indent=2))
    print(json.dumps({"wall_minutes": round((time.perf_counter() - t_all) / 60, 1)}))


if __name__ == "__main__":
    main()
