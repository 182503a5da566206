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
# # 01 · Linear blend skinning and the thesis's approximation (Eq. 2.1, Eq. 3.2)
#
# In this notebook we will:
# 1. deform points with linear blend skinning, LBS (thesis Eq. 2.1), driven by a small skeleton;
# 2. deform an *image* with exact LBS, and with the approximation the thesis trains with (Eq. 3.2,
#    the pipeline of Fig. 3-11), and measure where the two differ;
# 3. measure the thesis's runtime argument for Eq. 3.2 on this machine;
# 4. see LBS buckle on a bent limb where dual-quaternion skinning does not (Fig. 2-1, §5.2).
#
# Everything here calls `deeprig_lite`; the notebook only draws and measures.

# %%
import math
import time

import deeprig_lite  # noqa: F401  (thread policy before torch)
import matplotlib.pyplot as plt
import torch
import torch.nn.functional as F
from scipy.ndimage import binary_erosion

from deeprig_lite import characters, examples, procedure, skeleton, skinning, transforms, viz
from deeprig_lite.config import SMOKE

# %% [markdown]
# ## Configuration

# %%
S = 32 if SMOKE else 128  # image side in pixels
B = 2 if SMOKE else 8  # batch for the timings (the thesis used 8)
M_JOINTS = 15  # joints for the timings (Dataset A has 15 bones)
N_TARGETS = 4  # target poses per sample (the thesis used n = 4)
REPEATS = 2 if SMOKE else 10  # timing repetitions (median reported)
NAIVE_PIXELS = 64 if SMOKE else 512  # pixels timed for the per-pixel Eq. 2.1 baseline
N_CHARS = 8 if SMOKE else 64  # Dataset A characters for the overlap measurement (64² each)
print(f"SMOKE={SMOKE}: S={S}, B={B}, m={M_JOINTS}, n={N_TARGETS}, threads={torch.get_num_threads()}")

# %% [markdown]
# ## 1. LBS on points (Eq. 2.1)
#
# $v_i' = \left(\sum_j w_{ij} T_j\right) v_i$: every point is moved by the weighted average of its
# joints' transforms. Transforms come from forward kinematics: each joint rotates about its own
# pivot and inherits its parent's motion (`deeprig_lite.skeleton`). Pixel coordinates: x right,
# y down, so a positive angle turns clockwise on screen.

# %%
bind, weights, skel = examples.limb(S, parts=3, width=S / 6, smooth=S / 40)
angles = torch.tensor([0.0, math.radians(50), math.radians(40)])
world = skel.pose(angles)  # (P, 2, 3) bind pixels -> posed pixels
print("skeleton parents:", skel.parents, "\njoint pivots (px):\n", skel.joints)

# sample points along the limb's top and bottom edges, with the weights at those pixels
xs = torch.linspace(S * 0.1, S * 0.9, 40)
edge = torch.cat([torch.stack([xs, torch.full_like(xs, (S - 1) / 2 - S / 12)], -1),
                  torch.stack([xs, torch.full_like(xs, (S - 1) / 2 + S / 12)], -1)])  # (80, 2)
idx = edge.round().long().clamp(0, S - 1)
w_pts = weights[0, :, idx[:, 1], idx[:, 0]].T  # (80, P)
posed = skinning.lbs_points(edge, w_pts, world)  # (80, 2)

fig, ax = plt.subplots(figsize=(5, 3.5))
ax.scatter(*edge.T, s=8, c=viz.colorize_weights(w_pts.T[:, :, None])[:, 0], label="bind")
ax.scatter(*posed.T, s=8, marker="x", c="k", label="LBS")
viz.draw_skeleton(ax, skel.joints, skel.parents, color="tab:blue")
viz.draw_skeleton(ax, skeleton.world_joint_positions(world, torch.as_tensor(skel.joints)), skel.parents, color="tab:red")
ax.set_xlim(0, S); ax.set_ylim(S, 0); ax.set_aspect("equal"); ax.legend(fontsize=8)
ax.set_title("Eq. 2.1 on points: bind (coloured by weight) and posed (x)")
viz.savefig(fig, "01_lbs_points")
plt.show()

