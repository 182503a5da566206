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
# # 12 · Exporting the rig: glTF 2.0 and Spine
#
# The thesis wanted weights "usable in existing animation workflows" (§1). A rig that stays in our
# notebooks is a demo; `deeprig-lite export` writes it in the two formats people load:
# **glTF 2.0** (three.js, Godot, Blender, game engines) and **Spine 4.x** JSON (2D animation).
#
# In this notebook we will:
# 1. mesh a character's picture from its alpha (outlines, a grid inside, a conforming Delaunay triangulation);
# 2. sample the generated weights at the vertices (4 per vertex for glTF, those ≥ 0.01 for Spine);
# 3. turn the rig's joints and hierarchy into bones, parents first;
# 4. see both formats' coordinate conventions;
# 5. check the files with readers we did not write: the Khronos validator and three.js (in node and in a browser),
#    beside our own skinning.

# %%
import json
import shutil
import subprocess
from pathlib import Path

import deeprig_lite  # noqa: F401  (thread policy before torch)
import matplotlib.pyplot as plt
import numpy as np
from PIL import Image

from deeprig_lite import characters, export, images, recipes, runs, training, viz
from deeprig_lite.config import SMOKE

# %% [markdown]
# ## Configuration
#
# The demo's model (`deeprig-lite demo`) when it exists, else a small one trained here. The character is one the
# model never saw: a held-out Dataset A character drawn four times larger, off-centre on a wider canvas.

# %%
ROOT = Path(deeprig_lite.__file__).resolve().parent.parent
RUN = ROOT / "runs" / "demo" / "run"
S = 64
JS = ROOT / "tests" / "js"  # the readers: `cd tests/js && npm ci` (gltf-validator, three)
OUT = viz.fig_dir() / "12_export"
OUT.mkdir(parents=True, exist_ok=True)
if (RUN / "checkpoints" / "last.pt").exists() and runs.read_config(RUN).size == S and not SMOKE:
    run_dir = RUN
else:
    run_dir = OUT / "run"
    if not (run_dir / "checkpoints" / "last.pt").exists():
        training.train(recipes.TrainConfig(size=S, max_steps=20 if SMOKE else None, max_minutes=None if SMOKE else 3.0,
                                           epochs=100_000, snapshot=False), run_dir, quiet=True)
print("the rig:", run_dir)

held = characters.generate(1, characters.CharacterConfig(size=S), seed=20_261_218)["bind"][0]  # (4, S, S) premultiplied
rgba = images.straight_rgba(held)  # (S, S, 4) as a picture file holds it
canvas = Image.new("RGBA", (4 * S + 90, 4 * S + 20), (0, 0, 0, 0))
canvas.paste(Image.fromarray(rgba).resize((4 * S, 4 * S), Image.NEAREST), (70, 10))
PICTURE = OUT / "character.png"
canvas.save(PICTURE)
ex = export.build(run_dir, PICTURE, fps=24)
H, W = ex.picture.shape
print(f"{W}x{H} picture: {len(ex.vertices)} vertices ({ex.hull} on the outline), {len(ex.triangles)} triangles, "
      f"{ex.m} bones, {len(ex.angles)} frames")

# %% [markdown]
# ## 1. The mesh from the alpha
#
# The outline is marching squares at alpha ½, its corners kept within half a pixel, no edge longer than the mesh
# detail; interior points lie on a grid. A plain Delaunay triangulation of these points does not know the outline:
# near a concave corner (the neck, the armpits) its triangles cross it, and dropping them leaves holes. So the
# triangulation is made **conforming**: every outline edge it lacks is split at its middle and the points are
# triangulated again, until every outline edge is a triangle's edge. Then each triangle lies wholly inside or
# outside, and those inside (their centre inside an odd number of outlines) are the mesh.

# %%
fig, ax = plt.subplots(figsize=(5, 4.5))
ax.imshow(np.asarray(canvas))
ax.triplot(ex.vertices[:, 0] - 0.5, ex.vertices[:, 1] - 0.5, ex.triangles, lw=0.5, color="k")
ax.plot(ex.vertices[:ex.hull, 0] - 0.5, ex.vertices[:ex.hull, 1] - 0.5, ".", color="tab:red", ms=3, label="outline (Spine's hull)")
ax.legend(loc="lower left", fontsize=8)
ax.set_axis_off()
viz.savefig(fig, "12_mesh")
plt.show()

# %%
# check: the triangles cover the character's pixels and hardly any other (pixel centres inside a triangle)
from skimage.draw import polygon  # noqa: E402

inside = ex.picture.alpha >= 128
covered = np.zeros_like(inside)
for tri in ex.vertices[ex.triangles] - 0.5:
    covered[polygon(tri[:, 1], tri[:, 0], inside.shape)] = True
