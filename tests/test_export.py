"""`deeprig-lite export`: the mesh, glTF 2.0 checked by readers we did not write (pygltflib, the Khronos validator,
three.js in node), Spine 4.x checked by its documented structure and a small reader of ours, and bad input."""

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from helpers import ROOT, SMALL, straight_rgba
from PIL import Image

from deeprig_lite import characters, cli, export, recipes, training

JS = ROOT / "tests" / "js"
HAVE_JS = shutil.which("node") is not None and (JS / "node_modules" / "three").is_dir() and (JS / "node_modules" / "gltf-validator").is_dir()
needs_js = pytest.mark.skipif(not HAVE_JS and not os.environ.get("CI"),
                              reason="node and tests/js/node_modules (cd tests/js && npm ci) are not here; CI installs them")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("export") / "run"
    training.train(recipes.TrainConfig(max_steps=6, **{**SMALL, "size": 32, "m": 6}), out, quiet=True)
    return out


@pytest.fixture(scope="module")
def picture(tmp_path_factory):
    """A held-out Dataset A character drawn 4x on a wider canvas (a picture the run never saw)."""
    bind = characters.generate(1, characters.CharacterConfig(size=32), seed=11)["bind"][0]
    big = Image.fromarray(straight_rgba(bind)).resize((128, 128), Image.NEAREST)
    canvas = Image.new("RGBA", (170, 140), (0, 0, 0, 0))
    canvas.paste(big, (30, 6))
    path = tmp_path_factory.mktemp("picture") / "me.png"
    canvas.save(path)
    return path


@pytest.fixture(scope="module")
def built(run, picture):
    return export.build(run, picture, fps=12, seconds=2)


def test_the_mesh_covers_the_character_with_its_outline_first(built):
    ex = built
    alpha = ex.picture.alpha >= 128
    v, t = ex.vertices, ex.triangles
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    e1, e2 = (b - a) * [1, -1], (c - a) * [1, -1]
    area_up = (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) / 2
    assert (area_up > 0).all()  # counter-clockwise with y up
    from skimage.draw import polygon

    covered = np.zeros_like(alpha)
    for tri in v[t] - 0.5:  # pixel centres inside each triangle
        covered[polygon(tri[:, 1], tri[:, 0], alpha.shape)] = True
    assert covered[alpha].mean() > 0.97 and covered[~alpha].mean() < 0.005  # the character's pixels, hardly any other
    hull = v[:ex.hull]
    assert np.linalg.norm(np.diff(hull, axis=0), axis=1).max() <= 1.5 * 128 / 24 + 1e-6  # an ordered outline
    assert set(np.unique(t)) == set(range(len(v)))
    np.testing.assert_allclose(ex.weights.sum(1), 1, atol=1e-6)
    assert ex.angles.shape == (24, ex.m) and (ex.parents[1:] < np.arange(1, ex.m)).all()  # 2 s at 12 fps; parents first


def _gltf_pose(path: Path, frame: int) -> np.ndarray:
    """Our own reading of a written glTF through pygltflib: the node tree's FK at `frame`'s keys, the skin's matrices,
    and the 4 weights per vertex -> posed vertices in pixels `(V, 2)`."""
    import pygltflib

    g = pygltflib.GLTF2().load(str(path))
    blob = g.binary_blob() if path.suffix == ".glb" else None
    if blob is None:
        import base64

        blob = base64.b64decode(g.buffers[0].uri.split(",", 1)[1])

    def read(i):
        acc = g.accessors[i]
        view = g.bufferViews[acc.bufferView]
        dtype = {5126: np.float32, 5123: np.uint16, 5125: np.uint32}[acc.componentType]
        width = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}[acc.type]
        return np.frombuffer(blob, dtype, acc.count * width, view.byteOffset + (acc.byteOffset or 0)).reshape(acc.count, width)

    prim = g.meshes[0].primitives[0]
    pos, J, Wt = read(prim.attributes.POSITION), read(prim.attributes.JOINTS_0), read(prim.attributes.WEIGHTS_0)
    skin = g.skins[0]
    ibm = read(skin.inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1)  # column-major
    rot = {}
    for ch in g.animations[0].channels:
        rot[ch.target.node] = read(g.animations[0].samplers[ch.sampler].output)[frame]
    parent = {c: i for i, n in enumerate(g.nodes) for c in (n.children or [])}

    def local(i):
        n = g.nodes[i]
        x, y, z, w = rot.get(i, n.rotation or [0, 0, 0, 1])
        R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        M = np.eye(4)
        M[:3, :3], M[:3, 3] = R, n.translation or [0, 0, 0]
        return M

    def world(i):
        return world(parent[i]) @ local(i) if i in parent else local(i)

    skinning = np.stack([world(j) @ ibm[k] for k, j in enumerate(skin.joints)])  # (m, 4, 4)
    homo = np.concatenate([pos, np.ones((len(pos), 1))], 1)  # (V, 4)
    moved = np.einsum("vkij,vj->vki", skinning[J.astype(int)], homo)  # (V, 4, 4)
    posed = (Wt[..., None] * moved).sum(1)[:, :2]
    return posed / [export.UNITS, -export.UNITS]


