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
# # 07 · Staggered training and the mask collapse (§3.4.2, Fig. 3-15)
#
# In this notebook we will:
# 1. train with masking enabled (§3.3.2: Network A's extra mask head, characters over a background)
#    with and without locking the mask head for the first k epochs, and follow the **collapse
#    metric** — the largest channel's share of the character's weight mass (1.0 = one channel
#    holds everything, the failure of Fig. 3-15) — epoch by epoch;
# 2. draw the outputs the thesis describes for the collapse: the bind image, barely moved;
# 3. lock Network B for the first h epochs, as §3.4.2 suggests for low pose variance, and measure
#    what it changes;
# 4. meet the other collapse, of single channels: a channel that holds no pixels gets no gradient and
#    stays dead — and restart dead channels as splits of another channel, chosen by the error it is
#    blamed for or by what splitting it would gain (our addition).
#
# The thesis reports the collapse qualitatively; here it is a number, whatever it turns out to be.

# %%
import json
import shutil
from pathlib import Path

import deeprig_lite  # noqa: F401  (thread policy before torch)
import matplotlib.pyplot as plt
import torch

from deeprig_lite import characters, metrics, recipes, refinement, reseeding, training, viz
from deeprig_lite.config import SMOKE

# %% [markdown]
# ## Configuration

# %%
S = 32  # image side (small: several runs below)
M = 13  # weight channels (the thesis's Dataset A setting)
EPOCHS = 3 if SMOKE else 24  # epochs per run
STEPS_PER_EPOCH = 3 if SMOKE else 40  # streaming steps per epoch
LOCK_EPOCHS = 1 if SMOKE else 10  # k and h: the thesis locked the mask head for 10-20 epochs
BACKGROUND = "noise"  # characters over a background, so the mask has something to do
OUT = viz.fig_dir() / "07_runs"
SEED = 0


def run(name, **kw):
    d = OUT / name
    shutil.rmtree(d, ignore_errors=True)
    cfg = recipes.TrainConfig(recipe="thesis", size=S, m=M, epochs=EPOCHS, steps_per_epoch=STEPS_PER_EPOCH, seed=SEED,
                               background=BACKGROUND, snapshot=False, **kw)
    return training.train(cfg, d, quiet=True)


# %% [markdown]
# ## 1. Masking, with and without locking the mask head

# %%
runs = {"mask, unlocked": run("mask_free", mask=True),
        f"mask locked {LOCK_EPOCHS} epochs": run("mask_locked", mask=True, lock_mask_epochs=LOCK_EPOCHS)}
fig, axs = plt.subplots(1, 2, figsize=(10, 3.2))
for name, r in runs.items():
    hist = r["history"]
    axs[0].plot([h["epoch"] for h in hist], [h["collapse"] for h in hist], marker=".", label=name)
    axs[1].plot([h["epoch"] for h in hist], [h["test_loss"] for h in hist], marker=".", label=name)
axs[0].set_title("largest channel's share of the weight mass"); axs[0].set_xlabel("epoch"); axs[0].set_ylim(0, 1.05)
axs[1].set_title("test loss (L2)"); axs[1].set_xlabel("epoch")
for ax in axs:
    ax.legend(fontsize=8)
viz.savefig(fig, "07_collapse_curves")
plt.show()
print(f"{'run':>24} {'final share':>12} {'max share':>10} {'channels >= 2 %':>16} {'test loss':>10} {'part mIoU':>10}")
for name, r in runs.items():
    h = r["history"]
    print(f"{name:>24} {h[-1]['collapse']:12.3f} {max(x['collapse'] for x in h):10.3f} {h[-1]['channels_2pct']:16.1f} "
          f"{h[-1]['test_loss']:10.5f} {h[-1]['part_miou']:10.3f}")

# %% [markdown]
# ## 2. What a collapsed rig outputs (Fig. 3-15)
#
# When one channel holds the whole character, every output is the bind image moved by that one
# channel's transform. We draw the held-out outputs of the run with the highest collapse metric.

# %%
worst = max(runs, key=lambda k: runs[k]["history"][-1]["collapse"])
rig = runs[worst]["rig"]

test = characters.generate(1, characters.CharacterConfig(size=S, background=BACKGROUND), seed=5)
stack = torch.cat([test["bind"][:, None], test["targets"]], 1)
with torch.no_grad():
    out = rig.procedure(stack)