# %% [markdown]
# ## 2. LBS on an image, exact and approximated
#
# **Exact** (`skinning.render_lbs`): every bind pixel moves with its own blended transform and is
# splatted into the output. Where the deformation stretches, plain splatting would leave cracks,
# so the bind image is supersampled first (as many samples per pixel as the largest stretch) and
# behaves like a pixel-grid mesh.
#
# **Eq. 3.2** (`skinning.render_eq32`), as Fig. 3-11 computes it: mask the bind image by each weight
# channel, warp each masked layer by $T_j^{-1}$ with a spatial transformer (`grid_sample`), sum:
# $B[v] = \sum_j (A \cdot w_j)[T_j^{-1} v]$. It is differentiable in weights and transforms, which
# is why the thesis trains with it. It equals exact LBS only where one weight is 1: at a soft seam
# exact LBS moves a pixel *once* with a blended transform, while Eq. 3.2 moves it twice, by each
# joint, and cross-fades the two copies.

# %%
T = world[None, None]  # (B=1, n=1, m, 2, 3)
tinv = transforms.invert(T)
exact = skinning.render_lbs(bind, weights, T)  # (1, 1, 4, S, S)
approx = skinning.render_eq32(bind, weights, tinv)
hard_bind, hard_w, _ = examples.limb(S, parts=3, width=S / 6, smooth=None)
exact_h = skinning.render_lbs(hard_bind, hard_w, T)
approx_h = skinning.render_eq32(hard_bind, hard_w, tinv)
diff_s = (exact - approx).abs().amax(2)[0, 0]
diff_h = (exact_h - approx_h).abs().amax(2)[0, 0]
sil = (exact[0, 0, 3] > 0.5) | (approx[0, 0, 3] > 0.5)
sil_h = (exact_h[0, 0, 3] > 0.5) | (approx_h[0, 0, 3] > 0.5)
print(f"soft weights: mean |exact - Eq.3.2| inside the silhouette {diff_s[sil].mean():.4f}, max {diff_s.max():.3f}")
print(f"hard weights: mean |exact - Eq.3.2| inside the silhouette {diff_h[sil_h].mean():.4f}, max {diff_h.max():.3f}")

fig, axs = plt.subplots(2, 4, figsize=(11, 5.5))
for row, (b, w, e, a, d, name) in enumerate([(bind, weights, exact, approx, diff_s, "soft"), (hard_bind, hard_w, exact_h, approx_h, diff_h, "hard")]):
    viz.show(axs[row, 0], viz.colorize_weights(w[0], b[0, 3]), f"{name} weights")
    viz.show(axs[row, 1], e[0, 0], "exact LBS (Eq. 2.1)")
    viz.show(axs[row, 2], a[0, 0], "Eq. 3.2 (Fig. 3-11)")
    im = axs[row, 3].imshow(d, cmap="magma", vmin=0, vmax=1)
    axs[row, 3].set_title(f"|difference|, mean {d[sil if row == 0 else sil_h].mean():.3f}", fontsize=9)
    axs[row, 3].set_axis_off()
fig.colorbar(im, ax=axs[:, 3], shrink=0.6)
viz.savefig(fig, "01_exact_vs_eq32")
plt.show()

# %%
# check the library against what this section teaches: at the identity pose both renderers give the bind image back;
# with one-hot weights Eq. 3.2 is the cut-out warp (it agrees with exact LBS but on the seams), with soft weights it is not
ident = transforms.identity(1, 1, weights.shape[1])  # (1, 1, m, 2, 3)
torch.testing.assert_close(skinning.render_lbs(bind, weights, ident)[:, 0], bind, atol=1e-4, rtol=0)
torch.testing.assert_close(skinning.render_eq32(bind, weights, ident)[:, 0], bind, atol=1e-4, rtol=0)
rigid = torch.zeros_like(hard_w)
rigid[:, 1] = 1  # the whole limb on one joint: Eq. 3.2 is then one cut-out warp, and so is exact LBS
shift = transforms.rigid(torch.zeros(3), torch.full((3,), 3.0), torch.full((3,), 2.0))[None, None]  # 3 px right, 2 down
torch.testing.assert_close(skinning.render_eq32(hard_bind, rigid, transforms.invert(shift)), skinning.render_lbs(hard_bind, rigid, shift),
                           atol=1e-5, rtol=0)  # a whole-pixel move: the same image
