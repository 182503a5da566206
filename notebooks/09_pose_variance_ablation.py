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

# %%
path = RESULTS / "pose_variance.json"
if path.exists():
    res = json.loads(path.read_text())
    print("command:", res["command"], "| minutes per run:", res["minutes_per_run"], "| size:", res["size"], "| recipe:", res["recipe"])
    keys = ["part_miou", "grouped_channels", "split_parts", "disconnected_channels", "recon_psnr", "largest_share", "steps"]
    print(f"{'variant':>10}" + "".join(f"{k[:14]:>16}" for k in keys))
    for name, r in res["variants"].items():
        print(f"{name:>10}" + "".join(f"{r[k]:16.3f}" for k in keys))
    if (RESULTS / "pose_variance_weights.png").exists():
        fig, ax = plt.subplots(figsize=(7, 6.5))
        ax.imshow(mpimg.imread(RESULTS / "pose_variance_weights.png")); ax.set_axis_off()
        plt.show()
else:
    print(f"no committed results in {RESULTS}: run `python benchmarks/run_ablations.py --which pose`")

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
for name, r in live["variants"].items():  # each variant trained on the poses it names, and its figures measured
    assert (r["alpha"], r["coupling"]) == tuple(run_ablations.POSE_VARIANTS[name].values()) and r["steps"] > 0, name
    assert math.isfinite(r["recon_mse"]) and r["recon_mse"] > 0 and r["channels_carrying_mass"] >= 1, name

# %% [markdown]
# ## Summary
# The table above answers the thesis's claim with numbers: compare the grouped channels of the
# low-variance run with the moderate one, and the reconstruction and mIoU of the high-variance run
# (does it "fail to converge"?). The committed results come from one seed and a short budget per run;
# treat differences smaller than a few hundredths of mIoU as noise.
#
# ## Exercises
# 1. Add a variant with coupling 0.5: where does it fall between low and moderate?
# 2. Rerun the script with another `--seed`: which differences survive?
