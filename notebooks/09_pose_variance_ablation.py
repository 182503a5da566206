# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 09 · Pose variance, made quantitative (§5.1.2, Fig. 5-3)
#
# The thesis: "When pose variance is low … Network A may become tuned to produce weight channels
# that aggressively group multiple character components together. When pose variance is too high,
# however, the entire system may struggle to converge." It shows one picture per side. In this
# notebook we will:
# 1. load the full-size results committed in `results/ablations/` (produced on the 2-core machine by
#    `benchmarks/run_ablations.py`, with the command and wall time recorded) — three Dataset A
#    variants that differ only in pose variance: low (coupling 1: forearm, hand, shin and foot rigid
#    with their parents, as the thesis's "thigh and shin transforming closely together"), moderate
#    (α = 35°, independent joints) and high (α = 90°);
# 2. compare held-out part mIoU, grouped channels, split parts and reconstruction PSNR, and the
#    colourised weights side by side;
# 3. rerun a small version live, to prove the code path.

# %%
import json
import math
from pathlib import Path

import deeprig_lite  # noqa: F401  (thread policy before torch)
import matplotlib.image as mpimg
import matplotlib.pyplot as plt

from deeprig_lite import viz
from deeprig_lite.config import SMOKE

# %% [markdown]
# ## Configuration

# %%
RESULTS = Path("../results/ablations") if Path("../results/ablations").exists() else Path("results/ablations")
LIVE_MINUTES = 0.05 if SMOKE else 0.5  # budget of each live run (the committed ones had more)
LIVE_OUT = viz.fig_dir() / "09_live"

# %% [markdown]
# ## 1-2. The committed full-size results
#
# Every variant was trained once per seed by the recipe that ships, with its events after training. The table gives the
# mean over the seeds and, in brackets, their range; then the differences to the moderate variant seed by seed (each
# seed's variants are judged on the same held-out characters, so the differences are paired). `clothed_part_miou` is the
# same rig on the same characters repainted as clothes.

# %%
def table(variants: dict, keys: list) -> None:
    """Mean (min-max over the seeds) of each figure, a row per variant."""
    print(f"{'variant':>10}" + "".join(f"{k[:17]:>24}" for k in keys))
    for name, v in variants.items():
        print(f"{name:>10}" + "".join(f"{v['mean'][k]:>9.3f} ({v['min'][k]:.3f}-{v['max'][k]:.3f})" for k in keys))


path = RESULTS / "pose_variance.json"
res = json.loads(path.read_text()) if path.exists() else None
if res is not None and "seeds" in res:
    print(f"commit {res['commit']} | recipe {res['recipe']} | {res['minutes_per_run']} min per run | {res['size']}² | seeds "
          f"{res['seeds']} | {res['held_out']} held-out characters | {res['wall_minutes']} min wall")
    table(res["variants"], ["part_miou", "clothed_part_miou", "grouped_channels", "unused_channels", "split_parts", "recon_psnr"])
    print("\npaired differences, seed by seed:")
    for pair, diffs in res["paired_differences_per_seed"].items():
        print(f"  {pair:>14}: " + ", ".join(f"{k} {diffs[k]}" for k in diffs))
    if (RESULTS / "pose_variance_weights.png").exists():
        fig, ax = plt.subplots(figsize=(7, 6.5))
        ax.imshow(mpimg.imread(RESULTS / "pose_variance_weights.png")); ax.set_axis_off()
        plt.show()
else:
    print(f"no committed multi-seed results in {RESULTS}: run `python benchmarks/run_ablations.py --which pose --seeds 0 1 2`")

# %% [markdown]
# ## 3. A small live rerun
#
# The same script at a tiny budget — the numbers mean little at this size; the point is that the
# code path runs.

# %%
import sys  # noqa: E402

sys.path.insert(0, str(Path("../benchmarks").resolve() if Path("../benchmarks").exists() else Path("benchmarks").resolve()))
import run_ablations  # noqa: E402

run_ablations.main(["--which", "pose", "--minutes", str(LIVE_MINUTES), "--size", "32", "--held-out", "4", "--out", str(LIVE_OUT)])
live = json.loads((LIVE_OUT / "pose_variance.json").read_text())
assert set(live["variants"]) == {"low", "moderate", "high"}
for name, v in live["variants"].items():  # each variant trained on the poses it names, and its figures measured
    r = v["seeds"]["0"]
    assert (r["alpha"], r["coupling"]) == tuple(run_ablations.POSE_VARIANTS[name].values()) and r["steps"] > 0, name
    assert math.isfinite(r["recon_mse"]) and r["recon_mse"] > 0 and r["channels_carrying_mass"] >= 1, name
    assert v["mean"]["part_miou"] == r["part_miou"]  # one seed: its mean is its row
# the paired differences are the rows' own: low minus moderate, seed by seed
assert live["paired_differences_per_seed"]["low-moderate"]["unused_channels"] == [
    round(live["variants"]["low"]["seeds"]["0"]["unused_channels"] - live["variants"]["moderate"]["seeds"]["0"]["unused_channels"], 4)]

# %% [markdown]
# ## Summary
# The thesis's two claims, read seed by seed from the committed sweep (commit `91d438d`, three seeds, 5 minutes a run;
# results/ablations/README.md has the table):
# - **low variance groups components** — on every seed the low variant's part mIoU is lower (−0.18 to −0.29) and it groups
#   more channels (+2.3 to +4.2), while it reconstructs its own poses *better* (+1.6 to +2.1 dB): the loss cannot see
#   the grouping, since a forearm rigid with its upper arm needs no channel of its own. No channel is left unused: the
#   events after training re-seed the dead ones, so the grouping shows as grouped channels.
# - **too high a variance struggles to converge** — in the reconstruction, on every seed (−4.8 to −6.5 dB of held-out
#   PSNR); part isolation suffers on one seed (−0.16) and little on two (−0.05, −0.01).
#
# The cell below reads the same verdicts from the committed file, so that they follow it when the sweep is re-made.

# %%
if res is not None and "seeds" in res:
    for pair, claim, key, sign in (("low-moderate", "low variance groups more channels", "grouped_channels", 1),
                                   ("low-moderate", "low variance isolates parts worse", "part_miou", -1),
                                   ("high-moderate", "high variance reconstructs worse", "recon_psnr", -1)):
        diffs = res["paired_differences_per_seed"][pair][key]
        held = sum(sign * d > 0 for d in diffs)
        print(f"{claim:36s}: on {held} of {len(diffs)} seeds ({key} {pair}: {diffs})")

# ## Exercises
# 1. Add a variant with coupling 0.5: where does it fall between low and moderate?
# 2. Rerun the script with a fourth seed (`--seeds 3`): which differences survive?
