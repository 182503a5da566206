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
# # 05 · Network B, Procedure A and the regularisation (§3.3.3-3.3.5, Fig. 3-9 to 3-13)
#
# In this notebook we will:
# 1. build Network B, which reads the whole input stack and outputs θ, Δx, Δy for every target
#    and joint, and turn those into inverse affine transforms T⁻¹ with differentiable trigonometry;
# 2. run one pass of Procedure A (Fig. 3-12) step by step, drawing every stage of the renderer of
#    Fig. 3-11 — the "Epoch 1" images of Fig. 4-1 — and check each step against the library;
# 3. implement the regularisation of Fig. 3-13 as written, show with a number that it is exactly
#    zero, and measure the two readings that do constrain something.

# %%
import math

import deeprig_lite  # noqa: F401  (thread policy before torch)
import matplotlib.pyplot as plt
import torch
import torch.nn.functional as F

from deeprig_lite import characters, networks, procedure, transforms, viz
from deeprig_lite.config import SMOKE

# %% [markdown]
# ## Configuration

# %%
S = 32 if SMOKE else 64  # image side
M = 13  # weight channels (the thesis used m = 13 for Dataset A)
N_TARGETS = 4  # target poses per sample
BATCH = 2 if SMOKE else 8  # samples in the regularisation measurements
SEED = 0
torch.manual_seed(SEED)

# %% [markdown]
# ## 1. Network B and T⁻¹ from θ, Δx, Δy
#
# Convolutions and max-pooling over the stacked bind and target images (5·4 = 20 input channels
# plus coordinates), pooled to 4×4, then two fully connected layers to n·m·3 numbers. Each triple
# becomes an inverse transform in normalised coordinates (`affine_grid`'s):
# $T^{-1}_{norm} = \begin{pmatrix}\cos θ & -\sin θ & Δx\\ \sin θ & \cos θ & Δy\end{pmatrix}$ —
# a rotation about the image centre and a shift in half-image units — converted once to the pixel
# convention the renderer takes. The last layer's bias holds the initial transforms: random, as
# the thesis says (§3.4.2 relies on it), or the identity.

# %%
data = characters.generate(BATCH, characters.CharacterConfig(size=S, n=N_TARGETS), seed=SEED)
stack = torch.cat([data["bind"][:, None], data["targets"]], 1)  # (B, n+1, 4, S, S): the input stack
net_b = networks.NetworkB(m=M, n=N_TARGETS, init="random", seed=SEED)
print(f"Network B: {networks.count_parameters(net_b):,} parameters; stack {tuple(stack.shape)}")
with torch.no_grad():
    p = net_b.params(stack)  # (B, n, m, 3)
    tinv = net_b(stack)  # (B, n, m, 2, 3)
theta, dx, dy = p[0, 0, 0]
print(f"target 1, joint 1: θ = {theta:.3f} rad, Δx = {dx:.3f}, Δy = {dy:.3f} (normalised)")

# the same matrix by hand: trigonometry, then normalised -> pixel coordinates x = (u + 1) W / 2 - 1/2
c, s_ = math.cos(theta), math.sin(theta)
T_norm = torch.tensor([[c, -s_, dx], [s_, c, dy]])
N = torch.tensor([[2 / S, 0, 1 / S - 1], [0, 2 / S, 1 / S - 1], [0, 0, 1]])  # pixel -> normalised
T_pix = (torch.linalg.inv(N) @ torch.cat([T_norm, torch.tensor([[0.0, 0, 1]])]) @ N)[:2]
torch.testing.assert_close(T_pix, tinv[0, 0, 0], atol=1e-4, rtol=1e-4)
print("by hand == library:\n", T_pix)

# %% [markdown]
# ## 2. One pass of Procedure A, step by step (Fig. 3-11, Fig. 3-12)
#
# With an untrained Network A (near-uniform weights, Fig. 4-5) and Network B (random transforms):
# copy the bind image m times, mask copy j by weight channel j, warp it by $T_j^{-1}$, and sum
# the m layers into one output image per target.

# %%
net_a = networks.NetworkA(m=M)
with torch.no_grad():
    out = procedure.procedure_a(net_a, net_b, stack)
    bind, weights = stack[:, 0], out.weights
    layers = bind[:, None] * weights[:, :, None]  # (B, m, 4, S, S): the masked copies
    theta_n = transforms.to_normalized(out.tinv, S, S)  # (B, n, m, 2, 3)
    t = 0  # first target
    grid = F.affine_grid(theta_n[:, t].reshape(-1, 2, 3), [BATCH * M, 4, S, S], align_corners=False)
    warped = F.grid_sample(layers.reshape(-1, 4, S, S), grid, align_corners=False).view(BATCH, M, 4, S, S)
    by_hand = warped.sum(1)  # (B, 4, S, S)
torch.testing.assert_close(by_hand, out.output[:, t], atol=1e-5, rtol=0)
print("step-by-step output == procedure_a output for target 1")

