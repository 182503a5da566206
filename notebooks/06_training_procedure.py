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
# # 06 · Training (§3.4, §4.1-4.2, Fig. 4-1, 4-2, 4-5, 4-6)
#
# In this notebook we will:
# 1. train Network A and Network B together through the Eq. 3.2 renderer with the thesis's
#    methodology (Adam, learning rate 2.2e-4, batch 8, L2 loss) — the `thesis` recipe;
# 2. do it twice, side by side: on a fixed set of ~500 samples, as the thesis did, and on a stream of
#    fresh characters — and measure the overfitting the thesis reports as the train/test gap;
# 3. look at what the thesis shows: the output images per epoch (Fig. 4-1), the loss curves
#    (Fig. 4-2), and the weights after one and after many epochs (Fig. 4-5/4-6), with the part
#    metrics the thesis does not report.
#
# The same runs from a shell: `deeprig-lite train --stream --out runs/stream --max-minutes 10`.

# %%
import json
import shutil
from pathlib import Path

import deeprig_lite  # noqa: F401  (thread policy before torch)
import matplotlib.image as mpimg
import matplotlib.pyplot as plt
import torch

from deeprig_lite import characters, metrics, procedure, recipes, runs, training, viz
from deeprig_lite.config import SMOKE

# %% [markdown]
# ## Configuration

# %%
S = 32 if SMOKE else 64  # image side
M = 15  # weight channels
N_FIXED = 24 if SMOKE else 500  # samples in the fixed dataset (the thesis: ~500)
MINUTES = 0.15 if SMOKE else 8.0  # training budget of each run
STEPS_PER_EPOCH = 5 if SMOKE else 50  # streaming "epoch"
OUT = viz.fig_dir() / "06_runs"  # run directories
SEED = 0

# %% [markdown]
# ## 1. A fixed dataset, and a stream
#
# The fixed run makes epochs over a file of `N_FIXED` samples with a 10 % test split; the
# streaming run draws fresh characters every batch (an epoch is `STEPS_PER_EPOCH` steps) and tests
# on characters it never trains on. Both stop cleanly at the time budget with a checkpoint.

# %%
data_file = OUT / "dataset_a_fixed.npz"
characters.make_dataset_a(data_file, N_FIXED, characters.CharacterConfig(size=S), seed=SEED, force=True, quiet=True)
trained = {}
for name, kw in {"fixed": dict(data=str(data_file)), "stream": dict(steps_per_epoch=STEPS_PER_EPOCH)}.items():
    cfg = recipes.TrainConfig(recipe="thesis", size=S, m=M, epochs=100_000, max_minutes=MINUTES, seed=SEED, **kw)
    run_dir = OUT / name
    if run_dir.exists():
        shutil.rmtree(run_dir)
    trained[name] = training.train(cfg, run_dir, quiet=True)
    h = trained[name]["history"][-1]
    print(f"{name:6s}: {trained[name]['step']} steps in {h['seconds']:.0f} s; train {h['train_loss']:.5f}, test {h['test_loss']:.5f} "
          f"(gap {h['test_loss'] - h['train_loss']:+.5f}); part mIoU {h['part_miou']:.3f}, largest channel {h['collapse']:.2f}")

# %% [markdown]
# ## 2. Loss curves (Fig. 4-2)
#
# Train (blue) and test (orange) loss per epoch. The thesis saw them diverge on its ~500 samples
# and concluded its networks overfit; with a stream every training batch is new, so the two
# curves measure the same thing.

# %%
fig, axs = plt.subplots(1, 2, figsize=(10, 3.2))
for ax, name in zip(axs, trained):
    hist = trained[name]["history"]
    ax.plot([h["epoch"] for h in hist], [h["train_loss"] for h in hist], color="tab:blue", label="train")
    ax.plot([h["epoch"] for h in hist], [h["test_loss"] for h in hist], color="tab:orange", label="test")
    ax.set_title(f"{name}: loss per epoch"); ax.set_xlabel("epoch"); ax.set_ylabel("L2"); ax.legend()
