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
# # 10 · Choosing m, and component grouping (§3.4.1, §5.1.1, Fig. 5-1, Fig. 5-2)
#
# The thesis chooses m "qualitatively" and warns that too small an m groups components, sometimes
# disconnected ones (Fig. 5-1). In this notebook we will:
# 1. load the committed full-size sweep over m on the 15-part Dataset A: part mIoU, grouped
#    channels, channels that carry mass, unused channels, held-out reconstruction loss;
# 2. state a rule a person can apply without ground truth — the elbow of reconstruction loss against
#    m — and check it against the known m* = 15;
# 3. show the disconnected-components problem with the metric of the evaluation module;
# 4. rerun a small sweep live.

# %%
import json
import sys
from pathlib import Path

import deeprig_lite  # noqa: F401  (thread policy before torch)
import matplotlib.image as mpimg
import matplotlib.pyplot as plt

from deeprig_lite import characters, metrics, viz
from deeprig_lite.config import SMOKE

# %% [markdown]
# ## Configuration

# %%
RESULTS = Path("../results/ablations") if Path("../results/ablations").exists() else Path("results/ablations")
LIVE_MINUTES = 0.05 if SMOKE else 0.5  # budget of each live run
LIVE_MS = [5, 15] if SMOKE else [5, 10, 15]  # the live sweep
LIVE_OUT = viz.fig_dir() / "10_live"

# %% [markdown]
# ## 1-2. The committed sweep and the rule

# %%
path = RESULTS / "choosing_m.json"
if path.exists():
    res = json.loads(path.read_text())
    print("command:", res["command"], "| minutes per run:", res["minutes_per_run"], "| size:", res["size"])
    keys = ["part_miou", "grouped_channels", "channels_carrying_mass", "unused_channels", "disconnected_channels", "recon_mse"]
    print(f"{'':>6}" + "".join(f"{k[:16]:>18}" for k in keys))
    for name, r in res["variants"].items():
        print(f"{name:>6}" + "".join(f"{r[k]:18.4f}" for k in keys))
    print(f"\nrule: {res['rule']}\n-> chooses m = {res['chosen_m']}; the characters have m* = {res['true_m']} parts")
    for img in ("choosing_m_loss.png", "choosing_m_weights.png"):
        if (RESULTS / img).exists():
            fig, ax = plt.subplots(figsize=(8, 4.5))
            ax.imshow(mpimg.imread(RESULTS / img)); ax.set_axis_off()
            plt.show()
else:
    print(f"no committed results in {RESULTS}: run `python benchmarks/run_ablations.py --which m`")

# %% [markdown]
# ## 3. Disconnected components (Fig. 5-1), measured
#
# When one channel takes two parts that do not touch — both hands, say — its argmax region has two
# connected components. `metrics.part_metrics` counts such channels; here on idealised weights with
# the two hands merged by hand:

# %%
d = characters.generate(1, characters.CharacterConfig(size=64), seed=0)
w = characters.idealised_weights(d["parts"])[0]
merged = w.clone()
merged[5] += merged[8]  # left hand's channel takes the right hand
merged[8] = 0
for name, ww in (("idealised", w), ("both hands in one channel", merged)):
    r = metrics.part_metrics(ww, d["parts"][0], P=15)
    print(f"{name:28s}: disconnected channels {r['disconnected_channels']}, grouped {r['grouped_channels']}, mIoU {r['part_miou']:.3f}")
fig, axs = viz.image_grid([viz.colorize_weights(w, d["bind"][0, 3]), viz.colorize_weights(merged, d["bind"][0, 3])],
                          ["idealised", "two hands, one channel"], size=2.6)
plt.show()

# %% [markdown]
# ## 4. A small live sweep

# %%
sys.path.insert(0, str(Path("../benchmarks").resolve() if Path("../benchmarks").exists() else Path("benchmarks").resolve()))
import run_ablations  # noqa: E402

run_ablations.main(["--which", "m", "--ms", *map(str, LIVE_MS), "--minutes", str(LIVE_MINUTES), "--size", "32", "--held-out", "4",
                    "--out", str(LIVE_OUT)])
live = json.loads((LIVE_OUT / "choosing_m.json").read_text())
assert live["chosen_m"] in LIVE_MS
assert run_ablations.choose_m([5, 10, 15, 20], [1.0, 0.5, 0.3, 0.29]) == 15  # the rule on a clear elbow

# %% [markdown]
# ## Summary
# - The sweep turns Fig. 5-2's qualitative procedure into numbers; the elbow rule needs no ground
#   truth and is checked above against m* = 15.
# - Channels that take disconnected parts are counted by `disconnected_channels`.
#
# ## Exercises
# 1. Use "channels carrying mass at a large m" as the rule instead: what does it give here?
# 2. Which parts get grouped at m = 5? (Look at `per_part_iou` in `metrics.evaluate_weights`.)