e_r, a_r = skinning.render_lbs(hard_bind, rigid, T)[0, 0], skinning.render_eq32(hard_bind, rigid, tinv)[0, 0]
core = torch.as_tensor(binary_erosion(((e_r[3] > 0.99) & (a_r[3] > 0.99)).numpy()))  # inside, away from the outline
print(f"one rigid part, rotated: mean |exact - Eq.3.2| inside the character {(e_r - a_r).abs().amax(0)[core].mean():.4f}")
assert (e_r - a_r).abs().amax(0)[core].mean() < 0.01

# %% [markdown]
# With one rigid part the two renderers agree inside the character (the check above; on the anti-aliased outline a
# splat and a resample differ by up to a pixel's coverage). With hard (one-hot) weights on several parts they also
# differ at the seams, where Eq. 3.2's rigid pieces open a gap or overlap while exact LBS bridges the seam like a mesh;
# with soft weights Eq. 3.2 cross-fades two copies of a soft seam ("ghosting"). Measured over the silhouette the two
# cost about the same (the mean differences printed above: 0.095 hard, 0.089 soft at 128²). That is the approximation
# the thesis's networks are trained through.
#
# The thesis text reads Eq. 3.2 with the weight at the *output* pixel, $A[T_j^{-1} v] \cdot w_{ij}$,
# while its Fig. 3-11 masks first and then warps (weights move with their part). The library
# follows the figure; the literal reading is `weights_at="target"`:

# %%
literal = skinning.render_eq32(bind, weights, tinv, weights_at="target")
d_lit = (exact - literal).abs().amax(2)[0, 0]
print(f"mean |exact - Eq.3.2| inside the silhouette: Fig. 3-11 {diff_s[sil].mean():.4f}, literal text {d_lit[sil].mean():.4f}")
fig, axs = viz.image_grid([approx[0, 0], literal[0, 0]], ["Fig. 3-11 (mask, then warp)", "Eq. 3.2 read literally"], size=2.6)
plt.show()

# %% [markdown]
# ### Where moved parts overlap: the sum of Eq. 3.2, and a normalized composite
#
# Eq. 3.2 *adds* the moved layers. Where two parts overlap after the move (an arm swung in front of
# the chest, a thigh across the other), their coverages add up to 2 and their colours add: no target
# image looks like that, so the loss is large there whatever the weights are. A loss that is large
# for every partition is one that hardly tells the right partition from a wrong one.
# `composite="normalized"` (our variant) divides the sum by its coverage where that exceeds 1, so
# overlapping parts average; everywhere else it is the sum. We measure both on Dataset A characters
# with their true parts and true transforms, and how much each loss rises when the hands are handed
# to the forearms — the grouping the trained networks make most often (results/rig_quality.md):

# %%
chars = characters.generate(N_CHARS, characters.CharacterConfig(size=64), seed=11)
ideal = characters.idealised_weights(chars["parts"])  # (N, 15, 64, 64) the true parts
grouped = ideal.clone()
for hand, forearm in ((5, 4), (8, 7)):  # the hands go with the forearms (and move as they do)
    grouped[:, forearm] += grouped[:, hand]
    grouped[:, hand] = 0
tinv_true = transforms.invert(chars["target_transforms"])  # (N, n, 15, 2, 3)
renders = {}
for comp in skinning.COMPOSITES:
    renders[comp] = skinning.render_eq32(chars["bind"], ideal, tinv_true, composite=comp)
    mse_true = procedure.l2(renders[comp], chars["targets"]).item()
    mse_grouped = procedure.l2(skinning.render_eq32(chars["bind"], grouped, tinv_true, composite=comp), chars["targets"]).item()
    print(f"{comp:>10}: MSE true parts {mse_true:.5f}, hands grouped with forearms {mse_grouped:.5f} "
          f"(+{mse_grouped - mse_true:.5f}, +{100 * (mse_grouped / mse_true - 1):.0f} %)")
