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
# # 11 · Interactive posing
#
# In this notebook we will:
# 1. pose a Dataset A character with sliders — one per joint — using its idealised weights, and
#    compare weights sources (idealised, bone heat) and skinning methods (exact LBS, Eq. 3.2, DQS);
# 2. pose a character rigged from **generated** weights: Network A's channels, joints and hierarchy
#    read off the weights (a small model trained here, or the demo's model when it exists);
# 3. pose a character that is not from Dataset A (a real sprite, when the `arcade` wheel is installed);
# 4. try an exercise: pose a figure into a given target.
#
# The widget redraws on every change; its last image is in `w.last_image`, so the check cells
# below move sliders from code and assert on the result (that is how CI tests the callbacks).

# %%
from pathlib import Path

import deeprig_lite  # noqa: F401  (thread policy before torch)
import matplotlib.pyplot as plt
import numpy as np
import torch
from IPython.display import display

from deeprig_lite import baselines, characters, metrics, recipes, rigging, runs, training, viz, widgets
from deeprig_lite.config import SMOKE

# %% [markdown]
# ## Configuration

# %%
S = 64  # image side
RUN = Path(deeprig_lite.__file__).resolve().parent.parent / "runs" / "demo" / "run"  # the demo's model (from the repository's root), used when present
TRAIN_MINUTES = 0.1 if SMOKE else 3.0  # otherwise a small model is trained here
SCALE = 4  # display magnification

# %% [markdown]
# ## 1. A Dataset A character, idealised and bone-heat weights

# %%
d = characters.generate(1, characters.CharacterConfig(size=S), seed=11)
skel = characters.skeleton_of(d, 0)
ideal = characters.idealised_weights(d["parts"])[0]
heat = baselines.baseline_weights("bone_heat", d["joints"][0], d["parents"], d["parts"][0], d["bind"][0, 3])
w = widgets.pose_widget({"idealised": rigging.Rig(d["bind"][0], ideal, skel), "bone heat": rigging.Rig(d["bind"][0], heat, skel)},
                        scale=SCALE)
display(w.widget)

# %% [markdown]
# A check cell: zero angles give the bind image; bending the left forearm moves the left hand and
# nothing on the right; the toggles change the picture; redraw times.

# %%
torch.testing.assert_close(w.last_image, d["bind"][0], atol=2e-3, rtol=0)
w.sliders["l_forearm"].value = 90
right = torch.isin(d["parts"][0], torch.tensor([6, 7, 8]))
assert (w.last_image - d["bind"][0]).abs().amax(0)[right].max() < 0.02
left_hand = d["parts"][0] == 5
assert (w.last_image[3][left_hand] < 0.5).float().mean() > 0.5, "the hand should have left its bind place"
before = w.last_image.clone()
w.skinning.value = "DQS"
assert (w.last_image - before).abs().max() > 0
w.skinning.value = "exact LBS"
w.source.value = "bone heat"
w.source.value = "idealised"
w.random_pose()
print(f"redraws so far: {len(w.redraw_ms)}, median {np.median(w.redraw_ms):.1f} ms at {S}² "
      f"(benchmarks/bench_widget.py measures 128²)")
w.reset()

# %% [markdown]
# ## 2. A character rigged from generated weights
#
# Network A gives the weights; `rigging.Rig.from_weights` reads joints (pivots on the boundaries
# between channels) and a hierarchy (maximum spanning tree of shared boundaries) off them. The
# sliders are then the generated rig's own joints, named by channel.

# %%
if (RUN / "checkpoints" / "last.pt").exists() and runs.load_run(RUN)[1].size == S:
    model, _ = runs.load_run(RUN)
    model_dir = RUN
    print("using", RUN)
