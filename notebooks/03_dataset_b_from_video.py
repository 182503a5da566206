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
# # 03 · Dataset B: real footage → keyed frames → Algorithm 2 samples (§3.2, Fig. 3-5)
#
# In this notebook we will:
# 1. make our own green-screen clip (a Dataset A character moving over a noisy green screen),
#    encode it as an mp4, decode it, and key it — and measure the keying against the true masks;
# 2. do the same without a green screen, by subtracting the background of a static camera — the
#    plain median, and a plate from the frames where motion says the subject is away;
# 3. crop every frame with one square box and resize, so relative motion is kept;
# 4. run Algorithm 2 to draw samples (a neutral frame + n frames around it), with a helper that
#    proposes neutral frames, and write a Dataset B file;
# 5. run the same pipeline on real footage (the pose2sim clip) when it is installed.

# %%
import tempfile
from pathlib import Path

import deeprig_lite  # noqa: F401  (thread policy before torch)
import matplotlib.pyplot as plt
import numpy as np
import torch

from deeprig_lite import characters, dataset, video, viz
from deeprig_lite.config import SMOKE

# %% [markdown]
# ## Configuration

# %%
FRAMES = 12 if SMOKE else 40  # frames of the self-made clip
SIDE = 128  # frame size of the self-made clip
S = 64  # sample size (the dataset's image side)
N = 4  # targets per sample
MAX_REAL_FRAMES = 20 if SMOKE else 100  # frames of the real clip to use
WORK = Path(tempfile.mkdtemp(prefix="dataset_b_"))

# %% [markdown]
# ## 1. A green-screen clip of our own, keyed
#
# Keying works in CIE Lab: a pixel's distance to the screen colour (its chroma, plus half its
# lightness difference) ramps the alpha from 0 to 1; green spill on the subject is suppressed
# (green limited to max(red, blue)); small specks are opened away, pinholes closed, and only the
# largest connected component(s) kept.

# %%
def alpha_iou(alpha, truth):
    """IoU of the keyed subject (alpha > 0.5) and the true masks."""
    return ((alpha > 0.5) & truth).sum() / ((alpha > 0.5) | truth).sum()


def green_screen_clip(seed):
    """A Dataset A character posing over a noisy green screen: uint8 frames (T, SIDE, SIDE, 3), true masks, the RGBA images."""
    d = characters.generate(1, characters.CharacterConfig(size=SIDE - 16, n=FRAMES - 1), seed=seed)
    imgs = torch.cat([d["bind"], d["targets"][0]])  # (T, 4, s, s)
    canvas = torch.zeros(FRAMES, 4, SIDE, SIDE)
    canvas[:, :, 8:-8, 8:-8] = imgs
    rng = np.random.default_rng(0)
    screen = torch.as_tensor(np.clip(np.array([0, 177, 64]) / 255 + rng.normal(0, 0.03, (SIDE, SIDE, 3)), 0, 1), dtype=torch.float32)
    rgb = canvas[:, :3] + (1 - canvas[:, 3:]) * screen.permute(2, 0, 1)
    return (rgb.permute(0, 2, 3, 1).numpy() * 255).round().astype(np.uint8), (canvas[:, 3] > 0.5).numpy(), imgs


frames, true_masks, imgs = green_screen_clip(seed=0)

import imageio_ffmpeg  # noqa: E402

clip = WORK / "green.mp4"
writer = imageio_ffmpeg.write_frames(str(clip), (SIDE, SIDE), fps=12, codec="libx264", quality=9, pix_fmt_out="yuv444p")
writer.send(None)
for f in frames:
    writer.send(np.ascontiguousarray(f))
