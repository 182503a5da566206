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
# # 08 · Evaluating attachment weights: metrics, baselines, rigging (§4.3, Fig. 4-8 to 4-12, Algorithm 3)
#
# In this notebook we will:
# 1. rig a character from a weights block step by step (Fig. 4-8): joints, a hierarchical
#    skeleton, forward kinematics — and see what Algorithm 3 returns as printed;
# 2. deform held-out characters with idealised, generated and bone-heat weights (Fig. 4-9 to 4-11);
# 3. put numbers on it — part mIoU after Hungarian matching, grouped and split parts, disconnected
#    channels, reconstruction PSNR/SSIM, rig error on novel poses — for the learned weights beside
#    the classical baselines (bone heat, nearest bone, inverse distance) and their runtimes;
# 4. snap the weights to superpixels of the bind image and measure what it changes;
# 5. write a walking animation and a dissected one (Appendix ).

# %%
import time
from pathlib import Path

import deeprig_lite  # noqa: F401  (thread policy before torch)
import matplotlib.pyplot as plt
import numpy as np
import torch

from deeprig_lite import baselines, characters, metrics, networks, recipes, refinement, rigging, runs, training, viz
from deeprig_lite.config import SMOKE

# %% [markdown]
# ## Configuration

# %%
S = 32 if SMOKE else 64  # image side
RUN = Path(deeprig_lite.__file__).resolve().parent.parent / "runs" / "demo" / "run"  # the demo's run (from the repository's root); trained here if missing
TRAIN_MINUTES = 0.15 if SMOKE else 5.0  # budget when a run has to be trained here
HELD_OUT = 4 if SMOKE else 16  # held-out characters
POSES = 2 if SMOKE else 10  # novel poses for the rig error (RigNet protocol: 10)
SEED = 0

# %%
if (RUN / "checkpoints" / "last.pt").exists() and runs.load_run(RUN)[1].size == S:
    rig_model, cfg = runs.load_run(RUN)
    print(f"using the trained run in {RUN} (recipe {cfg.recipe!r})")
else:
    run_dir = viz.fig_dir() / "08_run"
    import shutil

    shutil.rmtree(run_dir, ignore_errors=True)
    res = training.train(recipes.TrainConfig(recipe=recipes.DEFAULT_RECIPE, size=S, epochs=100_000, max_minutes=TRAIN_MINUTES,
                                              seed=SEED, snapshot=False), run_dir, quiet=True)
    rig_model = res["rig"].eval()
    print(f"trained {res['step']} steps here ({recipes.DEFAULT_RECIPE!r} recipe, {TRAIN_MINUTES} min)")
sample = characters.generate(HELD_OUT, characters.CharacterConfig(size=S), seed=31_337, return_state=True)
state = sample.pop("state")
learned = metrics.learned_weights(rig_model, sample["bind"])  # (N, m, S, S)
ideal = characters.idealised_weights(sample["parts"])

# %% [markdown]
# ## 1. Rigging a character from its weights (Fig. 4-8)
#
# Shape → weights → joints → hierarchy. **Joints**: Algorithm 3 takes each channel's weighted
# mean position — but as printed it never divides by the channel's total weight (and indexes the
# broadcast index grid on the wrong axes), so it returns sums, not positions:

# %%
i = 0
w_np = ideal[i].permute(2, 1, 0).numpy()  # (width, height, channels), as the pseudo-code has it
print("Algorithm 3 as written, first 3 channels:\n", rigging.algorithm3_as_written(w_np)[:3].round(1))
print("corrected (weighted centroid), first 3:\n", rigging.weighted_centroids(ideal[i], sample["bind"][i, 3])[:3].numpy().round(2))

# %% [markdown]
# A centroid is the middle of a limb, not its joint. For rotating a part we need its **pivot**, which
# sits on the boundary with its parent; `joints_from_weights` takes the midpoint of that boundary's
# chord. The **hierarchy**: channels that share a boundary are neighbours; the maximum spanning
# tree of boundary lengths from a root gives the parents.