imgs = [stack[0, 0], viz.colorize_weights(out.weights[0]), out.mask[0]] + [stack[0, k + 1] for k in range(4)] + [out.output[0, k] for k in range(4)]
titles = ["bind", "weights", "mask"] + [f"target {k + 1}" for k in range(4)] + [f"output {k + 1}" for k in range(4)]
fig, axs = viz.image_grid(imgs, titles, ncols=4, size=2.0, suptitle=f"{worst}: largest channel share {runs[worst]['history'][-1]['collapse']:.2f}")
plt.show()

# %% [markdown]
# ## 3. Locking Network B for the first h epochs
#
# §3.4.2: with Network B locked, its random initial transforms stay fixed while Network A learns,
# which "may force the system to utilize static, non-uniform transforms". Without a background:

# %%
BACKGROUND = "none"
runs_b = {"B free": run("b_free"), f"B locked {LOCK_EPOCHS} epochs": run("b_locked", lock_b_epochs=LOCK_EPOCHS)}
fig, ax = plt.subplots(figsize=(5, 3))
for name, r in runs_b.items():
    hist = r["history"]
    ax.plot([h["epoch"] for h in hist], [h["part_miou"] for h in hist], marker=".", label=name)
ax.axvline(LOCK_EPOCHS + 0.5, color="k", lw=0.5, ls="--")
ax.set_xlabel("epoch"); ax.set_ylabel("held-out part mIoU"); ax.legend(fontsize=8)
plt.show()
for name, r in runs_b.items():
    h = r["history"][-1]
    print(f"{name:>18}: part mIoU {h['part_miou']:.3f}, grouped {h['grouped_channels']:.1f}, largest channel {h['collapse']:.2f}, test loss {h['test_loss']:.5f}")

# %%
# check the library's staggered training: a run that stops when its lock ends has Network B exactly as it was made (the
# same seed builds the same networks), while Network A has trained
from deeprig_lite.model import RigModel  # noqa: E402
from deeprig_lite.runs import read_config  # noqa: E402

lock_dir = OUT / "b_lock_only"
shutil.rmtree(lock_dir, ignore_errors=True)
locked = training.train(recipes.TrainConfig(recipe="thesis", size=S, m=M, epochs=LOCK_EPOCHS, steps_per_epoch=STEPS_PER_EPOCH, seed=SEED,
                                            background=BACKGROUND, snapshot=False, lock_b_epochs=LOCK_EPOCHS), lock_dir, quiet=True)
torch.manual_seed(SEED)
fresh = RigModel(read_config(lock_dir), in_channels=4)
trained_state = torch.load(lock_dir / "checkpoints" / "last.pt", weights_only=False)["model"]
for k, v in fresh.state_dict().items():
    if k.startswith("net_b."):
        assert torch.equal(trained_state[k], v), k
assert any(not torch.equal(trained_state[k], v) for k, v in fresh.state_dict().items() if k.startswith("net_a."))
print(f"after {locked['step']} locked steps: Network B as made, Network A trained")

# %% [markdown]
# ## 4. Dead channels, and re-seeding them: one worked example
#
# Softmax channels compete for pixels. A channel that loses all of them gets no gradient from the
# reconstruction (nothing it moves is visible), so it stays dead, and the parts it could have held
# stay grouped with their neighbours. `reseed.every` restarts dead channels every so many steps as
# a noisy copy of a live channel — the "split" move of k-means. The recipe calls a channel dead when
# it wins (argmax) less than 1 % of the character's pixels (`reseeding.channel_shares`): with Network
# A's logits pooled over superpixels a channel can keep a soft share of a large superpixel without
# winning any of it. Every number below is computed here; what each step buys at full size, and the
# round of `results/rig_quality.md` that measured it, is that file's summary page. Two runs of the
# `parts` recipe, without and with re-seeding:

# %%
RESEED = 3 if SMOKE else 50  # steps between re-seedings


def run_parts(name, **kw):
    d = OUT / name
    shutil.rmtree(d, ignore_errors=True)
    # the recipe's events after training are shown on their own at the end of this section
    cfg = recipes.TrainConfig(recipe="parts", size=S, m=15, epochs=EPOCHS, steps_per_epoch=STEPS_PER_EPOCH, seed=SEED,
                              snapshot=False, events=recipes.Events(splits=0, recuts=0), **kw)
    return training.train(cfg, d, quiet=True)


# (trial=0: the split trials are shown on their own below)
runs_r = {"no re-seeding": run_parts("parts_plain", reseed=recipes.Reseeding(every=0)),
          f"re-seed every {RESEED} steps": run_parts("parts_reseed", reseed=recipes.Reseeding(every=RESEED, trial=0))}