def _top4(ex) -> np.ndarray:
    return export.kept_weights(ex.weights, ".glb")


@pytest.mark.parametrize("suffix", [".glb", ".gltf"])
def test_gltf_reads_back_and_poses_as_our_skinning(built, tmp_path, suffix):
    path = export.write(built, tmp_path / f"rig{suffix}")[0]
    for frame in (0, 5, 17):
        ours = export.project_lbs(built, built.angles[frame], weights=_top4(built))[0]
        np.testing.assert_allclose(_gltf_pose(path, frame), ours, atol=0.01)  # pixels
    assert np.abs(_gltf_pose(path, 5) - built.vertices).max() > 1  # the animation moves the mesh
    doc = export.gltf_document(built, embed_uri=False)[0]
    for sampler in doc["animations"][0]["samplers"]:  # unit quaternions, consecutive keys the short way round
        q = np.frombuffer(export.gltf_document(built, False)[1], np.float32, len(built.angles) * 4,
                          doc["bufferViews"][doc["accessors"][sampler["output"]]["bufferView"]]["byteOffset"]).reshape(-1, 4)
        np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1, atol=1e-6)
        assert (np.sum(q[1:] * q[:-1], 1) > 0).all()


@needs_js
def test_the_khronos_validator_finds_no_error_and_three_js_poses_it_as_we_do(built, tmp_path):
    glb = export.write(built, tmp_path / "rig.glb")[0]
    gltf = export.write(built, tmp_path / "rig.gltf")[0]
    for path in (glb, gltf):
        out = subprocess.run(["node", str(JS / "validate.mjs"), str(path)], capture_output=True, text=True, check=True)
        issues = json.loads(out.stdout)["issues"]
        assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues["messages"]
    frames = (0, 7, 13)
    out = subprocess.run(["node", str(JS / "pose.mjs"), str(glb), *(str(f / built.fps) for f in frames)], capture_output=True,
                         text=True, check=True)
    three = json.loads(out.stdout)
    assert three["bones"] == built.m
    for f, posed in zip(frames, three["frames"]):
        ours = export.project_lbs(built, built.angles[f], weights=_top4(built))[0]
        err = np.abs(np.asarray(posed) / [export.UNITS, -export.UNITS] - ours).max()
        assert err < 0.5, (f, err)  # pixels


def _spine_pose(doc: dict, frame: int) -> np.ndarray:
    """A small reader of ours: the bones' FK (setup translation, setup rotation + the frame's rotate key) and the weighted
    mesh's bone-local vertices blended -> posed vertices in Spine's coordinates `(V, 2)`."""
    bones = doc["bones"]
    index = {b["name"]: i for i, b in enumerate(bones)}
    keys = doc["animations"]["demo"]["bones"]
    world = []
    for b in bones:
        deg = b.get("rotation", 0.0) + (keys[b["name"]]["rotate"][frame]["value"] if b["name"] in keys else 0.0)
        c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
        M = np.array([[c, -s, b.get("x", 0.0)], [s, c, b.get("y", 0.0)], [0, 0, 1]])
        world.append(world[index[b["parent"]]] @ M if "parent" in b else M)
    att = doc["skins"][0]["attachments"]["character"][doc["slots"][0]["attachment"]]
    flat, out, i = att["vertices"], [], 0
    while i < len(flat):
        n, p = flat[i], np.zeros(2)
        for k in range(n):
            bone, x, y, w = flat[i + 1 + 4 * k:i + 5 + 4 * k]
            p += w * (world[bone] @ [x, y, 1])[:2]
        out.append(p)
        i += 1 + 4 * n
    return np.array(out)


def test_spine_has_the_4x_structure_and_our_reader_poses_it_as_we_do(built, tmp_path):
    skel, atlas, png = export.write(built, tmp_path / "rig.json")
    doc = json.loads(skel.read_text())
    assert set(doc) >= {"skeleton", "bones", "slots", "skins", "animations"} and isinstance(doc["skins"], list)
    names = [b["name"] for b in doc["bones"]]
    assert names[0] == "root" and all(names.index(b["parent"]) < i for i, b in enumerate(doc["bones"]) if "parent" in b)
    att = doc["skins"][0]["attachments"]["character"][doc["slots"][0]["attachment"]]
    V = len(built.vertices)
    assert att["type"] == "mesh" and len(att["uvs"]) == 2 * V and att["hull"] == built.hull
    assert max(att["triangles"]) == V - 1 and len(att["triangles"]) % 3 == 0
    flat, i, sums = att["vertices"], 0, []
    while i < len(flat):  # count, (bone, x, y, weight)*
        n = flat[i]
        infl = np.array(flat[i + 1:i + 1 + 4 * n]).reshape(n, 4)
        assert ((infl[:, 0] >= 1) & (infl[:, 0] < len(names))).all()
        sums.append(infl[:, 3].sum())
        i += 1 + 4 * n
    assert len(sums) == V and np.allclose(sums, 1, atol=1e-4)
    page = atlas.read_text().splitlines()
    assert page[0] == png.name and Image.open(png).size == built.picture.shape[::-1] and att["path"] in page
    # the reader poses the skeleton as our LBS poses the mesh with the weights Spine keeps
    kept = export.kept_weights(built.weights, ".json")
    for frame in (0, 9):
        ours = export.to_spine(built, export.project_lbs(built, built.angles[frame], weights=kept)[0])
        np.testing.assert_allclose(_spine_pose(doc, frame), ours, atol=0.05)
    uv = np.array(att["uvs"]).reshape(-1, 2)  # v = 0 at the image's top, as Spine keeps it
    top, bottom = np.argmin(built.vertices[:, 1]), np.argmax(built.vertices[:, 1])
    assert uv[top, 1] == pytest.approx(built.vertices[top, 1] / built.picture.shape[0], abs=1e-5) and uv[top, 1] < uv[bottom, 1]