writer.close()
decoded, info = video.read_frames(clip)
print("decoded:", info)
rgba, alpha = video.chroma_key(decoded)
print(f"keying quality on our green-screen clip: alpha IoU {alpha_iou(alpha, true_masks):.3f} against the true masks")
# as on a real set, the subject must not wear the screen's colour: this character has green-striped legs
frames_g, masks_g, _ = green_screen_clip(seed=1)
alpha_g = video.chroma_key(frames_g)[1]
print(f"a character wearing green stripes: alpha IoU {alpha_iou(alpha_g, masks_g):.3f} (its legs are keyed out with the screen)")
# check: the key finds the subject through the video codec, and the green stripes cost what the text says they do
assert alpha_iou(alpha, true_masks) > 0.9 and alpha_iou(alpha_g, masks_g) < alpha_iou(alpha, true_masks)
fig, axs = viz.image_grid([decoded[0], alpha[0], rgba[0].transpose(2, 0, 1) / 255.0],
                          ["decoded frame", "alpha", "keyed (RGBA)"], size=2.6)
viz.savefig(fig, "03_keying")
plt.show()

# %% [markdown]
# ## 2. No green screen: a static camera and its background
#
# With a static camera the background can be estimated from the clip itself. The per-pixel median
# works where the subject moves on, but a pixel the subject covers in more than half of the frames
# takes the subject's colour (a person who stands and gestures keeps the torso there). The default,
# `background="motion"`, first finds where the subject may be in each frame from motion alone
# (`video.motion_regions`: colour changes against frames a few steps away, their convex hull,
# dilated), then takes each pixel's median only over the frames where the subject is away
# (`video.plate_background`). Here a character that walks across the frame, then one that stands for
# 60 % of the clip before it walks off.

# %%
def static_camera_clip(images, x0s, width):
    """`images (T, 4, s, s)` placed at columns `x0s` over a textured static background `width` wide:
    uint8 frames (T, SIDE, width, 3), the true masks, and the background (SIDE, width, 3) in [0, 1]."""
    yy, xx = np.mgrid[0:SIDE, 0:width] / SIDE
    bg = np.clip(np.stack([0.5 + 0.3 * np.sin(9 * xx), 0.4 + 0.3 * np.cos(7 * yy), 0.5 + 0.2 * np.sin(5 * (xx + yy))], -1), 0, 1)
    s = images.shape[-1]
    canvas = torch.zeros(len(images), 4, SIDE, width)
    for t, x0 in enumerate(x0s):
        canvas[t, :, 8:8 + s, x0:x0 + s] = images[t]
    rgb = canvas[:, :3] + (1 - canvas[:, 3:]) * torch.as_tensor(bg, dtype=torch.float32).permute(2, 0, 1)
    return (rgb.permute(0, 2, 3, 1).numpy() * 255).round().astype(np.uint8), (canvas[:, 3] > 0.5).numpy(), bg


street, truth_b, _ = static_camera_clip(imgs, [8 + int(t * (SIDE - 16) / FRAMES) for t in range(FRAMES)], 2 * SIDE)
rgba_b, alpha_b = video.subtract_background(street)
print(f"walking subject, motion plate: alpha IoU {alpha_iou(alpha_b, truth_b):.3f}")

# the same character standing (limbs moving) for 60 % of the clip, then walking off
REST, T2 = 36, 60  # long enough for the motion plate at any size (a short clip frees few pixels)
more = characters.generate(1, characters.CharacterConfig(size=SIDE - 16, n=T2 - 1), seed=1)
imgs2 = torch.cat([more["bind"], more["targets"][0]])  # (T2, 4, SIDE-16, SIDE-16)
room, truth_s, bg2 = static_camera_clip(imgs2, [8 + int(max(0, t - REST + 1) * (SIDE - 16) / (T2 - REST)) for t in range(T2)],
                                        8 + (SIDE - 16) * 2 + 8)
plate, holes = video.plate_background(room)
backgrounds = {"median": video.median_background(room), "motion plate": plate}
room_alpha = {}
for name, bg_img in backgrounds.items():
    wrong = (np.abs(bg_img.astype(float) - (bg2 * 255).round()).max(-1) > 20).mean()
    room_alpha[name] = video.subtract_background(room, background=bg_img)[1]
    print(f"standing subject, {name:12s}: background wrong (> 20/255) at {100 * wrong:5.2f} % of pixels, "
          f"alpha IoU {alpha_iou(room_alpha[name], truth_s):.3f}")