cover = renders["sum"][:, :, 3]  # (N, n, 64, 64)
i, k = divmod(int((cover > 1.2).flatten(2).sum(-1).flatten().argmax()), cover.shape[1])  # the target with most overlap
fig, axs = viz.image_grid([chars["targets"][i, k], renders["sum"][i, k].clamp(0, 1), renders["normalized"][i, k]],
                          ["target", "sum (Eq. 3.2), clipped to 1", "normalized"], size=2.6)
plt.show()

# %% [markdown]
# Both composites agree where parts do not overlap; where they do, the sum is too bright and too
# opaque. The normalized composite removes about a third of the true parts' error — error that no
# partition could fix — while the wrong grouping adds about as much error as before: it becomes a
# larger share of the loss, so less of the gradient goes to what cannot be fixed. It is the
# `composite` option of `recipes.TrainConfig`; results/rig_quality.md measures what it does to
# part discovery.

# %% [markdown]
# ## 3. The runtime argument, measured
#
# The thesis (§3.3.4) approximates LBS because running a spatial transformer "for every vertex"
# is slow, while Eq. 3.2 needs only m warps. We time, for a batch of B bind images, n = 4 targets and
# m = 15 joints: (a) Eq. 2.1 done the way the thesis describes the slow path — one `grid_sample`
# per output pixel with that pixel's blended transform (timed on a few pixels, extrapolated);
# (b) Eq. 3.2, forward only and forward+backward; (c) exact LBS by splatting, forward only.