# %%
par = rigging.hierarchy_from_weights(ideal[i], sample["bind"][i, 3], root=0)
J = rigging.joints_from_weights(ideal[i], par, sample["bind"][i, 3])
err = (J - sample["joints"][i]).norm(dim=-1)
print(f"idealised weights: hierarchy equals the true parents: {par.tolist() == characters.PARENTS.tolist()}; "
      f"pivot error mean {err.mean():.2f} px, max {err.max():.2f} px")
lab = learned[i].argmax(0)
lpar = rigging.hierarchy_from_weights(learned[i], sample["bind"][i, 3])
LJ = rigging.joints_from_weights(learned[i], lpar, sample["bind"][i, 3])
fig, axs = plt.subplots(1, 4, figsize=(11, 3))
viz.show(axs[0], sample["bind"][i], "character")
matched = viz.matched_palette(learned[i], sample["parts"][i])[0]  # each channel the colour of its matched part (grey: none)
viz.show(axs[1], viz.colorize_weights(learned[i], sample["bind"][i, 3], matched), "generated weights")
viz.show(axs[2], viz.colorize_weights(learned[i], sample["bind"][i, 3], matched), "joints")
axs[2].plot(LJ[:, 0], LJ[:, 1], "ko", ms=3)
viz.show(axs[3], sample["bind"][i], "skeleton from the weights")
viz.draw_skeleton(axs[3], LJ, lpar)
viz.savefig(fig, "08_rigging_steps")
plt.show()

# %% [markdown]
# ## 2. Deformations with idealised, generated and bone-heat weights (Fig. 4-9 to 4-11)
#
# The same novel poses (ground-truth skeleton, forward kinematics), exact LBS with each set of
# weights; the learned channels move with the ground-truth transform of the part they are matched to.

# %%
bh = torch.stack([baselines.baseline_weights("bone_heat", sample["joints"][k], sample["parents"], sample["parts"][k],
                                             sample["bind"][k, 3]) for k in range(HELD_OUT)])
angles = characters.sample_angles(1, 3, 35.0, 0.0, torch.Generator().manual_seed(1))[0]  # (3 poses, P)
T = characters.skeleton.forward_kinematics(angles, sample["joints"][i], characters.PARENTS)  # (3, P, 2, 3)
match = metrics.part_metrics(learned[i], sample["parts"][i], P=15)["assignment"]
owner = [next((p for p, c in match.items() if c == ch), 0) for ch in range(learned.shape[1])]
truth, _ = characters.render_views({k: v[i:i + 1] for k, v in state["geom"].items()}, {k: v[i:i + 1] for k, v in state["app"].items()},
                                   T[None], S)
rows = {"ground truth": truth[0], "idealised": rigging.Rig(sample["bind"][i], ideal[i], characters.skeleton_of(sample, i)).render(angles),
        "bone heat": rigging.Rig(sample["bind"][i], bh[i], characters.skeleton_of(sample, i)).render(angles)}
from deeprig_lite import skinning  # noqa: E402

rig_w = rigging.extend_weights(learned[i:i + 1], sample["bind"][i:i + 1, 3])  # as a rig moves its pixels (section 3)
rows["generated"] = skinning.render_lbs(sample["bind"][i:i + 1], rig_w, T[None][:, :, owner])[0]
fig, axs = plt.subplots(len(rows), 3, figsize=(6.5, 2.2 * len(rows)))
for r, (name, imgs) in enumerate(rows.items()):
    for k in range(3):
        viz.show(axs[r, k], imgs[k], f"{name}" if k == 0 else None)
viz.savefig(fig, "08_deformations")
plt.show()

# %% [markdown]
# ## 3. The numbers
#
# On the same held-out characters: learned weights, bone heat, nearest bone, inverse distance, and
# the idealised weights (the ceiling). `psnr`/`ssim`: reconstruction of the held-out target stacks
# (Procedure A for the learned weights; Eq. 3.2 with the ground-truth transforms for the others);
# `rig_psnr`: novel poses by exact LBS against the ground-truth render; `rig_psnr_hard`: the same with
# every pixel wholly on its largest channel (a cut-out rig of the labels, as the idealised weights are
# one-hot; soft weights move a pixel between two parts' motions); `disp_mean`/`disp_max`:
# how far the character's pixels land from where their part's true motion puts them.