fig, axs = plt.subplots(3, 7, figsize=(12, 5.4))
viz.show(axs[0, 0], bind[0], "bind")
viz.show(axs[1, 0], viz.colorize_weights(weights[0], bind[0, 3]), "weights")
viz.show(axs[2, 0], out.output[0, t], "output (sum)")
for k in range(6):
    j = k * (M // 6)
    lay = layers[0, j].clone()
    lay[3] = lay[3] * 4  # exposure increased, as the thesis does in Fig. 4-5
    viz.show(axs[0, k + 1], lay, f"bind · w_{j}")
    wl = warped[0, j].clone()
    wl[3] = wl[3] * 4
    viz.show(axs[1, k + 1], wl, f"warped by T⁻¹_{j}")
    viz.show(axs[2, k + 1], stack[0, 1 + k % N_TARGETS] if k < N_TARGETS else out.output[0, min(k - N_TARGETS + 1, N_TARGETS - 1)],
             f"target {k + 1}" if k < N_TARGETS else f"output {k - N_TARGETS + 2}")
fig.suptitle("One pass of Procedure A before training ('Epoch 1', Fig. 4-1)")
viz.savefig(fig, "05_procedure_a_step_by_step")
plt.show()
print(f"L2 (Eq. 3.3) of this pass: {procedure.l2(out.output, stack[:, 1:]):.4f}")

# %% [markdown]
# ## 3. The regularisation of Fig. 3-13, and what it constrains
#
# As written: Procedure A on the input stack gives Stack A and Weights A; on n+1 copies of the
# bind image it gives Stack B and Weights B; Stack A ⊕ Weights A is compared with the reference
# stack ⊕ Weights B. But Network A only ever sees the bind image, which is the same in both runs,
# so Weights A = Weights B and their term is exactly zero — and Stack B never enters the loss.
# What the concatenation *does* change is the scale: the reconstruction error is averaged with
# m·S² zeros, which shrinks its gradient.

# %%
rows = []
for name in procedure.REGULARIZERS:
    loss, terms, _ = procedure.training_loss(net_a, net_b, stack, name, generator=torch.Generator().manual_seed(0))
    rows.append((name, loss.item(), terms["recon"], terms["reg"]))
print(f"{'regularizer':>13} {'loss':>10} {'recon (Eq. 3.3)':>16} {'reg term':>12}")
for r in rows:
    print(f"{r[0]:>13} {r[1]:10.5f} {r[2]:16.5f} {r[3]:12.3e}")
thesis = dict((r[0], r) for r in rows)["thesis"]
print(f"thesis variant: reg term = {thesis[3]!r} (exactly zero); loss / recon = {thesis[1] / thesis[2]:.3f} "
      f"= n·C / (n·C + m) = {N_TARGETS * 4 / (N_TARGETS * 4 + M):.3f}")

# %% [markdown]
# Two readings that do constrain something (both selectable in `procedure.training_loss`):
#
# **(a) identity reconstruction** — Stack B must reproduce the bind copies: when nothing moved,
# Network B must output transforms that leave the character in place. Non-zero for random
# transforms, zero for the identity:
#
# **(b) equivariance** — Network A's weights of a slightly moved bind image must equal the moved
# weights: the weights must follow the character, not the canvas.

# %%
ident_b = networks.NetworkB(m=M, n=N_TARGETS, init="identity")
with torch.no_grad():
    ident_b.fc[-1].weight.zero_()
for nb, label in ((net_b, "random initial transforms"), (ident_b, "identity transforms")):
    _, terms, _ = procedure.training_loss(net_a, nb, stack, "identity")
    print(f"(a) identity term with {label:26s}: {terms['reg']:.2e}")
_, terms, _ = procedure.training_loss(net_a, net_b, stack, "equivariance", generator=torch.Generator().manual_seed(0))
print(f"(b) equivariance term of the untrained Network A: {terms['reg']:.2e}")
T_small = procedure.random_small_motion(BATCH, S, generator=torch.Generator().manual_seed(1))
fig, axs = viz.image_grid([stack[0, 0], procedure.warp_image(stack[:, 0], T_small)[0]], ["bind", "bind, slightly moved (b)"], size=2.4)
plt.show()

# %% [markdown]
# Which reading helps training was measured in `results/rig_quality.md` (round 27b, commit 04a6fc6:
# the `parts` recipe streaming for 3 minutes, two seeds, 64 held-out characters, at equal time): held-out
# part mIoU 0.845 / 0.725 with no regulariser, 0.713 / 0.624 with (a) identity (a second Procedure A
# a step: a third fewer steps), 0.830 / 0.725 with (b) equivariance (a fifth fewer). Neither pays for
# its cost, so both recipes train with `regularizer="none"`.
#
# ## Summary
# - Network B turns the whole stack into n·m triples θ, Δx, Δy, and those into T⁻¹ by
#   trigonometry; the by-hand matrix equals the library's.
# - Procedure A masks the bind image by each weight channel, warps each layer by its T⁻¹ and sums
#   (checked step by step against `procedure_a`).
# - The regularisation as written is exactly zero and only rescales the loss by n·C/(n·C + m);
#   identity reconstruction and equivariance are the readings that constrain the networks.
#
# ## Exercises
# 1. Make Network B predict affine matrices (`transform="affine"`). What can it do that a rigid
#    transform cannot? Draw one pass.
# 2. Put dropout in Network A. Is the thesis's regulariser still zero?
# 3. Show that with `init="identity"` every channel moves alike at first. Why is that a problem?