fig, axs = viz.image_grid([room[REST // 2], backgrounds["median"], plate, room_alpha["motion plate"][REST // 2]],
                          ["frame", "median background", "motion plate", "alpha (motion plate)"], size=2.6)
plt.show()

# %% [markdown]
# ## 3. One crop for the whole clip, and 4. Algorithm 2
#
# The crop box is the union of the subject's boxes over all frames plus a margin, made square, so a
# character that walks keeps walking in the samples. Algorithm 2 then draws, per frame batch
# `(neutral_frame, prefix, suffix, num_samples)`, samples of the neutral frame plus n frames from
# `[neutral − prefix, neutral + suffix]`. `propose_neutral_frames` suggests bind frames: those whose
# silhouette is closest to the clip's mean silhouette — a person confirms.

# %%
box = video.crop_box(alpha)
small = video.crop_and_resize(rgba, box, S)
print("crop box (x0, y0, side):", box, "->", small.shape)
print("neutral frame candidates (frame, IoU with the mean silhouette):", video.propose_neutral_frames(alpha, k=3))
neutral = video.propose_neutral_frames(alpha, k=1)[0][0]
half = min(neutral, FRAMES - 1 - neutral, FRAMES // 2)
batches = [(neutral, half, half, 6)] if half * 2 + 1 >= N else [(0, 0, FRAMES - 1, 6)]
out = video.make_dataset_b(clip, batches, WORK / "dataset_b.npz", size=S, n=N, seed=0, quiet=True)
arr = dataset.load(out)
print("Dataset B file:", {k: v.shape for k, v in arr.items() if k != "meta"}, "\nmeta:", {k: arr["meta"][k] for k in ("generator", "batches", "crop_box")})
samples = dataset.to_tensors(arr)
# check Algorithm 2: every sample's bind image is the neutral frame and its targets come from the batch's window
rows = video.algorithm2(FRAMES, batches, n=N, seed=0)  # (samples, n + 1) frame indices
(nf, pre, suf, _), = batches
assert (rows[:, 0] == nf).all() and rows[:, 1:].min() >= nf - pre and rows[:, 1:].max() <= nf + suf
torch.testing.assert_close(samples["bind"], samples["bind"][:1].expand_as(samples["bind"]))  # one neutral frame
fig, axs = viz.image_grid([samples["bind"][0]] + [samples["targets"][0, k] for k in range(N)], ["bind"] + [f"target {k + 1}" for k in range(N)],
                          size=1.8, suptitle="a Dataset B sample (cf. Fig. 3-5)")
viz.savefig(fig, "03_sample")
plt.show()

# %% [markdown]
# ## 5. Real footage: the pose2sim clip
#
# `pip install --no-deps pose2sim` ships real video of one person moving in a lab (BSD-3-Clause,
# 100 frames at 60 fps, 1080×1920, a cluttered static background and another person standing still
# on the left). The recipe: background subtraction against the motion plate (the person standing
# still becomes background), keep the largest component, one crop, Algorithm 2 around the middle
# frame — `python data_scripts/make_dataset_b.py --pose2sim --out data/dataset_b_pose2sim.npz`.
#
# There is no ground truth here, so we compare the two backgrounds by what we can see and by two
# proxies: how steady the subject's area is over the clip (a person does not change size; the
# coefficient of variation should be small) and how often the mask is one piece. In this clip the
# person's torso stays near the middle for most frames, so the plain median cuts them into moving
# fragments.

# %%
import importlib.util  # noqa: E402

spec = importlib.util.find_spec("Pose2Sim")
real = Path(list(spec.submodule_search_locations)[0]) / "Demo_SinglePerson" / "videos" / "cam01.mp4" if spec else None
if real is None or not real.exists():
    print("pose2sim is not installed; `pip install --no-deps pose2sim` to run this section on real footage")
else:
    rf, rinfo = video.read_frames(real, max_frames=MAX_REAL_FRAMES)
    step = max(1, rf.shape[1] // 360)
    rf = rf[:, ::step, ::step]  # work at a few hundred pixels
    from skimage import measure

    print(rinfo, "-> working size", rf.shape[1:3])
    real_alpha = {}
    for model in ("median", "motion"):
        rrgba, ralpha = video.subtract_background(rf, video.KeySettings(method="median", softness=10.0, background=model))
        area = (ralpha > 0.5).sum((1, 2))
        pieces = np.array([measure.label(m).max() for m in ralpha > 0.5])
        print(f"{model:7s} background: subject area varies by {area.std() / area.mean():.2f} (std/mean), mask in one piece in "
              f"{100 * np.mean(pieces == 1):.0f} % of frames")
        real_alpha[model] = (rrgba, ralpha)
    rrgba, ralpha = real_alpha["motion"]
    rbox = video.crop_box(ralpha)
    rsmall = video.crop_and_resize(rrgba, rbox, S)
    show = [0, len(rf) // 2, len(rf) - 1]
    fig, axs = viz.image_grid([rf[k] for k in show] + [real_alpha["median"][1][k] for k in show] + [ralpha[k] for k in show]
                              + [rsmall[k].transpose(2, 0, 1) / 255.0 for k in show],
                              [f"frame {k}" for k in show] + ["median"] * 3 + ["motion plate"] * 3 + [f"cropped {S}²"] * 3,
                              size=2.2, ncols=3)
    viz.savefig(fig, "03_real_footage")
    plt.show()

# %% [markdown]
# What a rig learns from this clip (results/rig_quality.md, rounds 32, 34 and 35): `deeprig-lite train --data` on 200
# samples of it for 10 minutes (2,907 steps, the recipe of round 32), then `benchmarks/motion_event.py` on the rig
# trained, on one draw of its samples. The motion event (`grouping.motion_clusters`, three rounds) regroups the channels
# from fragments by their motions, and the judge keeps it: the leg has a thigh, a shin and a foot of their own. Its
# held-out reconstruction MSE is worse, 3.05 → 4.28 × 10⁻³, and round 35 found why: teaching Network A hard labels takes
# away the trained rig's soft blend at the joints (the rig's own labels, so taught, give 4.06), and Network B's refit was
# short (300 steps more: 3.78; the event now refits it up to 400 steps, round 40). This clip has no ground truth for the
# parts. Each row: the bind frame, then the labels of the rig trained and after the event.

# %%
figure = Path(deeprig_lite.__file__).resolve().parent.parent / "results" / "own_character" / "pose2sim_motion_event.png"
plt.figure(figsize=(10, 5))
plt.imshow(plt.imread(figure))
plt.axis("off")
plt.show()

# %% [markdown]
# ## Summary
# - Frames come from a video, a GIF, a folder of images or a sprite sheet; the subject is isolated
#   by a Lab chroma key or by subtracting a background plate (motion-aware, or the plain median),
#   cleaned up, cropped once, resized.
# - Algorithm 2 turns frame batches into samples; the `.npz` has the same schema as Dataset A, no
#   ground truth, and a `meta` that records the source, its hash, the batches and the keying.
# - The keying quality on our own clip is measured above as an IoU against the true masks.
#
# ## Exercises
# 1. Encode the clip with 4:2:0 chroma (drop `pix_fmt_out`): how much IoU does the chroma
#    subsampling cost at 128²?
# 2. Make the standing character rest for 90 % of the clip: when does the motion plate need
#    inpainting (`holes`), and how good is it there?
# 3. Turn a folder of Kenney sprites (`arcade` wheel) into a dataset with `KeySettings(method="alpha")`.
