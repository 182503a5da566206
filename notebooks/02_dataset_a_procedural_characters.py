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
# # 02 · Dataset A: procedural 15-bone cartoon characters (§3.2, Algorithm 1, Fig. 3-3/3-4)
#
# In this notebook we will:
# 1. generate Dataset A samples — a bind image and n = 4 target poses of a new random character
#    each time — and reproduce the thesis's Fig. 3-4;
# 2. look at the ground truth every sample carries: part-label maps, joint pivots, the skeleton,
#    the per-part rigid transforms, and the "idealised weights" of Fig. 4-9;
# 3. check that ground truth against the images, by skinning the bind image with it;
# 4. see how the pose range α and the coupling parameter change pose variance (for §5.1.2);
# 5. repaint the same characters so that their colours do not name their parts (clothes, patterns, one colour);
# 6. pose them by real motion capture;
# 7. write and read a dataset file, and measure the generator's speed.

# %%
import time

import deeprig_lite  # noqa: F401  (thread policy before torch)
import matplotlib.pyplot as plt
import numpy as np
import torch

from deeprig_lite import characters, dataset, skeleton, skinning, transforms, viz
from deeprig_lite.config import SMOKE

# %% [markdown]
# ## Configuration

# %%
S = 64  # image side (the thesis-scale default; 32-256 supported)
N_SHOW = 2 if SMOKE else 4  # characters shown in Fig. 3-4
N_STATS = 32 if SMOKE else 512  # samples for the pose-variance statistics
N_FILE = 8 if SMOKE else 500  # samples written to the example file (the thesis used ~500)
N_SPEED = 64 if SMOKE else 1024  # samples timed
SEED = 0

# %% [markdown]
# ## 1. Samples (Fig. 3-3 / 3-4)
#
# A sample is the **input stack**: the bind image (neutral T-pose, identity local rotations) and n
# target images of the same character. Per sample the generator draws part lengths and widths, a
# colour and one of five textures (solid, stripes, checker, dots, noise) per part, then n poses by
# forward kinematics. Images are premultiplied RGBA floats in the library.

# %%
cfg = characters.CharacterConfig(size=S, n=4)
data = characters.generate(N_SHOW, cfg, seed=SEED)
imgs, titles = [], []
for i in range(N_SHOW):
    imgs += [data["bind"][i]] + [data["targets"][i, k] for k in range(4)]
    titles += ["bind"] + [f"target {k + 1}" for k in range(4)]
fig, axs = viz.image_grid(imgs, titles, ncols=5, size=1.8, suptitle="Dataset A samples (cf. Fig. 3-4)")
viz.savefig(fig, "02_samples")
plt.show()

# %% [markdown]
# ## 2. The ground truth
#
# Part labels (−1 background) for the bind image and each target, the bind joint pivots and the
# 15-bone hierarchy (pelvis root; chest → pelvis; head and upper arms → chest; forearm → upper arm;
# hand → forearm; thighs → pelvis; shin → thigh; foot → shin), and the world transform of every part
# in every target. Posed joint positions are the world transforms applied to the pivots.

# %%
i = 0
skel = characters.skeleton_of(data, i)
print("parts and parents:")
for j, (name, p) in enumerate(zip(skel.names, skel.parents)):
    print(f"  {j:2d} {name:12s} <- {skel.names[p] if p >= 0 else '(root)'}")
fig, axs = plt.subplots(1, 5, figsize=(11, 2.6))
lab_cmap = plt.get_cmap("tab20", 20)
for k in range(5):
    lab = data["parts"][i] if k == 0 else data["target_parts"][i, k - 1]
    axs[k].imshow(np.ma.masked_less(lab.numpy(), 0), cmap=lab_cmap, vmin=0, vmax=19, interpolation="nearest")
    joints = skel.joints if k == 0 else skeleton.world_joint_positions(data["target_transforms"][i, k - 1], data["joints"][i])
    viz.draw_skeleton(axs[k], joints, skel.parents)
    axs[k].set_title("bind labels" if k == 0 else f"target {k} labels", fontsize=9)
    axs[k].set_axis_off()