held = characters.generate(16, characters.CharacterConfig(size=S), seed=4242)
fig, ax = plt.subplots(figsize=(5, 3))
for name, r in runs_r.items():
    hist = r["history"]
    ax.plot([h["epoch"] for h in hist], [h["channels_2pct"] for h in hist], marker=".", label=name)
    w = metrics.learned_weights(r["rig"], held["bind"])
    ev = metrics.evaluate_weights(w, held, poses=0)
    events = sum(1 for line in (Path(r["run_dir"]) / "steps.jsonl").read_text().splitlines() if "reseeded" in line)
    print(f"{name:>24}: held-out part mIoU {ev['part_miou']:.3f}, unused channels {ev['unused_channels']:.1f} of 15, "
          f"grouped {ev['grouped_channels']:.1f}, re-seeding events {events}")
ax.set_xlabel("epoch"); ax.set_ylabel("channels holding >= 2 %"); ax.legend(fontsize=8)
viz.savefig(fig, "07_reseeding")
plt.show()

# %% [markdown]
# A copy that shares its source's pixels can lose all of them again before the next re-seeding.
# `reseed.teach` gives the copy its own half from the start: the source's region is cut across its
# principal axis at its centroid (`reseeding.split_targets`: the half farther from the character's
# centre, a limb's distal end, goes to the copy), and a few Adam steps train the copy's row of Network
# A's output layer alone towards it (`reseeding.teach_split`), so no other channel's row changes (the
# copy can still rise above them outside its source's region: the cell counts those pixels). On the
# trained rig above, with its smallest channel taken as dead, untaught and taught:

# %%
import copy

from deeprig_lite import procedure

rig0 = runs_r[f"re-seed every {RESEED} steps"]["rig"]
stack = torch.cat([held["bind"][:8, None], held["targets"][:8]], 1)  # (8, n+1, C, S, S)
with torch.no_grad():
    out = rig0.procedure(stack)
share, blame = reseeding.channel_fit(out, stack)
fg = procedure.bind_foreground(stack)  # (8, 1, S, S)
for teach in (0, 10):
    rig = copy.deepcopy(rig0)
    opt = torch.optim.Adam(rig.parameters(), lr=1e-3)
    pairs = reseeding.reseed_dead_channels(rig, opt, share, blame, min_share=float(share.min()) + 1e-6, max_new=1)
    (new, src), = pairs
    target, where = reseeding.split_targets(out.weights, fg, pairs)  # (8, S, S) labels, and the source's pixels
    if teach:
        reseeding.teach_split(rig.net_a, stack[:, 0], target, where, [new], steps=teach)
    with torch.no_grad():
        lab = rig.net_a(stack[:, 0]).argmax(1)  # (8, S, S)
    far, near = (target == new) & where, (target == src) & where
    others = (fg[:, 0] > 0.5) & ~where
    print(f"taught {teach:>2} steps: channel {new} (copy of {src}) wins {float((lab[far] == new).float().mean()):.2f} of its half, "
          f"{float((lab[near] == new).float().mean()):.2f} of the source's half; other pixels re-labelled "
          f"{float((lab[others] != out.weights.argmax(1)[others]).float().mean()):.3f}")

# %% [markdown]
# Untaught, one of the two copies usually takes the whole region and the other is dead again at the next
# count; taught, each starts on its half (the lines above say what happened on this run).
#
# Which channel to split? The blamed error (`reseeding.channel_fit`: the reconstruction error each
# channel's moved layer covers) favours large channels: a chest carries more error than a hand because
# it covers more pixels. Split-and-merge EM ranks split candidates by how much the split would gain
# (Ueda et al. 2000): `reseeding.split_gains` cuts each channel as `split_targets` would, gives its far
# half a transform of its own, refines the two transforms per sample through the renderer for a few
# steps (`procedure.refine_transforms`) and compares the error with the channel refined alone. A
# channel that holds a shin and its foot gains; one whose pixels all move alike gains nothing, however
# large it is. What the two rankings pick on the rig above, with the true parts each channel holds most of:

# %%
parts = held["parts"][:8]
lab = out.weights.argmax(1)  # (8, S, S)


def holds(j):  # the true parts that make up at least a quarter of channel j's pixels
    count = torch.bincount(parts[(lab == j) & (parts >= 0)], minlength=len(characters.PART_NAMES))
    return "+".join(characters.PART_NAMES[p] for p in torch.argsort(count, descending=True)[:2] if count[p] > 0.25 * count.sum()) or "-"