# %%
t0 = time.perf_counter()
table = metrics.compare_methods(rig_model, sample, state=state, poses=POSES, methods=("bone_heat", "nearest_bone", "inverse_distance"))
print(f"(evaluated in {time.perf_counter() - t0:.1f} s)")
keys = ["part_miou", "grouped_channels", "split_parts", "disconnected_channels", "psnr", "ssim", "rig_psnr", "rig_psnr_hard", "disp_mean",
        "disp_max", "pou_error", "influences", "seconds_per_character"]
print(f"{'':>17}" + "".join(f"{k[:12]:>13}" for k in keys))
for name, r in table.items():
    print(f"{name:>17}" + "".join(f"{r[k]:13.4f}" for k in keys))

# %% [markdown]
# ### The weights on the silhouette's soft edge (our addition; `results/rig_quality.md`, round 20)
#
# Network A learns its weights through the premultiplied bind image (Eq. 3.2), so where alpha is
# small (the anti-aliased edge) or zero (the canvas) they are barely constrained. Yet the exact
# renderer moves those pixels with them, and its supersampling blends them into the opaque pixels
# beside. So a rig built by `rigging.Rig.from_weights` (and `rig_psnr` in the table) moves every
# pixel with alpha ≤ 0.5 with the weights of the nearest opaque pixel (`rigging.extend_weights`);
# the idealised weights do the same with the true parts. The same weights without and with it:

# %%
for name, wv in (("learned", learned), ("bone heat", bh)):
    for ext in (False, True):
        ev = metrics.evaluate_weights(wv, sample, poses=POSES, state=state, extend=ext)
        print(f"{name:>9}, {'extended' if ext else 'as given':>8}: rig PSNR {ev['rig_psnr']:.2f} dB, cut-out {ev['rig_psnr_hard']:.2f} dB "
              f"(idealised {ev['ideal_psnr']:.2f})")

# %% [markdown]
# Speed: the rig's weights of a character against bone heat's solve, per character (the goal: Network A at
# least 100× faster). Timed fairly: the rig as `deeprig-lite weights` runs it, on characters it has not seen (their
# superpixels found in the call, the band re-cut included), each once; bone heat warmed up by one untimed solve, then the
# median of three.

# %%
rig_model.eval()
times = []
with torch.inference_mode():
    metrics.learned_weights(rig_model, sample["bind"][-1:])  # the first call's one-off costs (not a character timed)
    for k in range(len(sample["bind"]) - 1):  # each a new character: its superpixels are not cached
        t0 = time.perf_counter()
        metrics.learned_weights(rig_model, sample["bind"][k:k + 1])
        times.append(time.perf_counter() - t0)