viz.weight_legend(axs[-1], skel.names)
viz.savefig(fig, "02_ground_truth")
plt.show()

# %% [markdown]
# The **idealised weights** (Fig. 4-9) are the one-hot of the bind label map; background pixels take
# their nearest part so that the weights are a partition of unity everywhere.

# %%
ideal = characters.idealised_weights(data["parts"])  # (N, P, S, S)
parts_colours = viz.part_palette(characters.P)  # one saturated colour per part, as every figure with ground truth draws them
fig, axs = viz.image_grid([data["bind"][i], viz.colorize_weights(ideal[i], data["bind"][i, 3], parts_colours),
                           viz.colorize_weights(ideal[i], colours=parts_colours)],
                          ["bind", "idealised weights", "… over the whole canvas"], size=2.4)
plt.show()

# %% [markdown]
# ## 3. Checking the ground truth against the images
#
# If the transforms and labels are right, skinning the bind image with the idealised weights and
# the ground-truth transforms reproduces each target — up to anti-aliasing and the drawing order
# where parts overlap (LBS has no drawing order). We measure it as PSNR through both renderers:
# exact LBS, and Eq. 3.2 — the latter is the **ceiling** a trained model can reach through the
# training renderer. Also: the fraction of target pixels whose part label the skinning carries right.

# %%
T = data["target_transforms"]  # (N, n, P, 2, 3)
psnr = lambda x: (10 * torch.log10(1 / (x - data["targets"]).square().mean((2, 3, 4)))).mean().item()
recon = skinning.render_lbs(data["bind"], ideal, T)  # (N, n, 4, S, S)
recon32 = skinning.render_eq32(data["bind"], ideal, transforms.invert(T))
lab_recon = skinning.render_lbs(ideal, ideal, T, supersample=1).argmax(2)  # labels carried along
fg = data["target_parts"] >= 0
agree = (lab_recon == data["target_parts"])[fg].float().mean()
print(f"ground truth through exact LBS: PSNR {psnr(recon):.1f} dB; through Eq. 3.2: {psnr(recon32):.1f} dB; "
      f"label agreement on the character {agree:.3f}")
# check: the ground-truth transforms carry each bind part onto its target part, and the idealised weights are a partition
# of unity (the generator and the skinning agree)
assert agree > 0.9 and psnr(recon) > 20, (agree, psnr(recon))
torch.testing.assert_close(ideal.sum(1), torch.ones_like(ideal[:, 0]), atol=1e-5, rtol=0)
fig, axs = viz.image_grid([data["targets"][i, 0], recon[i, 0], recon32[i, 0], (recon[i, 0] - data["targets"][i, 0]).abs()[:3] * 3],
                          ["target 1", "LBS(bind, ideal, T)", "Eq. 3.2(bind, ideal, T⁻¹)", "|LBS - target| x3"], size=2.4)
plt.show()

# %% [markdown]
# ## 4. Pose variance: α and coupling (for §5.1.2)
#
# Each joint's local rotation is uniform in [−α, α], except: pelvis ±α/3, chest ±α/2, **upper arms
# triangular on [−2α, 2α]** and **thighs uniform on [−α/2, α] with the positive side outward**.
# The coupling c scales the distal joints (forearms, hands, shins, feet) by 1 − c: at c = 1 a
# shin moves as one rigid piece with its thigh — the "low pose variance" the thesis blames for
# grouped channels. Two numbers per setting: the mean |angle| between shin and thigh, and the
# image-space variance (mean per-pixel standard deviation of the alpha over the n targets).