print(f"character pixels covered {covered[inside].mean():.4f}, background pixels covered {covered[~inside].mean():.4f}")
assert covered[inside].mean() > 0.97 and covered[~inside].mean() < 0.01

# %% [markdown]
# ## 2. Weights at the vertices
#
# The rig's weights live in the model's 64² frame (`images.frame`); each vertex takes them bilinearly at its place there,
# so they stay a partition of unity. glTF's `JOINTS_0` / `WEIGHTS_0` hold 4 influences per vertex, so the exporter keeps
# the 4 largest and renormalises. What that costs, measured: the largest move of a vertex, posed with all weights
# against the 4 kept, over the demo animation.

# %%
full4 = export.kept_weights(ex.weights, ".glb")  # the 4 largest per vertex, as a dense (V, m)
all_w = export.project_lbs(ex, ex.angles)
kept = export.project_lbs(ex, ex.angles, weights=full4)
print(f"influences per vertex with weight > 0.01: mean {(ex.weights > 0.01).sum(1).mean():.1f}, max {(ex.weights > 0.01).sum(1).max()}")
print(f"4 influences instead of all: vertices move at most {np.abs(all_w - kept).max():.2f} px apart "
      f"(mean {np.linalg.norm(all_w - kept, axis=-1).mean():.3f} px) over {len(ex.angles)} frames")
fig, ax = plt.subplots(figsize=(5, 4.5))
colours = ex.weights @ viz.palette(ex.m)
ax.tripcolor(ex.vertices[:, 0], ex.vertices[:, 1], ex.triangles, facecolors=np.zeros(len(ex.triangles)), alpha=0)
ax.scatter(ex.vertices[:, 0], ex.vertices[:, 1], c=np.clip(colours, 0, 1), s=14)
ax.set_xlim(0, W)
ax.set_ylim(H, 0)
ax.set_aspect("equal")
ax.set_title("each vertex coloured by its weights", fontsize=9)
ax.set_axis_off()
viz.savefig(fig, "12_vertex_weights")
plt.show()

# %% [markdown]
# ## 3. Bones from the hierarchy
#
# `rigging.Rig.from_weights` reads each channel's pivot off its boundary with its parent and the hierarchy off the
# shared boundaries (notebook 08); the exporter lists the bones parents first, named `bone00`, `bone01`, … in that
# order. glTF: one node per bone at its pivot, its inverse bind matrix the translation back. Spine: a `root` bone at
# the skeleton's origin with the rig's bones under it, each at its pivot relative to its parent.

# %%
fig, ax = plt.subplots(figsize=(5, 4.5))
ax.imshow(np.asarray(canvas))
for c, p in enumerate(ex.parents):
    if p >= 0:
        ax.plot(*zip(ex.joints[p] - 0.5, ex.joints[c] - 0.5), color="k", lw=1.5)
ax.scatter(ex.joints[:, 0] - 0.5, ex.joints[:, 1] - 0.5, c=viz.palette(ex.m), s=40, edgecolors="k", zorder=3)
ax.set_axis_off()
viz.savefig(fig, "12_bones")
plt.show()
print("parents:", ex.parents.tolist())
assert all(p < c for c, p in enumerate(ex.parents))  # parents before children

# %% [markdown]
# ## 4. The formats' conventions
#
# | | our pictures | glTF 2.0 | Spine 4.x |
# |---|---|---|---|
# | y | down | up: a vertex at pixel (x, y) is at (x, −y) · 0.01 | up, pixels, the origin at the picture's bottom centre |
# | texture v | — | 0 at the image's top row | 0 at the region's top row |
# | a positive angle of ours (clockwise on screen) | θ | a rotation of −θ about z (a unit quaternion, keys the short way round) | a rotate key of −θ degrees, an offset from the setup pose |
# | weights | a partition of unity per pixel | the 4 largest, renormalised | those ≥ 0.01, renormalised, as (bone, x, y, weight) in the bone's setup frame |
#
# Both formats put v = 0 at the top, as images do: flipping V still passes the validator, so only a render shows it
# (section 5).

# %%
written = [export.write(ex, OUT / f"character{suffix}") for suffix in (".glb", ".gltf", ".json")]
for files in written:
    print(", ".join(f"{f.name} ({f.stat().st_size / 1024:.0f} KB)" for f in files))
doc = json.loads((OUT / "character.json").read_text())
print("Spine bones:", [b["name"] for b in doc["bones"]][:5], "…; skins:", [s["name"] for s in doc["skins"]])

