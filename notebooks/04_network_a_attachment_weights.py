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
# # 04 · Network A: attachment weights (§3.3.1-3.3.2, Fig. 3-7/3-8, Fig. 4-5)
#
# In this notebook we will:
# 1. build Network A — convolutions, max-pooling and resizing from the bind image to m weight
#    channels at a weights-texture size w₂ = fraction·S, resized to S;
# 2. measure the thesis's claim that a sigmoid gives partition of unity (it does not; a softmax does);
# 3. see what the weights-texture fraction does, by fitting Network A to the idealised weights of
#    Dataset A characters (a supervised check of capacity; the unsupervised training is notebook 06);
# 4. look at the mask head of §3.3.2 and at weights drawn as the thesis draws them (Fig. 4-5).

# %%
import time

import deeprig_lite  # noqa: F401  (thread policy before torch)
import matplotlib.pyplot as plt
import torch
import torch.nn.functional as F

from deeprig_lite import characters, networks, viz
from deeprig_lite.config import SMOKE

# %% [markdown]
# ## Configuration

# %%
S = 32 if SMOKE else 64  # image side
M = 15  # weight channels (Dataset A has 15 parts)
FIT_STEPS = 15 if SMOKE else 300  # supervised fitting steps per fraction
FIT_BATCH = 4 if SMOKE else 16  # characters per fitting step
FRACTIONS = [0.25, 0.5, 0.75, 1.0]  # weights-texture sizes to compare (0.75: the thesis's best)
torch.manual_seed(0)

# %% [markdown]
# ## 1. The architecture
#
# An encoder of 3×3 convolutions and three 2×2 max-poolings (S → S/8), a decoder that resizes
# back up with skip connections, and a head of 1×1 convolutions that runs at the weights-texture
# size w₂ = fraction·S; its m logits are bilinearly resized to S. Coordinate channels (x, y) are
# appended to the input so that the network can tell left from right.

# %%
net = networks.NetworkA(m=M)
print(net)
print(f"parameters: {networks.count_parameters(net):,}; smallest input side: {net.min_size}px")
bind = characters.generate(1, characters.CharacterConfig(size=S), seed=0)["bind"]
with torch.no_grad():
    w = net(bind)
print("bind", tuple(bind.shape), "-> weights", tuple(w.shape))

# %% [markdown]
# ## 2. Softmax vs the thesis's sigmoid
#
# §3.3.1: "to enforce partition of unity, we apply the sigmoid function … across all skeleton
# joints". A sigmoid squashes each channel into (0, 1) on its own; nothing makes the m channels
# sum to 1. A softmax over the channels does, by construction.

# %%
sig = networks.NetworkA(m=M, activation="sigmoid")
with torch.no_grad():
    ws, wm = sig(bind), net(bind)
err = lambda w: (w.sum(1) - 1).abs()
print(f"untrained: mean |Σ_j w_j − 1| sigmoid {err(ws).mean():.3f} (max {err(ws).max():.3f}); softmax {err(wm).mean():.2e}")
# check: the library's Network A (softmax) gives a partition of unity of the bind image's size; the thesis's sigmoid does not
assert wm.shape == (1, M, S, S) and err(wm).max() < 1e-5 and (wm >= 0).all()
assert err(ws).mean() > 0.1

# %% [markdown]
# ## 3. The weights-texture fraction (§3.4.1), measured
#
# The thesis found w₂ = 0.75·S best: smaller textures "converge faster … with smoother boundaries",
# larger ones give "harsher boundaries". We isolate the capacity side of that claim: fit Network A
# directly to the idealised weights (one-hot part maps) of fresh Dataset A characters with a
# cross-entropy loss, for each fraction, and measure on held-out characters the part IoU of the
# argmax inside the silhouette and the width of the boundary (pixels whose top weight is < 0.9).
# The sigmoid variant is fitted the same way (binary cross-entropy per channel) to see how far
# its sums stray after training.

# %%
cfg = characters.CharacterConfig(size=S)
held = characters.generate(16, cfg, seed=999)
held_ideal = characters.idealised_weights(held["parts"])
fg = held["parts"] >= 0


def fit(net, steps, sigmoid=False):
    opt = torch.optim.Adam(net.parameters(), lr=2e-3)
    for k in range(steps):
        d = characters.generate(FIT_BATCH, cfg, seed=k)
        target = d["parts"].clamp_min(0)
        z = net.logits(d["bind"])
        if sigmoid:
            loss = F.binary_cross_entropy_with_logits(z, characters.idealised_weights(d["parts"]))
        else:
            loss = F.cross_entropy(z, target)
        opt.zero_grad(); loss.backward(); opt.step()
    return net


def miou(w):
    pred = w.argmax(1)
    ious = [((pred == j) & (held["parts"] == j)).sum() / (((pred == j) | (held["parts"] == j)) & fg).sum().clamp_min(1) for j in range(M)]
    return torch.stack(ious).mean().item()