# %%
settings = [(10, 0.0), (35, 0.0), (70, 0.0), (35, 0.5), (35, 1.0)]
rows = []
fig, axs = plt.subplots(len(settings), 5, figsize=(8, 1.7 * len(settings)))
for r, (alpha, coupling) in enumerate(settings):
    c = characters.CharacterConfig(size=S, n=4, alpha=alpha, coupling=coupling)
    d = characters.generate(N_STATS, c, seed=SEED)
    W = d["target_transforms"]
    rel = torch.atan2(W[..., 10, 1, 0], W[..., 10, 0, 0]) - torch.atan2(W[..., 9, 1, 0], W[..., 9, 0, 0])
    knee = torch.rad2deg(torch.atan2(rel.sin(), rel.cos()).abs()).mean().item()
    spread = d["targets"][:, :, 3].std(1).mean().item()
    rows.append((alpha, coupling, knee, spread))
    for k in range(5):
        viz.show(axs[r, k], d["bind"][0] if k == 0 else d["targets"][0, k - 1])
    axs[r, 0].set_title(f"α={alpha}°, c={coupling}", fontsize=8, loc="left")
viz.savefig(fig, "02_pose_variance")
plt.show()
print(f"{'alpha':>6} {'coupling':>9} {'mean |knee| (deg)':>18} {'alpha std over targets':>23}")
for alpha, coupling, knee, spread in rows:
    print(f"{alpha:6.0f} {coupling:9.2f} {knee:18.2f} {spread:23.4f}")

# %% [markdown]
# ## 5. Paints: colours that do not name the parts (our addition)
#
# The thesis's Dataset A paints every part its own colour, so a method can find the parts by colour
# alone. Characters people rig wear clothes. `CharacterConfig.paint` repaints the same characters in
# the same poses (the same seed draws the same geometry, poses and ground truth; the paint draws from
# a generator of its own): `"clothed"` — skin, a shirt over the chest and the arms down to a sleeve's
# length, trousers down to theirs, shoes, sometimes gloves and a hat, a garment's texture crossing the
# parts it covers; `"patterned"` — one texture over the whole character, each part of two colours
# (cuffs, a face), dark outlines; `"mono"` — one colour, light shading; `"mixed"` — one of these per
# character. From the shell: `deeprig-lite make-dataset a --paint clothed ...`, `train --stream --paint mixed`.

# %%
PAINTS = ["parts", "clothed", "patterned", "mono"]
painted = {p: characters.generate(N_SHOW, characters.CharacterConfig(size=S, n=1, paint=p), seed=SEED) for p in PAINTS}
fig, axs = plt.subplots(N_SHOW, len(PAINTS) + 1, figsize=(1.9 * (len(PAINTS) + 1), 2.0 * N_SHOW), squeeze=False)
for i in range(N_SHOW):
    for k, p in enumerate(PAINTS):
        viz.show(axs[i, k], painted[p]["bind"][i], p)
    axs[i, -1].imshow(np.ma.masked_less(painted["parts"]["parts"][i].numpy(), 0), cmap="tab20", vmin=0, vmax=19, interpolation="nearest")
    axs[i, -1].set_title("the same parts")
    axs[i, -1].axis("off")
viz.savefig(fig, "02_paints")
plt.show()
for p in PAINTS[1:]:  # the check: a paint changes the colours, never the ground truth
    assert all(torch.equal(painted[p][k], painted["parts"][k]) for k in ("parts", "target_parts", "target_transforms"))
    assert not torch.equal(painted[p]["bind"], painted["parts"]["bind"])
inside = painted["parts"]["bind"][:, 3] > 0.99
spread = {p: float(torch.stack([(painted[p]["bind"][i, :3] / painted[p]["bind"][i, 3:].clamp_min(1e-3))[:, inside[i]].std(1).mean()
                                for i in range(N_SHOW)]).mean()) for p in PAINTS}
print("colour spread inside the character (mean per-channel std):", {p: round(v, 3) for p, v in spread.items()})

# %% [markdown]
# ## 6. Real motion: motion-capture poses (our addition)
#
# Algorithm 1 draws each joint's angle uniformly in its range, independently of the others. People
# move otherwise: arms hang by the body, knees bend together with hips. `CharacterConfig.poses =
# "mocap"` poses the same characters by DeepMimic's motion-capture clips (walk, run, jump, kicks,
# punches, dances, a spin) that `pybullet` ships, retargeted to the 15 bones and projected to 2D from
# a view within 60° of the character's front (`deeprig_lite.mocap`). It needs `pip install pybullet`;
# without it this cell says so and the notebook goes on.