gain = reseeding.split_gains(out, stack, steps=5, samples=8, composite=rig0.composite)
for name, score in (("blamed error", blame), ("split gain", gain)):
    alive = [int(j) for j in torch.argsort(score, descending=True) if share[j] >= 0.01]
    print(f"{name:>12}: " + ", ".join(f"{j} ({holds(j)}, {float(score[j]):.3g})" for j in alive[:4]))

# %% [markdown]
# The `parts` recipe ranks its splits by gain and teaches the copy in the stream (`reseed.source="gain"`,
# `reseed.teach` 10); on one character's poses, where every event is at full size and the gains would
# cost steps, it ranks by blamed error.

# %% [markdown]
# A taught copy still moves like its source, so the pair is a near tie: one of the two often takes the
# whole region back within a few dozen steps. Split-and-merge EM keeps a move only if it pays;
# `reseed.trial` makes each event's splits a trial: half an interval later every copy and its source
# must still win `reseed.share` of the pixels, or the failed pair's channels (and the optimiser's state
# for them) go back to before the event (`reseeding.restore_channels`) and its source is not split again
# until a split is kept. Early in a run most splits fail, so the recipe judges them from half the run on
# (`reseed.trial_from` 0.5). The verdicts are in `steps.jsonl`:

# %%
r = run_parts("parts_trial", reseed=recipes.Reseeding(every=RESEED))  # the recipe's split trials
trials = [json.loads(line) for line in (Path(r["run_dir"]) / "steps.jsonl").read_text().splitlines() if "split_trial" in line]
for t in trials:
    v = t["split_trial"]
    print(f"step {t['step']}: " + ", ".join(f"copy {d} of {k} wins {a:.3f}, its source {b:.3f}"
                                            for (d, k), (a, b) in zip(v["pairs"], v["shares"]))
          + (" - kept" if v["kept"] else f" - only {v['undone']} undone" if v.get("undone") else " - undone"))
ev = metrics.evaluate_weights(metrics.learned_weights(r["rig"], held["bind"]), held, poses=0)
print(f"{len(trials)} events judged, {sum(t['split_trial']['kept'] for t in trials)} kept; held-out part mIoU {ev['part_miou']:.3f}, "
      f"grouped {ev['grouped_channels']:.1f}")

# %% [markdown]
# After training, the bind image says more than the gains. A channel that holds a shin and its foot
# holds two colours, one on each side of the boundary between them; a part, or one of two channels
# sharing a part, holds one. `refinement.colour_cuts` cuts each channel's region across its principal
# axis at 17 fractions, keeps the cut whose two sides differ most in colour (Otsu's between-class
# variance, n₁n₂/n² · |μ₁ − μ₂|²) and returns that contrast and each character's cut. Like the
# superpixels it needs parts that differ in colour (issue 36 measures what that costs on clothed and
# one-colour characters). On the rig above:

# %%
contrast, cut_at = refinement.colour_cuts(stack[:, 0], out.weights)  # (m,), (8, m)
alive = [int(j) for j in torch.argsort(contrast, descending=True) if share[j] >= 0.01]
print("colour contrast: " + ", ".join(f"{j} ({holds(j)}, {float(contrast[j]):.3g}, cut {float(cut_at[:, j].mean()):.2f})"
                                      for j in alive[:4]))

# %% [markdown]
# The recipe uses it after training (`events.splits` 3, the stream only): on fresh characters a dead
# channel is re-seeded as a copy of the channel with the largest contrast, and only the copy's row of
# Network A's output layer is taught the far side of each character's cut, on every pixel of the
# character; an event whose copy or source is left with less than 1 % of the pixels is undone. No
# training follows. On the trial run above:

# %%
rig_split = copy.deepcopy(r["rig"])
stacks = torch.cat([training.stack_of(characters.generate(8, characters.CharacterConfig(size=S), seed=9000 + k)) for k in range(4)])
made = refinement.final_splits(rig_split, stacks, events=3)
for name, rr in (("as trained", r["rig"]), ("after final_splits", rig_split)):
    ev = metrics.evaluate_weights(metrics.learned_weights(rr, held["bind"]), held, poses=0)
    print(f"{name:>18}: held-out part mIoU {ev['part_miou']:.3f}, grouped {ev['grouped_channels']:.2f}")
print("splits made (copy, source):", made or "none (no channel was dead)")