rows = []
nets = {}
for frac in FRACTIONS:
    torch.manual_seed(0)
    t0 = time.perf_counter()
    net_f = fit(networks.NetworkA(m=M, fraction=frac), FIT_STEPS)
    secs = time.perf_counter() - t0
    with torch.no_grad():
        w = net_f(held["bind"])
    soft = ((w.amax(1) < 0.9) & fg).float().sum() / fg.sum()
    rows.append((frac, miou(w), soft.item(), secs))
    nets[frac] = net_f
print(f"{'fraction':>8} {'held-out part IoU':>18} {'soft-boundary share':>20} {'fit seconds':>12}")
for frac, iou, soft, secs in rows:
    print(f"{frac:8.2f} {iou:18.3f} {soft:20.3f} {secs:12.1f}")
ious = [r[1] for r in rows]
print(f"spread of part IoU over fractions: {max(ious) - min(ious):.3f}; best fraction here: {rows[ious.index(max(ious))][0]}")

torch.manual_seed(0)
sig_fit = fit(networks.NetworkA(m=M, activation="sigmoid"), FIT_STEPS, sigmoid=True)
with torch.no_grad():
    ws = sig_fit(held["bind"])
print(f"sigmoid after fitting: mean |Σ_j w_j − 1| = {err(ws)[fg].mean():.3f} inside the character, "
      f"{err(ws)[~fg].mean():.3f} outside; softmax: {err(nets[0.75](held['bind']).detach()).max():.1e} everywhere")

# %% [markdown]
# ## 4. Weights as the thesis draws them (Fig. 4-5) and the mask head (§3.3.2)
#
# Colourised weights (each channel a colour, blended by weight) and every channel on its own.

# %%
with torch.no_grad():
    w = nets[0.75](held["bind"][:1])[0]
fig, axs = plt.subplots(2, 9, figsize=(13, 3.4))
viz.show(axs[0, 0], held["bind"][0], "bind")
viz.show(axs[1, 0], viz.colorize_weights(w, held["bind"][0, 3], viz.matched_palette(w, held["parts"][0])[0]),
         "colourised (as matched parts)")
for j in range(M):
    ax = axs.flat[j + 2 + (j >= 7)]
    ax.imshow(w[j], cmap="magma", vmin=0, vmax=1); ax.set_axis_off(); ax.set_title(characters.PART_NAMES[j], fontsize=7)
for ax in axs.flat:
    ax.set_axis_off()
viz.savefig(fig, "04_weights_channels")
plt.show()

# %% [markdown]
# The mask head is one more output with its own sigmoid, outside the softmax, so it never competes
# with the weight channels. Here, fitted to the silhouette of characters on noise backgrounds:

# %%
cfg_bg = characters.CharacterConfig(size=S, background="noise")
masked = networks.NetworkA(m=M, mask=True)
opt = torch.optim.Adam(masked.parameters(), lr=2e-3)
for k in range(FIT_STEPS):
    d = characters.generate(FIT_BATCH, cfg_bg, seed=k)
    w, mask = masked(d["bind"])
    loss = F.binary_cross_entropy(mask[:, 0], (d["parts"] >= 0).float()) + F.nll_loss(torch.log(w + 1e-6), d["parts"].clamp_min(0))
    opt.zero_grad(); loss.backward(); opt.step()
test_bg = characters.generate(4, cfg_bg, seed=1234)
with torch.no_grad():
    w, mask = masked(test_bg["bind"])
iou = (((mask[:, 0] > 0.5) & (test_bg["parts"] >= 0)).sum() / ((mask[:, 0] > 0.5) | (test_bg["parts"] >= 0)).sum()).item()
print(f"mask IoU on held-out characters over noise: {iou:.3f}; weights still sum to 1: {err(w).max():.1e}")
fig, axs = viz.image_grid([test_bg["bind"][0], mask[0], torch.cat([test_bg["bind"][0, :3] * mask[0], mask[0]])],
                          ["bind with background", "mask", "bind · mask"], size=2.4)
plt.show()

# %% [markdown]
# ## Summary
# - Network A maps a bind image to m channels through a weights texture of fraction·S pixels.
# - A softmax makes the weights a partition of unity to rounding error; the thesis's sigmoid does
#   not, before or after training (numbers above).
# - The weights-texture fraction: the table above is the measurement of this run (held-out part IoU
#   per fraction after the same fitting steps). Read it against the thesis's claim that 0.75 draws the
#   sharpest boundaries: a difference smaller than the spread between fractions next to each other is
#   no trend.
# - The mask head is a separate sigmoid channel.
#
# ## Exercises
# 1. Turn off the coordinate channels (`coords=False`) and refit: which parts get confused?
# 2. Fit with `fraction=0.1`. What is the thinnest part it can still separate?
# 3. Why must the mask not be a channel of the softmax? What would the renderer do with it?