# %%
try:
    mocapped = characters.generate(N_SHOW, characters.CharacterConfig(size=S, n=4, poses="mocap"), seed=SEED)
except ImportError as e:
    mocapped = None
    print("skipped:", e)
if mocapped is not None:
    fig, axs = plt.subplots(N_SHOW, 5, figsize=(8, 1.9 * N_SHOW), squeeze=False)
    for i in range(N_SHOW):
        for k in range(5):
            viz.show(axs[i, k], mocapped["bind"][i] if k == 0 else mocapped["targets"][i, k - 1], "bind" if k == 0 else f"mocap {k}")
    viz.savefig(fig, "02_mocap")
    plt.show()
    assert torch.equal(mocapped["bind"], data["bind"]) and torch.equal(mocapped["parts"], data["parts"])  # the same characters
    arms = torch.atan2(mocapped["target_transforms"][..., 1, 0], mocapped["target_transforms"][..., 0, 0])[..., [3, 6]]
    print(f"upper arms' mean turn from the T-pose: {torch.rad2deg(arms).mean((0, 1)).round().tolist()} degrees (left, right)")

# %% [markdown]
# ## 7. Files and speed
#
# One `.npz` schema serves Dataset A and Dataset B (see `deeprig_lite.dataset`): uint8 straight-RGBA
# `bind (N, S, S, 4)` and `targets (N, n, S, S, 4)`, the ground truth when there is one, and a JSON
# `meta`. Files are written atomically, and the loader says precisely what is wrong with a bad one.
# From the shell: `deeprig-lite make-dataset a --out data/a.npz --samples 500 --size 64 --seed 0`.

# %%
out = viz.fig_dir() / "02_example_dataset_a.npz"
characters.make_dataset_a(out, N_FILE, cfg, seed=SEED, force=True)
arr = dataset.load(out)
print({k: (v.dtype, v.shape) for k, v in arr.items() if k != "meta"})
print("meta:", arr["meta"])
train, test = dataset.split_indices(N_FILE, 0.1 if N_FILE >= 10 else 0.25, seed=0)
print(f"train/test split: {len(train)}/{len(test)}")
try:
    bad = dict(arr, bind=arr["bind"].astype(np.float32))
    dataset.validate(bad, "bad.npz")
except ValueError as e:
    print("a bad file is refused:", e)

# %%
characters.generate(32, cfg)  # warm-up
t0 = time.perf_counter()
characters.generate(N_SPEED, cfg, seed=1)
rate = N_SPEED / (time.perf_counter() - t0)
t0 = time.perf_counter()
characters.generate(8, cfg, seed=2)
b8 = 1e3 * (time.perf_counter() - t0)
print(f"generator at {S}²: {rate:.0f} samples/s in bulk; one batch of 8 for streaming training: {b8:.0f} ms")

# %% [markdown]
# ## Summary
# - Dataset A is Algorithm 1 with its ground truth: every sample is a new 15-part character in its
#   bind pose and n = 4 poses, rendered anti-aliased by evaluating each part's implicit shape at
#   inverse-transformed pixel coordinates.
# - Exact LBS with the idealised weights and the ground-truth transforms reproduces the targets,
#   which checks the ground truth and gives the ceiling a learned rig can reach.
# - α and the coupling control pose variance; coupling 1 makes a limb one rigid piece.
# - The paints keep the characters, poses and ground truth and change only what colour says about the parts:
#   clothed, patterned and one-colour characters are what a method that reads the paint must also handle.
#
# ## Exercises
# 1. Generate characters at S = 128 with `background="noise"`: what does the alpha channel hold now?
# 2. Set α = 90°: how often do parts leave the canvas? Count the targets whose labels miss a part.
# 3. Which part is most often hidden in the targets? (Compare label areas in bind and targets.)
# 4. With `paint="clothed"`, how often does a sleeve end within two pixels of the elbow? (`return_state=True` gives the cuts.)