# %% [markdown]
# ## 5. Readers we did not write
#
# The Khronos glTF validator reads the `.glb`; three.js loads it in node (`GLTFLoader`), plays its clip
# (`AnimationMixer`) and skins its vertices (`SkinnedMesh.applyBoneTransform`), which we compare with our own LBS
# of the same mesh and weights; then three.js draws it in headless Chromium beside the project's render of the picture
# (our image LBS, every pixel moved by the rig's weights). Each needs its reader installed (`cd tests/js && npm ci`;
# `apt-get install chromium` and `pip install playwright`): a cell whose reader is missing says so.

# %%
have_node = shutil.which("node") is not None and (JS / "node_modules" / "three").is_dir()
if have_node:
    report = json.loads(subprocess.run(["node", str(JS / "validate.mjs"), str(OUT / "character.glb")], capture_output=True,
                                       text=True, check=True).stdout)["issues"]
    print(f"validator: {report['numErrors']} errors, {report['numWarnings']} warnings, {report['numInfos']} infos",
          [m["code"] for m in report["messages"]])
    assert report["numErrors"] == 0
    frames = [0, len(ex.angles) // 3, 2 * len(ex.angles) // 3]
    out = subprocess.run(["node", str(JS / "pose.mjs"), str(OUT / "character.glb"), *(str(f / ex.fps) for f in frames)],
                         capture_output=True, text=True, check=True)
    for f, posed in zip(frames, json.loads(out.stdout)["frames"]):
        err = np.abs(np.asarray(posed) / [export.UNITS, -export.UNITS] - kept[f]).max()
        print(f"frame {f}: three.js's skinned vertices within {err:.1e} px of ours")
        assert err < 0.5
else:
    print("node or tests/js/node_modules missing: `cd tests/js && npm ci` to run the validator and three.js here")

# %%
try:
    import playwright  # noqa: F401

    have_browser = have_node and export.find_chromium() is not None
except ImportError:
    have_browser = False
if have_browser:
    frames = [0, len(ex.angles) // 4, len(ex.angles) // 2]
    shots = export.browser_frames(OUT / "character.glb", [f / ex.fps for f in frames], JS, (W, H))
    mesh_drawn = export.mesh_render(ex, ex.angles[frames])  # the same mesh, drawn by us
    lbs = export.project_render(ex, ex.angles[frames])  # the picture, every pixel moved by the rig's weights
    lbs = (lbs[:, :3] + 1 - lbs[:, 3:]).permute(0, 2, 3, 1).numpy()
    to_mesh, to_lbs = export.psnr_on_character(shots, mesh_drawn), export.psnr_on_character(shots, lbs)
    fig, axs = plt.subplots(3, len(frames), figsize=(2.4 * len(frames), 7))
    for k, f in enumerate(frames):
        for row, (img, label) in enumerate(((shots[k], f"three.js, frame {f}"), (mesh_drawn[k], f"our mesh: {to_mesh[k]:.1f} dB"),
                                            (lbs[k], f"our image LBS: {to_lbs[k]:.1f} dB"))):
            axs[row, k].imshow(img)
            axs[row, k].set_title(label, fontsize=8)
        print(f"frame {f}: the browser's render against our drawing of the mesh {to_mesh[k]:.1f} dB, against our image LBS "
              f"{to_lbs[k]:.1f} dB (PSNR on the character's pixels)")
    for ax in axs.ravel():
        ax.set_axis_off()
    viz.savefig(fig, "12_browser")
    plt.show()
    assert min(to_mesh) > 30
    doc, binary = export.gltf_document(ex, embed_uri=False)  # the mistake the validator cannot see: V flipped
    (OUT / "flipped.glb").write_bytes(export.glb_bytes(doc, export.flipped_v(doc, binary)))
    wrong = export.psnr_on_character(export.browser_frames(OUT / "flipped.glb", [0.0], JS, (W, H)), mesh_drawn[:1])[0]
    print(f"the same file with V flipped: {wrong:.1f} dB at frame 0")
    assert wrong < to_mesh[0] - 10
else:
    print("chromium, playwright or tests/js/node_modules missing: the browser's render is skipped")

# %% [markdown]
# Against our drawing of the same mesh the browser differs only where a GPU rounds differently (which pixel centres an
# edge takes). Against the project's image LBS it differs by more, and that is the mesh itself: its outline at alpha ½
# against the picture's soft edge, weights interpolated between vertices (4 per vertex) against per-pixel weights, and
# overlaps, which a mesh draws in triangle order and our LBS averages.
#
# ## Exercises
#
# 1. Export with `--mesh-detail 4` and `--mesh-detail 16`: how do the triangle count and the 4-influence error change?
# 2. Load `character.glb` in https://gltf-viewer.donmccurdy.com or Blender (File → Import → glTF) and play "demo".
# 3. Write a poses file (`{"degrees": [[…], …]}`, one row per frame, in the bones' order) that waves one arm, and export it.
