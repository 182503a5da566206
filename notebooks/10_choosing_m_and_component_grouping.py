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
MOTION_SAMPLES = 12 if SMOKE else 48  # section 5: samples (of 4 poses each) of one character

# %% [markdown]
# ## 1-2. The committed sweep and the rule

# %%
path = RESULTS / "choosing_m.json"
res = json.loads(path.read_text()) if path.exists() else None
if res is not None and "seeds" in res:
    print(f"commit {res['commit']} | recipe {res['recipe']} | {res['minutes_per_run']} min per run | {res['size']}² | seeds "
          f"{res['seeds']} | {res['held_out']} held-out characters | {res['wall_minutes']} min wall")
    keys = ["part_miou", "clothed_part_miou", "grouped_channels", "channels_carrying_mass", "unused_channels", "recon_mse"]
    print(f"{'':>6}" + "".join(f"{k[:17]:>26}" for k in keys))
    for name, v in res["variants"].items():  # mean (min-max over the seeds)
        print(f"{name:>6}" + "".join(f"{v['mean'][k]:>10.4f} ({v['min'][k]:.4f}-{v['max'][k]:.4f})" for k in keys))
    print(f"\nthe elbow rule: {res['rule']}\n  -> on the mean losses m = {res['chosen_m']}; seed by seed {res['chosen_m_per_seed']}")
    print(f"the mass rule: {res['mass_rule']}\n  -> seed by seed {res['mass_rule_per_seed']}")
    print(f"the best held-out part mIoU: m = {res['best_m_by_part_miou']}; the characters have m* = {res['true_m']} parts")
    for img in ("choosing_m_loss.png", "choosing_m_weights.png"):
        if (RESULTS / img).exists():
            fig, ax = plt.subplots(figsize=(8, 4.5))
            ax.imshow(mpimg.imread(RESULTS / img)); ax.set_axis_off()
            plt.show()
else:
    print(f"no committed multi-seed results in {RESULTS}: run `python benchmarks/run_ablations.py --which m --seeds 0 1 2`")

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
# the m the script reports is its rule applied to the losses it recorded (not merely one of the m it tried)
assert live["chosen_m"] == run_ablations.choose_m(LIVE_MS, [live["variants"][f"m={m}"]["mean"]["recon_mse"] for m in LIVE_MS])
assert live["mass_rule_per_seed"]["0"] == round(live["variants"][f"m={LIVE_MS[-1]}"]["seeds"]["0"]["channels_carrying_mass"])
assert run_ablations.choose_m([5, 10, 15, 20], [1.0, 0.5, 0.3, 0.29]) == 15  # the rule on a clear elbow

# %% [markdown]
# ## 5. Grouping by motion (`grouping`, our addition)
# What moves together belongs together. Under channel j's transform for target t, bind pixel p lands at `T_tj p`; where
# j is p's part, the target shows there what the bind image shows at p. `grouping.residuals` measures
# `|bind(p) − target_t(T_tj p)|²` for every pixel, pose and channel. Here one character painted in **one colour** (colour
# says nothing of its parts), with the true transforms.

# %%
import torch  # noqa: E402

from deeprig_lite import grouping, procedure, transforms  # noqa: E402

one = characters.generate(MOTION_SAMPLES, characters.CharacterConfig(size=64, n=4, paint="mono"), seed=3, same_character=True)
bind, targets, tinv = one["bind"][:1], one["targets"], transforms.invert(one["target_transforms"])