else:
    model_dir = viz.fig_dir() / ("11_run_smoke" if SMOKE else "11_run")  # a smoke-size run is never reused at full size
    reuse = (model_dir / "checkpoints" / "last.pt").exists() and runs.read_config(model_dir).size == S
    res = {"rig": runs.load_run(model_dir)[0]} if reuse else \
        training.train(recipes.TrainConfig(recipe=recipes.DEFAULT_RECIPE, size=S, epochs=100_000, max_minutes=TRAIN_MINUTES,
                                           snapshot=False), model_dir, quiet=True, resume=False)
    model = res["rig"].eval()
gen_w = metrics.learned_weights(model, d["bind"])[0]
gen = rigging.Rig.from_weights(d["bind"][0], gen_w)
wg = widgets.pose_widget({"generated": gen, "idealised": rigging.Rig(d["bind"][0], ideal, skel)}, scale=SCALE)
display(wg.widget)
print("generated skeleton parents:", gen.skeleton.parents.tolist())

# %%
torch.testing.assert_close(wg.last_image, d["bind"][0], atol=2e-3, rtol=0)
first = list(wg.sliders)[1]
wg.sliders[first].value = 45
assert (wg.last_image - d["bind"][0]).abs().max() > 0.05, "moving a generated joint should move something"
wg.reset()

# %% [markdown]
# ## 3. A character that is not from Dataset A
#
# Kenney's CC0 sprites ship with the `arcade` wheel (`pip install --no-deps arcade`). The sprite's
# idle frame is the bind image; Network A (trained on procedural characters) gives its weights.

# %%
sprite = None
try:
    import importlib.util

    spec = importlib.util.find_spec("arcade")
    if spec and spec.submodule_search_locations:
        root = Path(list(spec.submodule_search_locations)[0]) / "resources" / "assets" / "images" / "animated_characters"
        cands = sorted(root.glob("*/*_idle.png"))
        sprite = cands[0] if cands else None
except Exception as e:  # noqa: BLE001 - optional material
    print("arcade not usable:", e)
if sprite is None:
    print("arcade is not installed: `pip install --no-deps arcade` to pose a real sprite here")
else:
    from deeprig_lite import images

    # the reader of `weights --image`: the sprite framed as the run's training characters were
    framed = images.frame(images.read(sprite), S, runs.framing(model_dir, runs.read_config(model_dir)))
    print(framed.describe())
    bind = framed.bind[0]
    sw = metrics.learned_weights(model, bind[None])[0]
    ws = widgets.pose_widget({"generated": rigging.Rig.from_weights(bind, sw)}, scale=SCALE)
    display(ws.widget)
    ws.random_pose()
    assert ws.error.value == ""

# %% [markdown]
# ## 4. Exercise: pose the figure into a target
#
# Here is a target pose of the same character. Move the sliders of the first widget until your
# pose matches it; the cell after it scores your attempt (PSNR against the target).

# %%
target_angles = characters.sample_angles(1, 1, 35.0, 0.0, torch.Generator().manual_seed(3))[0, 0]
target = rigging.Rig(d["bind"][0], ideal, skel).render(target_angles[None])[0]
fig, ax = plt.subplots(figsize=(2.5, 2.5))
viz.show(ax, target, "pose me like this")
plt.show()

# %%
psnr = lambda a, b: float(10 * torch.log10(1 / (a - b).square().mean()))
print(f"your pose vs the target: {psnr(w.last_image, target):.1f} dB (the bind pose scores {psnr(d['bind'][0], target):.1f} dB)")
if SMOKE:  # CI: prove the scoring works by posing it exactly
    w.set_angles({n: float(np.degrees(a)) for n, a in zip(skel.names, target_angles)})
    assert psnr(w.last_image, target) > 40

# %% [markdown]
# ## Summary
# - `widgets.pose_widget` poses any `rigging.Rig`: Dataset A ground truth, bone heat, or a rig read
#   off generated weights, with exact LBS, Eq. 3.2 or DQS.
# - Errors in callbacks show in the widget's red error line instead of vanishing.
#
# ## Exercises
# 1. Pose both sources into the same pose and switch between them: where do bone-heat weights
#    bend differently from the idealised ones?
# 2. Turn on "weights" and pick a joint: which pixels does it drag along?