def test_export_on_the_command_line_and_its_bad_input(run, picture, tmp_path, capsys):
    code = cli.main(["export", "--run", str(run), "--image", str(picture), "--out", str(tmp_path / "a.glb"), "--fps", "12"])
    assert code == 0 and (tmp_path / "a.glb").exists() and "15 bones" not in capsys.readouterr().out
    poses = tmp_path / "poses.json"
    poses.write_text(json.dumps({"degrees": [[0.0] * 6, [10.0] * 6, [20.0] * 6]}))
    assert cli.main(["export", "--run", str(run), "--image", str(picture), "--out", str(tmp_path / "p.json"), "--animation", str(poses)]) == 0
    doc = json.loads((tmp_path / "p.json").read_text())
    assert [k["value"] for k in doc["animations"]["demo"]["bones"]["bone01"]["rotate"]] == [0.0, -10.0, -20.0]
    capsys.readouterr()
    one = tmp_path / "one"
    training.train(recipes.TrainConfig(max_steps=1, **{**SMALL, "size": 32, "m": 1}), one, quiet=True)
    Image.fromarray((np.random.default_rng(0).random((60, 60, 3)) * 255).astype(np.uint8)).save(tmp_path / "busy.jpg")
    (tmp_path / "bad.json").write_text("[[1, 2]]")
    cases = [(run, picture, "x.fbx", "unknown format"), (tmp_path / "nothing", picture, "x.glb", "not a run directory"),
             (one, picture, "x.glb", "one channel"), (run, tmp_path / "busy.jpg", "x.glb", "not one plain colour"),
             (run, tmp_path / "missing.png", "x.glb", "no image file")]
    for run_dir, image, out, says in cases:
        code = cli.main(["export", "--run", str(run_dir), "--image", str(image), "--out", str(tmp_path / out)])
        err = capsys.readouterr().err
        assert code == 2 and says in err and err.count("\n") == 1, (out, err)
        assert not (tmp_path / out).exists() and not list(tmp_path.glob("*.tmp*"))
    code = cli.main(["export", "--run", str(run), "--image", str(picture), "--out", str(tmp_path / "y.glb"), "--animation", str(tmp_path / "bad.json")])
    assert code == 2 and "needs frames of 6 finite angles" in capsys.readouterr().err and not (tmp_path / "y.glb").exists()


def _have_browser() -> bool:
    try:
        import playwright  # noqa: F401
    except ImportError:
        return False
    return HAVE_JS and export.find_chromium() is not None


@pytest.mark.skipif(not _have_browser() and not os.environ.get("CI"),
                    reason="chromium, playwright and tests/js/node_modules are not here; CI installs them")
def test_a_browser_draws_the_exported_rig_as_the_project_does(run, picture, tmp_path):
    # three.js in headless Chromium against our own drawing of the same mesh (`export.mesh_render`): the bind pose and two
    # animated frames; a file with V flipped, which the validator passes, falls far below
    poses = tmp_path / "poses.json"
    poses.write_text(json.dumps({"degrees": [[0.0] * 6, [25.0, -20, 30, -25, 20, 35], [-30.0, 25, -20, 30, -35, 20]]}))
    ex = export.build(run, picture, animation=str(poses), fps=1)
    glb = export.write(ex, tmp_path / "rig.glb")[0]
    H, W = ex.picture.shape
    doc, binary = export.gltf_document(ex, embed_uri=False)
    (tmp_path / "flipped.glb").write_bytes(export.glb_bytes(doc, export.flipped_v(doc, binary)))  # valid, and wrong
    shots, flipped = (export.browser_frames(path, [0, 1, 2], JS, (W, H)) for path in (glb, tmp_path / "flipped.glb"))
    ours = export.mesh_render(ex, ex.angles)  # (3, H, W, 3) over white
    right, wrong = export.psnr_on_character(shots, ours), export.psnr_on_character(flipped, ours)
    assert min(right) > 30 and max(wrong) < min(right) - 10, (right, wrong)
    assert np.mean((shots[1] - shots[0]) ** 2) > 10 * np.mean((shots[1] - ours[1]) ** 2)  # the pose moved the drawing