# check: one pixel's residuals under every channel's transform, by hand (pixel centres at integers; bilinear, zero outside)
e = grouping.residuals(bind, targets[:1], tinv[:1])  # (1, n, 15, S, S)
ys, xs = (one["parts"][0] == 3).nonzero(as_tuple=True)  # the left upper arm
y, x = int(ys[len(ys) // 2]), int(xs[len(xs) // 2])
img = torch.nn.functional.pad(targets[0, 0], (1, 2, 1, 2))  # target 0, zero outside (indices shifted by 1)
by_hand = []
for j in range(15):
    T = one["target_transforms"][0, 0, j]  # bind -> target 0, bone j
    qx, qy = (T[:, :2] @ torch.tensor([x, y], dtype=torch.float32) + T[:, 2]).tolist()
    x0, y0 = int(qx // 1), int(qy // 1)
    fx, fy = qx - x0, qy - y0
    sample = sum(wt * img[:, y0 + 1 + dy, x0 + 1 + dx] if 0 <= y0 + 1 + dy < img.shape[1] and 0 <= x0 + 1 + dx < img.shape[2] else 0
                 for dx, dy, wt in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)))
    by_hand.append(float(((sample - bind[0, :, y, x]) ** 2).sum()))
torch.testing.assert_close(torch.tensor(by_hand), e[0, 0, :, y, x], rtol=1e-4, atol=1e-6)
print(f"pixel ({x}, {y}) of the left upper arm in target 0: its own bone's transform {by_hand[3]:.5f}, the worst "
      f"(bone {max(range(15), key=by_hand.__getitem__)}) {max(by_hand):.5f}")

# every pose's residuals added up: the channel whose motion explains each pixel best
r = grouping.residuals(bind, targets, tinv).sum((0, 1))  # (15, S, S)
best = r.argmin(0)
fg = one["parts"][0] >= 0
agree = float((best[fg] == one["parts"][0][fg]).float().mean())
print(f"{len(targets) * 4} poses: {agree:.0%} of the pixels are explained best by their own part's motion")
assert agree > 0.8  # (0.91 here) the misses: pixels near joints, and inside one colour where several motions fit alike
fig, axs = viz.image_grid([viz.to_display(bind[0]), viz.colorize_parts(one["parts"][0], bind[0, 3]),
                           viz.colorize_parts(torch.where(fg, best, -1), bind[0, 3])],
                          ["bind (one colour)", "true parts", "best motion per pixel"], size=2.6)
plt.show()

# %% [markdown]
# One pixel alone hardly fixes a motion. With a trained rig the transforms are moreover its channels', not the parts': a
# rig that gave the forearm to the upper arm's channel (one sleeve over both) has one compromise transform for both, and
# none that follows the forearm. `grouping.motion_clusters` groups from the bottom up: every channel is cut into
# fragments of ~18 pixels by position alone, each fragment's motion is fitted on its own through the renderer, and the
# fragments are merged back into m channels (Ward's criterion over touching fragments) by how much worse each fits under
# the other's motion. The merged channel's fragments on the forearm fit the forearm's motion, so they come apart from the
# upper arm's. Below: the true labels with the forearm merged into the upper arm and channel 4's transforms the upper
# arm's.

# %%
merged = one["parts"][:1].clone()
merged[one["parts"][:1] == 4] = 3  # the left forearm held by the upper arm's channel
merged = merged.clamp_min(0)
start = tinv[:12].clone()
start[:, :, 4] = start[:, :, 3]  # channel 4 moves as the upper arm does: nothing tells the forearm's motion
forearm = one["parts"][0] == 4
clustered, corigin = grouping.motion_clusters(bind, merged, start, targets[:12], 15, generator=torch.Generator().manual_seed(0))
upper = int(clustered[0][one["parts"][0] == 3].mode().values)
away = float((clustered[0][forearm] != upper).float().mean())
print(f"the forearm's pixels out of the upper arm's channel after the clustering: {away:.0%} "
      f"(their channel starts from channel {int(corigin[int(clustered[0][forearm].mode().values)])}'s motion)")
assert away > 0.5  # (merged: 0) the merged channel came apart where its fragments' motions differ
fig, axs = viz.image_grid([viz.colorize_parts(one["parts"][0], bind[0, 3])]
                          + [viz.colorize_weights(procedure.one_hot(lab, 15)[0], bind[0, 3],
                                                  viz.matched_palette(procedure.one_hot(lab, 15)[0], one["parts"][0])[0])
                             for lab in (merged, clustered)], ["true parts", "forearm merged", "motion clusters"], size=2.6)
plt.show()

# %% [markdown]
# It always ends with exactly m channels, so where two true parts move almost alike it may merge them and keep a fragment
# across a joint apart. A per-character run's motion event (`grouping.after_training`) runs it three times, each round
# from the last one's channels, and keeps the regrouped labels only where they explain poses they were not made on better
# than the rig's own, each pixel judged in the bind image by where its own channel's transform takes it
# (`grouping.motion_fit`; round 30: the rendered picture's error ranked the true parts below trained rigs' own labels).
# On ten trained rigs three rounds took part mIoU from 0.50 to 0.71 (results/rig_quality.md, round 34).

# %%
# the event's judge, in the bind image: with the true transforms, the true parts explain the poses best
fits = {name: grouping.motion_fit(bind, lab, tinv[:12], targets[:12], 15, steps=0)
        for name, lab in (("true parts", one["parts"][:1].clamp_min(0)), ("forearm merged", merged))}
print("motion_fit (x 1e3):", {k: round(v * 1e3, 2) for k, v in fits.items()})
assert fits["true parts"] < 0.8 * fits["forearm merged"]

# %% [markdown]
# ## Summary
# - The sweep turns Fig. 5-2's qualitative procedure into numbers. In the committed one (commit `91d438d`, three seeds,
#   5 minutes a run, results/ablations/README.md) part mIoU peaks at m = m* = 15 on every seed (0.90, against 0.50 at
#   m = 10 and 0.78 at m = 20).
# - **Both rules without ground truth get m wrong.** The elbow of the reconstruction loss picks m = 10 on every seed: ten
#   channels that group parts reconstruct the poses as well as fifteen that isolate them (4.76 against 4.55 × 10⁻³). The
#   count of channels carrying mass at m = 20 gives 16–19: the events after training give every spare channel a share.
#   The loss does not see the parts, so a person should take m from the skeleton they want.
# - Above the part count the spare channels split real parts: 3.2 split parts per character at m = 20, 0.6 at m = 15.
# - Channels that take disconnected parts are counted by `disconnected_channels`.
# - Motion groups pixels without colour: a pixel belongs with the channel whose motion brings the target's colour back
#   (section 5); a channel that holds two parts is regrouped from fragments by their own motions
#   (`grouping.motion_clusters`), kept where it fits the character's motion better.
#
# ## Exercises
# 1. Rerun the sweep with m = 13 and 17 (`--ms 5 10 13 15 17 20`): does the elbow move, does part mIoU peak at 15?
# 2. Which parts get grouped at m = 5? (Look at `per_part_iou` in `metrics.evaluate_weights`.)