# %%
def median_ms(fn, repeats=REPEATS):
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter(); fn(); ts.append(time.perf_counter() - t0)
    return 1e3 * sorted(ts)[len(ts) // 2]


g = torch.Generator().manual_seed(0)
xb = torch.rand(B, 4, S, S, generator=g)
wb = torch.softmax(F.avg_pool2d(torch.randn(B, M_JOINTS, S, S, generator=g), 9, 1, 4) * 20, 1)
Tb = transforms.compose(
    transforms.rigid(torch.zeros(B, N_TARGETS, M_JOINTS), *(0.05 * S * torch.randn(2, B, N_TARGETS, M_JOINTS, generator=g))),
    transforms.rotation_about(0.3 * torch.randn(B, N_TARGETS, M_JOINTS, generator=g), torch.full((B, N_TARGETS, M_JOINTS, 2), S / 2)),
)
tinvb = transforms.invert(Tb)

# (a) per-pixel spatial transformer: the blended inverse-ish map of one pixel, sampled on a 1x1 grid
M = torch.einsum("bmhw,bnmij->bnhwij", wb, Tb)  # (B, n, H, W, 2, 3) blended transforms
pix = torch.randint(0, S, (NAIVE_PIXELS, 2), generator=g)


def per_pixel():
    for y, x in pix.tolist():
        th = transforms.to_normalized(transforms.invert(M[:, :, y, x]), S, S).reshape(-1, 2, 3)
        grid = F.affine_grid(th, [B * N_TARGETS, 4, 1, 1], align_corners=False)
        F.grid_sample(xb.repeat_interleave(N_TARGETS, 0), grid, align_corners=False)


naive_ms = median_ms(per_pixel, max(1, REPEATS // 4)) * (S * S) / NAIVE_PIXELS
with torch.no_grad():
    eq32_ms = median_ms(lambda: skinning.render_eq32(xb, wb, tinvb))
    splat_ms = median_ms(lambda: skinning.render_lbs(xb, wb, Tb, supersample=1))
xg, wg = xb.clone().requires_grad_(), wb.clone().requires_grad_()
eq32_fb_ms = median_ms(lambda: skinning.render_eq32(xg, wg, tinvb).square().mean().backward())
timings = {"Eq. 2.1, one STN per pixel (extrapolated)": naive_ms, "Eq. 3.2, m warps (forward)": eq32_ms,
           "Eq. 3.2 forward + backward": eq32_fb_ms, "exact LBS, splatting (forward)": splat_ms}
for k, v in timings.items():
    print(f"{k:45s} {v:10.1f} ms")
print(f"per-pixel STN / Eq. 3.2: {naive_ms / eq32_ms:.0f}x;  Eq. 3.2 / splatting: {eq32_ms / splat_ms:.2f}x")

fig, ax = plt.subplots(figsize=(6, 2.6))
ax.barh(list(timings), list(timings.values()), color=["tab:gray", "tab:blue", "tab:cyan", "tab:green"])
ax.set_xscale("log"); ax.set_xlabel(f"ms per batch (B={B}, n={N_TARGETS}, m={M_JOINTS}, {S}², {torch.get_num_threads()} threads)")
ax.set_title("The runtime argument of §3.3.4, measured")
viz.savefig(fig, "01_runtime")
plt.show()

# %% [markdown]
# The thesis is right that a spatial transformer per pixel is hopeless, and Eq. 3.2's m warps are
# orders of magnitude faster. But the argument does not make Eq. 3.2 *the* fast way to do LBS on
# this CPU: exact LBS by bilinear splatting costs about as much as the m warps of Eq. 3.2 forward
# (compare the two numbers above), and a fraction of Eq. 3.2's forward + backward. What Eq. 3.2 buys
# is a simple, smooth gradient through `grid_sample` to both weights and transforms — which is what
# training needs. `benchmarks/bench_skinning.py` prints the same figures at 64² and 128².
#
# **Where the work goes, and what training renders instead.** Eq. 3.2 as written samples every layer
# at every output pixel: B·m·n·H·W bilinear samples. But a character covers a fraction of its image
# (its layers are zero on the transparent canvas), and once the weights are sharp a pixel carries one
# or two of the m channels. The `"sparse"` layout samples a layer only at the output pixels whose
# 2×2 footprint in it holds a value above `skinning.SPARSE_BELOW` (found by a cheap nearest-pixel
# lookup without gradients), and sums them with `index_add`. Training renders it; evaluation renders
# the exact `"stacked"` layout. Below, Dataset A characters with weights as sharp as a trained rig's:
# the two layouts agree to less than m × `SPARSE_BELOW` (with the threshold at 0, to float32's rounding of the
# sampling positions in the atlas), and the sparse one does a small fraction of the samples.

# %%
chars = characters.generate(B, characters.CharacterConfig(size=S), seed=1)
sharp = torch.softmax(12 * F.avg_pool2d(characters.idealised_weights(chars["parts"]), 3, 1, 1, count_include_pad=False), 1)
tinv_c = transforms.invert(chars["target_transforms"])  # (B, n, 15, 2, 3)
with torch.no_grad():
    dense = skinning.render_eq32(chars["bind"], sharp, tinv_c, layout="stacked")
    sparse = skinning.render_eq32(chars["bind"], sharp, tinv_c, layout="sparse")
    exact = skinning.render_eq32(chars["bind"], sharp, tinv_c, layout="sparse", sparse_below=0.0)
kept = skinning.sparse_support(chars["bind"], sharp).float().mean()
print(f"layer-pixels above {skinning.SPARSE_BELOW:g}: {100 * float(kept):.1f} %;  max |sparse - stacked| = "
      f"{float((sparse - dense).abs().max()):.1e} (threshold 0: {float((exact - dense).abs().max()):.1e})")
assert float((sparse - dense).abs().max()) < sharp.shape[1] * skinning.SPARSE_BELOW  # check: the library's sparse renderer
assert float((exact - dense).abs().max()) < 1e-3 and kept < 0.3  # (float32: the atlas's coordinates round to ~1e-4 px)
wc = sharp.clone().requires_grad_()
fb = {layout: median_ms(lambda: skinning.render_eq32(chars["bind"][:1], wc[:1], tinv_c, layout=layout).square().mean().backward())
      for layout in ("stacked", "sparse")}
print("one character, its B·n poses, forward + backward: " + ", ".join(f"{k} {v:.1f} ms" for k, v in fb.items()))

# %% [markdown]
# ## 4. Buckling: LBS vs dual-quaternion skinning on a bent limb (Fig. 2-1)
#
# Bend a two-segment limb by 120° at the elbow. At the elbow the weights are ½ and ½; LBS
# averages the two matrices, $\frac12 (I + R_{120°})$, which is a rotation by 60° *scaled by*
# $\cos 60° = \frac12$: the elbow's cross-section collapses to half its width (the candy-wrapper
# effect). Dual-quaternion skinning (here 2D dual complex numbers) blends the rotations instead and
# keeps the width.

# %%
angle = math.radians(120)
bind2, w2, skel2 = examples.limb(S, parts=2, width=S / 5, smooth=S / 24)
T2 = skel2.pose(torch.tensor([0.0, angle]))  # (2, 2, 3)
elbow = torch.as_tensor(skel2.joints[1])
section = torch.stack([torch.full((11,), float(elbow[0])), elbow[1] + torch.linspace(-S / 10, S / 10, 11)], -1)
wsec = torch.tensor([0.5, 0.5]).expand(11, 2)
width = lambda p: (p[-1] - p[0]).norm().item()
w_lbs, w_dqs = width(skinning.lbs_points(section, wsec, T2)), width(skinning.dqs_points(section, wsec, T2))
print(f"elbow cross-section width: bind {width(section):.2f} px, LBS {w_lbs:.2f} px ({w_lbs / width(section):.0%}), "
      f"DQS {w_dqs:.2f} px ({w_dqs / width(section):.0%})")
lbs_img = skinning.render_lbs(bind2, w2, T2[None, None])[0, 0]
dqs_img = skinning.render_dqs(bind2, w2, T2[None, None])[0, 0]
fig, axs = viz.image_grid([bind2[0], lbs_img, dqs_img],
                          ["bind", f"LBS: elbow {w_lbs / width(section):.0%} wide", f"DQS: elbow {w_dqs / width(section):.0%} wide"], size=2.8)
viz.savefig(fig, "01_lbs_vs_dqs")
plt.show()

# %% [markdown]
# ## Summary
# - LBS (Eq. 2.1) moves each point by the weighted average of its joints' transforms; forward
#   kinematics turns local joint angles into those transforms.
# - Eq. 3.2 (mask by each weight channel, warp each layer, sum) equals LBS where the weights are
#   hard and differs at soft seams, where it cross-fades two moved copies; it is the
#   differentiable renderer the networks are trained through.
# - Where moved parts overlap, Eq. 3.2's sum is too bright and too opaque for every partition;
#   normalizing the overlap lowers the true parts' error and makes a wrong grouping stand out more.
# - Per-pixel spatial transformers are hopeless, as the thesis says; but on this CPU exact LBS by
#   splatting is about as cheap as Eq. 3.2's forward pass — Eq. 3.2's real advantage is its gradient.
# - Most of Eq. 3.2's samples read zeros: training renders only a layer's samples that touch its
#   non-negligible values (`layout="sparse"`), the same picture to within m × `SPARSE_BELOW`.
# - LBS collapses a joint bent by θ to cos(θ/2) of its width; dual-quaternion skinning does not.
#
# ## Exercises
# 1. Change `angle` in section 4 to 170°. What width does LBS keep? Check it against cos(θ/2).
# 2. In section 2, make the weights harder (`smooth=S / 200`) and watch the mean difference shrink.
# 3. Time `skinning.render_eq32(..., layout="replicated")` and `layout="loop"` against the default stacked layout at 128².
#    Then time `"sparse"` on the characters of section 3 with uniform weights (the start of training) instead of sharp ones.
# 4. Why does Eq. 3.2 need $T^{-1}$ while exact LBS uses $T$? (Hint: who samples, who scatters?)