# %% [markdown]
# A split gives a spare channel to a channel that holds two parts; it cannot mend a boundary that fell
# inside a part (the foot's channel also holding the lower third of the shin).
# `refinement.recut_candidates` gives the union of two neighbouring channels the cut `colour_cuts` finds
# for it, each side to the channel that holds more of it, and ranks the pairs by how much more of one
# colour each channel is after the re-cut. The recipe re-cuts after its splits (`events.recuts` 12):
# the two channels' rows are taught the new labels on every pixel of the character; an event is undone
# if the layer cannot draw the new boundary or a channel is left with less than 1 % of the pixels; the
# splits run once more after the re-cuts. On the rig above:

# %%
rig_recut = copy.deepcopy(rig_split)
recut = refinement.final_recuts(rig_recut, stacks, events=12)
again = refinement.final_splits(rig_recut, stacks, events=3) if recut else []
for name, rr in (("after final_splits", rig_split), ("after final_recuts", rig_recut)):
    ev = metrics.evaluate_weights(metrics.learned_weights(rr, held["bind"]), held, poses=0)
    print(f"{name:>18}: held-out part mIoU {ev['part_miou']:.3f}, grouped {ev['grouped_channels']:.2f}")
print("pairs re-cut:", recut or "none", "| then split (copy, source):", again or "none")

# %% [markdown]
# Some rigs end with no dead channel but a weak one (1–3 % of the pixels: two channels sharing a thigh,
# or scattered bits of several parts). With `dead_share` (the recipe's `events.weak_share`, 3 %) the
# final splits re-seed such a channel too, and keep the event only if the labels inside the character
# get more of one colour each (re-seeding a hand's own channel would fuse the hand into the forearm):

# %%
rig_weak = copy.deepcopy(rig_recut)
weak = refinement.final_splits(rig_weak, stacks, events=3, dead_share=0.03)
ev = metrics.evaluate_weights(metrics.learned_weights(rig_weak, held["bind"]), held, poses=0)
print(f"weak channels re-seeded (copy, source): {weak or 'none'}; held-out part mIoU {ev['part_miou']:.3f}, "
      f"grouped {ev['grouped_channels']:.2f}")

# %% [markdown]
# A rig can also end with every channel above 3 % and still two parts in one channel: then two other
# channels share one part, and their union is of one colour. With `merge_ratio` (the recipe's 1.5) an
# event with no dead or weak channel frees the smaller of the two neighbouring channels whose union is
# the most of one colour, where the most two-coloured channel's best cut is at least 1.5 times as unlike
# in colour, and keeps it under the same test. The trainer runs all these events in up to five rounds
# (`refinement.ROUNDS`), each on fresh characters, while a round changes the rig and the budget has room:

# %%
rig_merge = copy.deepcopy(rig_weak)
freed = refinement.final_splits(rig_merge, stacks, events=3, dead_share=0.03, merge_ratio=1.5)
ev = metrics.evaluate_weights(metrics.learned_weights(rig_merge, held["bind"]), held, poses=0)
print(f"channels freed and re-seeded (copy, source): {freed or 'none'}; held-out part mIoU {ev['part_miou']:.3f}, "
      f"grouped {ev['grouped_channels']:.2f}")

# %% [markdown]
# Each move above printed what it did to this rig's held-out part mIoU and grouping. At this notebook's
# size and budget a move often finds nothing to do; at full size each is one row of the summary page of
# `results/rig_quality.md`, with its measured gain and the round that measured it.
#
# ## Summary
# - The collapse metric turns Fig. 3-15 into a number that is logged every epoch.
# - Locking the mask head (and, separately, Network B) are options of the trainer
#   (`lock_mask_epochs`, `lock_b_epochs`); the tables above say what they did in this budget.
# - Single channels die too; re-seeding them as splits of another channel keeps all of them in use
#   (`reseed.every`); in the stream the recipe splits the channel that gains most from it, teaches
#   the copy its half (`reseed.source="gain"`, `reseed.teach`) and, in the second half of the run,
#   undoes a split unless both halves still live half an interval later (`reseed.trial`); after training,
#   dead channels become taught copies of the channels whose best cut is the most two-coloured
#   (`final_splits`, `colour_cuts`; weak ones too where the labels get more of one colour,
#   `events.weak_share`, and one of two channels sharing a part, `events.merge_ratio`), and pairs of neighbouring channels are re-cut at their colour
#   boundary (`final_recuts`, `recut_candidates`).
#
# ## Exercises
# 1. Raise `EPOCHS` and watch whether the unlocked run's share climbs towards 1.
# 2. Try `BACKGROUND = "solid"`: is the mask easier to learn, and does that change the collapse?
# 3. Lock Network B with `init="identity"` transforms: what does Network A learn while every
#    channel moves alike?