t_net = sorted(times)[len(times) // 2]


def bone_heat():
    return baselines.baseline_weights("bone_heat", sample["joints"][0], sample["parents"], sample["parts"][0], sample["bind"][0, 3])


bone_heat()
heat_times = []
for _ in range(3):
    t0 = time.perf_counter()
    bone_heat()
    heat_times.append(time.perf_counter() - t0)
t_bh = sorted(heat_times)[1]
print(f"{S}²: the rig's weights {1e3 * t_net:.2f} ms (median of {len(times)} new characters), bone heat {1e3 * t_bh:.2f} ms "
      f"per character -> {t_bh / t_net:.1f}x")

# %% [markdown]
# ## 4. Snapping the weights to superpixels (our addition; `results/rig_quality.md`, round 8)
#
# Network A's weights hedge Network B's imprecision pixel by pixel: a channel whose transform follows
# one part to within a pixel still reaches half a part beyond it, where its transform happens to land
# the pixels a little better than the neighbour's. A character's parts differ in colour, so the
# superpixels of the bind image (Felzenszwalb's graph segmentation, `networks.bind_segments`) rarely
# straddle two parts; averaging Network A's logits over each superpixel (`NetworkAConfig.segments`,
# `TrainConfig.a_segments`; the `parts` recipe trains with it) gives a whole superpixel to one channel.
# The same trained Network A on the same held-out characters, without and with it:

# %%
scale_before = rig_model.net_a.config.segments
SCALE = scale_before or 5.0  # the rig's own superpixel scale (the recipe's 5 for a rig trained without)
pooled = {}
for scale in (0.0, SCALE):  # Network A's own weights (band=False: the band's re-cut, section 5, is off here)
    rig_model.net_a.config.segments = scale
    w = metrics.learned_weights(rig_model, sample["bind"], band=False)
    pooled[scale] = (w, metrics.evaluate_weights(w, sample, poses=0))
rig_model.net_a.config.segments = scale_before
for scale, (_, ev) in pooled.items():
    print(f"superpixel scale {scale:4.0f}: part mIoU {ev['part_miou']:.3f}, grouped {ev['grouped_channels']:.2f}, "
          f"split {ev['split_parts']:.2f}")

# %%
from skimage.segmentation import mark_boundaries

seg = networks.bind_segments(sample["bind"][i:i + 1], SCALE)[0]
rgb = sample["bind"][i, :3].permute(1, 2, 0).numpy()
fig, axs = plt.subplots(1, 4, figsize=(12, 3.2))
axs[0].imshow(mark_boundaries(rgb, seg.numpy(), color=(1, 1, 0)))
axs[0].set_title(f"{len(seg.unique())} superpixels")
inside = sample["parts"][i] < 0
for ax, (title, lab) in zip(axs[1:], [("true parts", sample["parts"][i]), ("argmax per pixel", pooled[0.0][0][i].argmax(0)),
                                      ("argmax on superpixels", pooled[SCALE][0][i].argmax(0))]):
    ax.imshow(np.ma.masked_where(inside.numpy(), lab.numpy()), cmap="tab20", vmin=0, vmax=19, interpolation="nearest")
    ax.set_title(title)
for ax in axs:
    ax.axis("off")
plt.show()

# %% [markdown]
# ## 5. Re-cutting the boundary band by colour (our addition; `results/rig_quality.md`, round 22)
#
# The superpixels decide where two channels meet, and Felzenszwalb's segmentation merges the antialiased
# pixels along a boundary into one side or the other. On good streaming rigs 6-7 % of the character's
# pixels were wrong, and 86-91 % of those touched a part boundary (round 21, commit 8f86605). An antialiased pixel is a
# blend of its two parts' colours, nearer in colour to the part that covers more of it — the part it is
# labelled with. `refinement.band_recut` gives each *band* pixel (one whose 3x3 neighbourhood holds another
# channel) to the neighbouring channel with the nearest-coloured pixel inside it (not in the band) within a
# radius, where that pixel is nearer in colour than any of its own channel's by `refinement.BAND_MARGIN`; the pixel's
# weights of the two channels trade places, so the partition of unity and the soft values stay. Where the colours tie (two
# channels on one garment, a character of one colour) nothing moves: there the colour says nothing about the boundary
# (round 29: the rule that moved ties cost clothed and mono rigs 0.09-0.15 of part mIoU). The kept rig's weights are
# re-cut so (`RigModel.attachment_weights`, `TrainConfig.a_band`: the `parts` recipe's rig re-cuts within 4 pixels, in
# `refinement.BAND_PASSES` passes; training and its events see Network A's own weights). Step by step, checked against the library, and measured on the same held-out characters:

# %%
RADIUS = rig_model.band or 4  # the rig's own radius (the recipe's 4 for a rig trained without)
own = metrics.learned_weights(rig_model, sample["bind"], band=False)  # (N, m, S, S) Network A's own weights
alpha = sample["bind"][:, 3]
lab = own.argmax(1)  # (N, S, S)
onehot = torch.nn.functional.one_hot(lab, own.shape[1]).permute(0, 3, 1, 2).float() * (alpha > 0.5)[:, None]
band = (alpha > 0.5) & ((torch.nn.functional.max_pool2d(onehot, 3, 1, 1) > 0).sum(1) > 1)  # (N, S, S) the band
print(f"the band holds {float(band.sum() / (alpha > 0.5).sum()):.1%} of the characters' pixels")
recut = refinement.band_recut(sample["bind"], own, RADIUS, refinement.BAND_PASSES)
if rig_model.band == RADIUS:  # the rig's weights are this re-cut: of the pooled weights, or, where the pooling gate chose
    expected = recut  # them for a character, of the per-pixel ones (`networks.pooling_gate`)
    if rig_model.net_a.config.segments > 0 and rig_model.gate:
        with torch.no_grad():
            per_pixel = rig_model.net_a.pooled_and_own(sample["bind"])[1]
        expected = networks.pooling_gate(sample["bind"], recut, refinement.band_recut(sample["bind"], per_pixel, RADIUS,
                                                                                      refinement.BAND_PASSES), rig_model.gate)
    if rig_model.vote:  # ... then voted by colour region where no colour holds three channels (section 6)
        votes = refinement.votes(sample["bind"], expected)
        expected = torch.where(votes[:, None, None, None], refinement.region_vote(sample["bind"], expected), expected)
    torch.testing.assert_close(learned, expected)
moved = recut.argmax(1) != lab
one_pass = refinement.band_recut(sample["bind"], own, RADIUS, 1)
assert not ((one_pass.argmax(1) != lab) & ~band).any()  # a pass moves band pixels only (the next pass, the band it left)
torch.testing.assert_close(recut.sum(1), own.sum(1))  # the partition of unity stays
grey = sample["bind"].clone()
grey[:, :3] = 0.5 * grey[:, 3:4]  # the same characters in one grey (premultiplied): no colour boundary anywhere
assert torch.equal(refinement.band_recut(grey, own, RADIUS, refinement.BAND_PASSES), own)  # ties move nothing
for name, w in (("Network A's own weights", own), (f"band re-cut within {RADIUS} px", recut)):
    ev = metrics.evaluate_weights(w, sample, poses=POSES, state=state)
    print(f"{name:26s} part mIoU {ev['part_miou']:.3f}, grouped {ev['grouped_channels']:.2f}, rig PSNR {ev['rig_psnr']:.2f} dB "
          f"(idealised {ev['ideal_psnr']:.2f})")
print(f"moved {float(moved.sum() / (alpha > 0.5).sum()):.1%} of the pixels")

# %%
fig, axs = plt.subplots(1, 4, figsize=(12, 3.2))
outside = (sample["parts"][i] < 0).numpy()
for ax, (title, im) in zip(axs, [("bind image", None), ("true parts", sample["parts"][i]), ("Network A's own", lab[i]),
                                 ("band re-cut (moved: white)", recut[i].argmax(0))]):
    if im is None:
        ax.imshow(sample["bind"][i, :3].permute(1, 2, 0).clamp(0, 1).numpy())
    else:
        ax.imshow(np.ma.masked_where(outside, im.numpy()), cmap="tab20", vmin=0, vmax=19, interpolation="nearest")
    ax.set_title(title)
axs[3].imshow(np.ma.masked_where(~moved[i].numpy(), np.ones(moved[i].shape)), cmap="gray", vmin=0, vmax=1, interpolation="nearest")
for ax in axs:
    ax.axis("off")
plt.show()

# %% [markdown]
# ## 6. The colour regions' vote (our addition; `results/rig_quality.md`, round 45)
#
# The band moves only the pixels along a boundary. Where two neighbouring parts differ little in colour, a rig's boundary
# between them can stop a third or half of the way into the next part (a shin half given to the foot's channel), and no
# band pixel is nearer in colour to the other side by the band's margin. The bind image's *colour regions* see it: the
# connected pixels of one chromaticity (colour over r + g + b, so that a texture's brightness does not cut a part;
# `refinement.colour_regions`). Each channel's *home* is the region of which it holds the largest share; a channel's
# pixels in a region that is another channel's home go to that channel (`refinement.region_vote`, the weights of the two
# channels trading places as in the band). Two channels at home in one region (a part the rig cut in two, two parts of one
# colour) keep theirs. It applies only where no colour region holds more than two channels (`refinement.votes`): a shirt
# over the chest and the arms holds three or more, one colour for all every channel. The rig votes so in eval mode
# (`TrainConfig.a_vote`). By hand for each character, checked against the library:

# %%
vote_was = rig_model.vote
rig_model.vote = False  # the rig's weights before the vote
unvoted = metrics.learned_weights(rig_model, sample["bind"])  # (N, m, S, S)
rig_model.vote = vote_was
regions = refinement.colour_regions(sample["bind"])  # (N, S, S) region ids, -1 outside


def vote_by_hand(region, lab, m):
    """One character's labels voted: region (S, S) ids, lab (S, S) the rig's argmax labels."""
    inside = region >= 0
    ids, counts = region[inside].unique(return_counts=True)
    big = ids[counts >= refinement.REGION_SHARE * inside.sum()]  # the regions that count
    held = torch.stack([torch.bincount(lab[region == r], minlength=m).float() for r in big], 1)  # (m, R) pixels per region
    share = held / held.sum(0)  # each region's share held by each channel
    home = share.argmax(1)  # (m,) each channel's home region
    new = lab.clone()
    for k, r in enumerate(big):
        homes = [c for c in range(m) if share[c, k] > 0 and home[c] == k]
        if homes:  # the strays go to the largest channel at home here
            new[(region == r) & ~torch.isin(lab, torch.tensor(homes))] = max(homes, key=lambda c: held[c, k])
    return new


per_colour = refinement.channels_per_colour(sample["bind"], unvoted)  # (N,) the most channels one colour region holds
votes = refinement.votes(sample["bind"], unvoted)
assert torch.equal(votes, per_colour <= refinement.NAMES_PARTS)
voted = refinement.region_vote(sample["bind"], unvoted)  # (N, m, S, S)
for k in range(len(voted)):
    assert torch.equal(voted[k].argmax(0), vote_by_hand(regions[k], unvoted[k].argmax(0), unvoted.shape[1])), k
torch.testing.assert_close(voted.sum(1), unvoted.sum(1))  # the partition of unity stays
gated = torch.where(votes[:, None, None, None], voted, unvoted)
if rig_model.vote:
    torch.testing.assert_close(learned, gated)  # what the rig gives
clothed = characters.generate(HELD_OUT, characters.CharacterConfig(size=S, paint="clothed"), seed=31_337)
clothed_per_colour = refinement.channels_per_colour(clothed["bind"], characters.idealised_weights(clothed["parts"]))
assert (clothed_per_colour > refinement.NAMES_PARTS).all()  # the same characters in clothes: a shirt holds three parts or more
print(f"the rig votes on {int(votes.sum())} of {len(votes)} characters (channels in one colour: {per_colour.tolist()}); "
      f"in clothes, with their true parts: {clothed_per_colour.tolist()}")
for name, w in (("before the vote", unvoted), ("voted", gated)):
    ev = metrics.evaluate_weights(w, sample, poses=POSES, state=state)
    print(f"{name:16s} part mIoU {ev['part_miou']:.3f}, grouped {ev['grouped_channels']:.2f}, rig PSNR {ev['rig_psnr']:.2f} dB")
changed = gated.argmax(1) != unvoted.argmax(1)  # (N, S, S)
print(f"moved {float(changed.sum() / (alpha > 0.5).sum()):.1%} of the pixels")

# %%
j = int(changed.flatten(1).sum(1).argmax())  # the character the vote changed most
fig, axs = plt.subplots(1, 4, figsize=(12, 3.2))
outside = (sample["parts"][j] < 0).numpy()
rank = torch.unique(regions[j], return_inverse=True)[1]  # regions numbered 0, 1, ...
for ax, (title, im) in zip(axs, [("bind image", None), ("colour regions", rank), ("before the vote", unvoted[j].argmax(0)),
                                 ("voted (moved: white)", gated[j].argmax(0))]):
    if im is None:
        ax.imshow(sample["bind"][j, :3].permute(1, 2, 0).clamp(0, 1).numpy())
    else:
        ax.imshow(np.ma.masked_where(outside, im.numpy() % 20), cmap="tab20", vmin=0, vmax=19, interpolation="nearest")
    ax.set_title(title)
axs[3].imshow(np.ma.masked_where(~changed[j].numpy(), np.ones(changed[j].shape)), cmap="gray", vmin=0, vmax=1, interpolation="nearest")
for ax in axs:
    ax.axis("off")
plt.show()

# %% [markdown]
# ## 7. Animation: a walk, and a dissected walk (Appendix)

# %%
char = rigging.Rig.from_weights(sample["bind"][i], learned[i])
motion = rigging.wave_motion(char.skeleton.P, frames=8 if SMOKE else 24)
frames = char.render(motion)
layers = char.render_dissected(motion)  # (k, m, C, S, S)
gif = rigging.write_animation(torch.cat([frames, layers.sum(1)], -1), viz.fig_dir() / "08_animation.gif")
print("wrote", gif)
fig, axs = viz.image_grid([frames[k] for k in range(0, len(frames), max(1, len(frames) // 4))][:4], size=2.0,
                          suptitle="frames of the animation (rig read off the generated weights)")
plt.show()
fig, axs = viz.image_grid([layers[0, j] for j in range(min(8, layers.shape[1]))], [f"layer {j}" for j in range(min(8, layers.shape[1]))],
                          ncols=8, size=1.4, suptitle="dissected: each channel's layer on its own")
plt.show()

# %% [markdown]
# ## Summary
# - A rig comes out of a weights block: pivots on the channels' shared boundaries, parents from
#   the maximum spanning tree of boundary lengths; on idealised weights both match the ground truth.
# - Algorithm 3 as printed returns sums of indices, not positions; divided by the channel's mass it
#   gives centroids, which are not pivots.
# - A rig moves the soft edge's pixels with the weights of the opaque pixels beside them: Network A's
#   weights there are barely trained, and on the per-character regime's rig of round 20 (`results/rig_quality.md`,
#   commit 7cebed5) this took the rig PSNR from 1.3 dB below the idealised weights' to 0.4 dB below.
# - The table compares the learned weights with the classical baselines that are *given* the true
#   skeleton; Network A needs no skeleton. The goal of 100× bone heat's speed is not met: the timing cell
#   above prints the ratio for the default rig, whose superpixels and band re-cut cost more than Network A
#   itself (`benchmarks/bench_networks.py` at commit 62c9150: Network A alone 3.6 ms, the rig 17.8 ms, bone heat
#   7.6 ms at 64²).
# - Averaging Network A's logits over the bind image's superpixels takes the pixel-by-pixel hedging
#   out of the weights: applied to three streaming runs trained without it (round 8, commit 10ea063), it raised
#   held-out part mIoU by 0.07 on each; trained with it, the recipe's weights isolate the parts better still.
# - The superpixels still put the antialiased pixels along a boundary on one side or the other. Giving
#   each boundary pixel to the neighbouring channel nearest in colour (the rig's eval mode) raised the
#   held-out mIoU of eight 10-minute streaming rigs by 0.03-0.06 (0.85-0.88 -> 0.89-0.93 where every part
#   had a channel) and a per-character rig's from 0.907 to 0.971 (round 22, commit ce94389); the rig PSNR moved by a few
#   hundredths of a dB.
# - A boundary between two parts of similar colours can stop well short of their colour boundary. Voting each colour
#   region's stray pixels to the channel at home there, where no colour holds three channels, raised 30 finished
#   per-character rigs in the parts paint by 0.088 part mIoU in the mean (all 30 gained; 8 patterned by 0.049) and four
#   streaming rigs' held-out characters by 0.022-0.028 (round 45); section 6 prints what it does to this rig.
#
# ## Exercises
# 1. Use the argmax variant of `joints_from_weights` and compare the pivot errors.
# 2. Override the root of `hierarchy_from_weights` on the generated weights: which choice gives
#    the most plausible skeleton?
# 3. Raise `POSES` to 50 and check how stable the rig error is.
_ = np  # numpy is handy for the exercises