viz.savefig(fig, "06_loss_curves")
plt.show()
# check: the loss of the last steps is below the first steps' (training learns), and the history's last test loss is the
# held-out L2 of the rig the run keeps, computed again here through Procedure A (the record is the library's own figure)
for name in trained:
    steps = [json.loads(line)["loss"] for line in (OUT / name / "steps.jsonl").read_text().splitlines()]
    k = max(1, min(10, len(steps) // 4))
    assert sum(steps[-k:]) / k < sum(steps[:k]) / k, name
    test = training.Batches(runs.read_config(OUT / name)).test  # the run's own held-out set, made again
    stack = torch.cat([test["bind"][:, None], test["targets"]], 1)
    with torch.no_grad():
        again = procedure.l2(trained[name]["rig"].eval().procedure(stack).output, stack[:, 1:]).item()
    last = [h for h in trained[name]["history"] if "test_loss" in h][-1]["test_loss"]
    assert abs(again - last) < 1e-5 * max(1.0, last), (name, again, last)
for name in trained:
    hist = trained[name]["history"]
    gap = [h["test_loss"] - h["train_loss"] for h in hist]
    print(f"{name:6s}: train/test gap at the last epoch {gap[-1]:+.5f}, mean over the last third {sum(gap[-max(1, len(gap) // 3):]) / max(1, len(gap) // 3):+.5f}")

# %% [markdown]
# ## 3. Output images per epoch (Fig. 4-1)
#
# At an epoch's end the trainer runs Procedure A on a held-out sample and saves bind, targets,
# output stack and colourised weights to `snapshots/` — after the first epoch, then at most every
# `training.PLOT_EVERY_S` seconds (as it redraws `loss.png`; a snapshot costs about half a second),
# and at the run's end.

# %%
snaps = sorted((OUT / "stream" / "snapshots").glob("epoch_*.png"))
show = [snaps[0], snaps[len(snaps) // 2], snaps[-1]] if len(snaps) >= 3 else snaps
fig, axs = plt.subplots(len(show), 1, figsize=(9, 3.6 * len(show)))
for ax, p in zip(list(axs) if len(show) > 1 else [axs], show):
    ax.imshow(mpimg.imread(p)); ax.set_axis_off(); ax.set_title(p.stem)
plt.show()

# %% [markdown]
# ## 4. Weights after one epoch and after many (Fig. 4-5 / 4-6)
#
# One epoch in, the weights are near uniform (the thesis raised the exposure to see anything);
# later, channels take parts. We resume a short run for one epoch to get the "after 1 epoch"
# weights — resuming from a checkpoint reproduces an uninterrupted run exactly.

# %%
shutil.rmtree(OUT / "one_epoch", ignore_errors=True)  # never an earlier execution's (another size or budget)
one = training.train(recipes.TrainConfig(recipe="thesis", size=S, m=M, epochs=1, steps_per_epoch=STEPS_PER_EPOCH, seed=SEED),
                     OUT / "one_epoch", quiet=True)
held = characters.generate(4, characters.CharacterConfig(size=S), seed=4242)
w1 = metrics.learned_weights(one["rig"], held["bind"])
wn = metrics.learned_weights(trained["stream"]["rig"], held["bind"])
fig, axs = plt.subplots(3, 4, figsize=(8, 6.4))
for i in range(4):  # each channel coloured as the part it is matched to, grey where it is matched to none
    viz.show(axs[0, i], viz.colorize_weights(w1[i] ** 0.5, held["bind"][i, 3], viz.matched_palette(w1[i], held["parts"][i])[0]),
             "after 1 epoch (exposure up)" if i == 0 else None)
    viz.weights_and_parts(axs[1, i], axs[2, i], wn[i], held["parts"][i], held["bind"][i, 3],
                          titles=("after training", "ground-truth parts") if i == 0 else (None, None))
viz.savefig(fig, "06_weights_epochs")
plt.show()
for label, w in (("after 1 epoch", w1), ("after training", wn)):
    r = metrics.evaluate_weights(w, held, poses=0)
    print(f"{label:15s}: part mIoU {r['part_miou']:.3f}, grouped channels {r['grouped_channels']:.1f}, "
          f"influences per pixel {r['influences']:.1f}")

# %% [markdown]
# ## 5. What the history holds
#
# Every evaluated epoch's record in `history.jsonl` (under a time budget at most one every `training.EVAL_EVERY_S`
# = 15 s, its train loss the mean since the last record): losses, the collapse metric (the largest channel's share
# of the character's weight mass, and the channels holding ≥ 2 % of it) and the part metrics.

# %%
print(json.dumps(trained["stream"]["history"][-1], indent=1))
print("run directory:", sorted(p.name for p in Path(trained["stream"]["run_dir"]).iterdir()))

# %% [markdown]
# Training on Dataset B (real footage, Fig. 4-3/4-4/4-7) uses the same trainer with a Dataset B
# file: `deeprig-lite train --data dataset_b.npz --out runs/b --m 10` (notebook 03 makes the file).
#
# ## 6. The thesis's recipe, then ours, one addition at a time
#
# `recipes.LADDER` climbs from the `thesis` recipe to `parts` (our default) one addition at a time, each rung keeping
# the ones before it: the keypoint Network B, the normalized composite, superpixel pooling, the 32² curriculum,
# re-seeding, the moving average of the weights, the events after training with the band's re-cut. The last rung is the
# `parts` recipe (`recipes.ladder` checks). Every rung trains on the same stream for the same time and is measured on
# the same held-out characters; the weights are coloured as the parts they are matched to (grey: none).

# %%
LADDER_MINUTES = 0.05 if SMOKE else 1.5
ladder_held = characters.generate(8 if SMOKE else 32, characters.CharacterConfig(size=S), seed=515_151)
climb = {}
for k, (name, cfg) in enumerate(recipes.ladder(size=S, m=M, epochs=1_000_000, max_minutes=LADDER_MINUTES, seed=SEED, snapshot=False)):
    shutil.rmtree(OUT / f"ladder_{k}", ignore_errors=True)
    r = training.train(cfg, OUT / f"ladder_{k}", quiet=True)
    with torch.no_grad():
        out = r["rig"].eval().procedure(training.stack_of(ladder_held))
    ev = metrics.evaluate_weights(out.weights, ladder_held, poses=0)
    climb[name] = dict(steps=r["step"], part_miou=ev["part_miou"], grouped=ev["grouped_channels"],
                       psnr=metrics.reconstruction(out.output, ladder_held["targets"])["psnr"], weights=out.weights[0])
print(f"{LADDER_MINUTES:g} min each, {S}², {len(ladder_held['bind'])} held-out characters")
print(f"{'rung':46s} {'steps':>6s} {'part mIoU':>9s} {'grouped':>8s} {'recon PSNR':>10s}")
for name, c in climb.items():
    print(f"{name:46s} {c['steps']:6d} {c['part_miou']:9.3f} {c['grouped']:8.2f} {c['psnr']:9.2f} dB")
fig, axs = plt.subplots(1, len(climb) + 1, figsize=(1.9 * (len(climb) + 1), 2.6))
for ax, (name, c) in zip(axs, climb.items()):
    viz.show(ax, viz.colorize_weights(c["weights"], ladder_held["bind"][0, 3],
                                      viz.matched_palette(c["weights"], ladder_held["parts"][0])[0]), name.replace("+ ", "+\n"))
viz.show(axs[-1], viz.colorize_parts(ladder_held["parts"][0], ladder_held["bind"][0, 3]), "ground truth")
viz.savefig(fig, "06_thesis_to_parts")
plt.show()

# %% [markdown]
# A check cell: the first rung is the thesis's recipe and the last is ours, and every rung trained and was measured.

# %%
names = [n for n, _ in recipes.LADDER]
assert list(climb) == names and all(c["steps"] > 0 for c in climb.values())
rungs = recipes.ladder(size=S)
assert rungs[0][1].b_design == "regress" and rungs[-1][1].a_segments > 0 and rungs[-1][1].events.splits > 0

# %% [markdown]
# The same ladder at full size, from `results/ablations/thesis_to_parts.json` (`python benchmarks/run_ablations.py
# --which ladder`; one draw per rung: a run's figure moves by ±0.05–0.07 between draws, `results/rig_quality.md` round 17):

# %%
saved = Path(deeprig_lite.__file__).resolve().parent.parent / "results" / "ablations" / "thesis_to_parts.json"
if saved.exists():
    full = json.loads(saved.read_text())
    print(f"commit {full['commit']}, {full['minutes_per_run']:g} min each at {full['size']}², {full['held_out']} held-out "
          f"characters, {full['threads']} threads")
    for name, v in full["variants"].items():
        print(f"{name:46s} {v['steps']:6d} steps, part mIoU {v['part_miou']:.3f}, grouped {v['grouped_channels']:.2f}, "
              f"recon PSNR {v['recon_psnr']:.2f} dB")

# %% [markdown]
# ## Summary
# - The `thesis` recipe trains both networks end to end through Eq. 3.2; runs are resumable and
#   stop cleanly at a budget.
# - The train/test gap of the fixed ~500-sample run against the streaming run, measured above, is
#   the overfitting the thesis reports (a stream has no fixed training set to overfit).
# - Within minutes on a CPU the thesis recipe gives weights that group parts coarsely; the part
#   mIoU above measures how far that is from isolating body parts (see `results/rig_quality.md`
#   for what it takes to get further).
# - Section 6 climbs from the thesis's recipe to ours one addition at a time at one budget: the table says what each
#   addition changed in this run, the saved one what it changed at full size.
#
# ## Exercises
# 1. Train the fixed run for longer: when does the test loss stop falling while the train loss
#    still does?
# 2. Compare `--regularizer identity` with the default: does the part mIoU move?
# 3. Kill a run with Ctrl-C half-way and `--resume` it. Compare `steps.jsonl` with an
#    uninterrupted run.
