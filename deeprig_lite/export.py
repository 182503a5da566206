"""Rigs out to animation tools: a character's mesh, attachment weights, bones and an animation as glTF 2.0 (`.glb`,
`.gltf`) or a Spine 4.x skeleton (`.json` with its `.atlas` and `.png`) — `deeprig-lite export`.

`build` reads the picture as every command does (`images`), runs the run's rig on it and reads joints and hierarchy
off the weights (`rigging.Rig.from_weights`, parents before children). The mesh is triangulated from the picture's
alpha: the outlines (marching squares at alpha 1/2, corners within half a pixel, edges of at most `detail` pixels),
interior points on a grid of `detail` pixels, scipy's Delaunay triangulation of them made conforming (an outline edge
the triangulation lacks is split at its middle, until none is), and the triangles inside the outlines kept. The
weights are the rig's, sampled at the vertices (bilinear in the model's frame): glTF keeps the 4 largest per vertex,
Spine those of at least `SPINE_MIN_WEIGHT`; both renormalised to sum to 1.

Coordinates: the picture's pixels run x right, y down, `[0, W] × [0, H]` edge to edge. Both formats are y-up, and
both keep the texture's v = 0 at the image's top row. glTF: `(x, -y) * UNITS`, the bind pose with each joint node
at its pivot (unrotated) and its inverse bind matrix the translation back; an angle θ of ours (clockwise on screen,
`transforms`) is a rotation of -θ about z. Spine: bone-local setup coordinates in pixels, the skeleton's origin at
the picture's bottom centre, rotate keys as offsets from the setup pose in degrees (counter-clockwise, so -θ).

`project_lbs` is the project's own linear blend skinning of the exported mesh with the exported weights (the
reference the readers' poses are checked against, `tests/test_export.py`).
"""

import base64
import http.server
import json
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

UNITS = 0.01  # glTF units per picture pixel
TOP_K = 4  # glTF: influences per vertex (JOINTS_0 / WEIGHTS_0)
SPINE_MIN_WEIGHT = 0.01  # Spine: smaller weights are dropped
MESH_ROUNDS = 8  # rounds of outline edges split where the Delaunay triangulation lacks them
FORMATS = (".glb", ".gltf", ".json")


class ExportError(ValueError):
    """Input that cannot be exported (the message says why)."""


@dataclass
class Export:
    """What both writers take. Positions in the picture's pixels (x right, y down, edges at 0 and W, H)."""

    framed: "object"  # images.Framed: the picture and the square of it the rig saw
    vertices: np.ndarray  # (V, 2)
    triangles: np.ndarray  # (T, 3) int, counter-clockwise once y points up
    hull: int  # the first `hull` vertices are the largest outline, in order
    weights: np.ndarray  # (V, m) the rig's weights at the vertices (a partition of unity)
    parents: np.ndarray  # (m,) parents before children, -1 for the root
    joints: np.ndarray  # (m, 2) pivots
    angles: np.ndarray  # (F, m) local angles per frame, radians, ours (clockwise on screen)
    fps: float = 24.0
    names: list = field(default_factory=list)
    model_weights: torch.Tensor | None = None  # (m, S, S) the rig's weights in the model's frame

    @property
    def picture(self):
        return self.framed.picture

    @property
    def m(self) -> int:
        return int(self.parents.size)


# --------------------------------------------------------------------------------------------------
# the mesh


def mesh(alpha: np.ndarray, peak: int, detail: float) -> tuple:
    """`(vertices (V, 2), triangles (T, 3), hull)` of the character in `alpha (H, W)`: see the module docstring."""
    from matplotlib.path import Path as MplPath
    from scipy import ndimage
    from scipy.spatial import Delaunay
    from skimage import measure

    H, W = alpha.shape
    inside = np.asarray(alpha, np.float32) >= peak / 2  # (H, W)
    padded = np.pad(inside.astype(np.float32), 1)  # outlines close at the picture's edges
    contours = sorted(measure.find_contours(padded, 0.5), key=len, reverse=True)
    if not contours:
        raise ExportError("the picture has no character to mesh")
    outlines = []
    for c in contours:
        if len(c) < 8 and outlines:
            continue
        poly = measure.approximate_polygon(c, tolerance=0.5)[:-1]  # (k, 2) row, col: corners kept within half a pixel
        pts = []
        for a, b in zip(poly, np.roll(poly, -1, 0)):  # no outline edge longer than `detail`
            k = max(1, int(np.ceil(np.linalg.norm(b - a) / detail)))
            pts.extend(a + (b - a) * t for t in np.arange(k) / k)
        pts = np.clip(np.asarray(pts)[:, ::-1] - 1 + 0.5, 0, [W, H])  # (k, 2) x, y in the picture's edge coordinates
        _, first = np.unique(pts.round(6), axis=0, return_index=True)
        pts = pts[np.sort(first)]  # each point once, in order
        if len(pts) >= 3:
            outlines.append(pts)
    depth = ndimage.distance_transform_edt(inside)
    ys, xs = np.mgrid[detail / 2:H:detail, detail / 2:W:detail]
    grid = np.stack([xs.ravel(), ys.ravel()], 1)
    keep = depth[np.clip(grid[:, 1].astype(int), 0, H - 1), np.clip(grid[:, 0].astype(int), 0, W - 1)] >= detail / 2
    grid = grid[keep]
    for _ in range(MESH_ROUNDS):  # a conforming Delaunay: split each outline edge the triangulation lacks, until none
        vertices = np.concatenate([*outlines, grid])
        tri = Delaunay(vertices).simplices  # (T, 3)
        edges = {tuple(e) for e in np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), 1).tolist()}
        start, grown = 0, False
        for k, pts in enumerate(outlines):
            n = len(pts)
            missing = [i for i in range(n) if tuple(sorted((start + i, start + (i + 1) % n))) not in edges]
            start += n
            if missing:
                mids = (pts[missing] + pts[[(i + 1) % n for i in missing]]) / 2
                outlines[k] = np.insert(pts, np.array(missing) + 1, mids, axis=0)
                grown = True
        if not grown:
            break
    hull = len(outlines[0])
    # every outline edge is a triangle's edge now: a triangle is on the character where its centre is inside an odd
    # number of outlines (holes are outlines inside outlines)
    centres = vertices[tri].mean(1)  # (T, 2)
    crossings = sum(MplPath(pts).contains_points(centres).astype(int) for pts in outlines)
    tri = tri[crossings % 2 == 1]
    e1, e2 = vertices[tri[:, 1]] - vertices[tri[:, 0]], vertices[tri[:, 2]] - vertices[tri[:, 0]]
    area = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]  # y down
    tri, area = tri[np.abs(area) > 1e-3], area[np.abs(area) > 1e-3]  # no slivers of collinear outline points
    tri = np.where((area > 0)[:, None], tri[:, ::-1], tri)  # counter-clockwise with y up
    used = np.unique(tri)
    if len(used) < len(vertices):  # drop vertices no triangle uses (the hull's stay first, in order)
        keep_v = np.zeros(len(vertices), bool)
        keep_v[used] = True
        keep_v[:hull] = True
        remap = np.cumsum(keep_v) - 1
        vertices, tri = vertices[keep_v], remap[tri]
    if len(tri) == 0:
        raise ExportError("the character is too thin to mesh at this --mesh-detail; give a smaller one")
    return vertices.astype(np.float64), tri.astype(np.int64), hull


# --------------------------------------------------------------------------------------------------
# from a run and a picture


def build(run_dir, image, animation: str = "demo", fps: float = 24.0, detail: float | None = None, seconds: float = 4.0) -> Export:
    """Read `image`, rig it with the run's model and mesh it; the animation is `demo` (each joint's swing,
    `rigging.wave_motion`, over `seconds`) or a poses file (`read_poses`)."""
    from . import images, metrics, rigging, runs

    rig, cfg = runs.load_run(run_dir)
    if cfg.m < 2:
        raise ExportError(f"the run in {run_dir} has one channel: a rig needs at least two bones")
    framed = images.frame(images.read(image), cfg.size, runs.framing(run_dir, cfg))
    w = metrics.learned_weights(rig, framed.bind)[0]  # (m, S, S)
    character = rigging.Rig.from_weights(framed.bind[0], w)  # parents before children, weights moved as the rig moves them
    picture = framed.picture
    H, W = picture.shape
    detail = float(detail or max(4.0, round(max(H, W) / 24)))
    if detail <= 0:
        raise ExportError(f"--mesh-detail must be positive, got {detail}")
    vertices, triangles, hull = mesh(picture.alpha, picture.peak, detail)
    vw = framed.weights_at(character.weights, vertices)  # (V, m)
    vw = vw / vw.sum(1, keepdims=True)
    joints = framed.to_picture(character.skeleton.joints)  # (m, 2)
    m = character.skeleton.P
    if animation == "demo":
        frames = max(2, int(round(seconds * fps)))
        angles = rigging.wave_motion(m, frames, amplitude=0.35).numpy().astype(np.float64)
    else:
        angles = read_poses(animation, m)
    names = [f"bone{j:02d}" for j in range(m)]
    return Export(framed, vertices, triangles, hull, vw, character.skeleton.parents.copy(), joints, angles, fps, names,
                  character.weights)


def read_poses(path, m: int) -> np.ndarray:
    """A poses file: JSON `{"degrees": [[m local angles], ...]}` (or the bare list), one row per frame, in the order of
    the exported bones (`bone00` …), our convention (clockwise on screen) -> `(F, m)` radians."""
    p = Path(path)
    if not p.exists():
        raise ExportError(f"--animation: no poses file at {p} (give demo or a JSON file)")
    try:
        data = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ExportError(f"--animation {p}: not JSON ({e})") from e
    rows = data.get("degrees") if isinstance(data, dict) else data
    a = np.asarray(rows, dtype=np.float64) if rows is not None else np.zeros((0,))
    if a.ndim != 2 or a.shape[1] != m or len(a) < 1 or not np.isfinite(a).all():
        raise ExportError(f"--animation {p}: needs frames of {m} finite angles in degrees, got shape {a.shape}")
    return np.radians(a)


# --------------------------------------------------------------------------------------------------
# the project's own skinning of the exported mesh


def world_transforms(ex: Export, angles: np.ndarray) -> np.ndarray:
    """Our forward kinematics in the picture's pixels: `(F, m, 2, 3)` for angles `(F, m)`."""
    from .skeleton import forward_kinematics

    return forward_kinematics(torch.as_tensor(angles), torch.as_tensor(ex.joints), ex.parents).numpy()


def project_lbs(ex: Export, angles: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """The mesh's vertices posed by our LBS (Eq. 2.1) with `weights (V, m)` (default the exported ones): `(F, V, 2)`."""
    T = world_transforms(ex, np.atleast_2d(angles))  # (F, m, 2, 3)
    w = ex.weights if weights is None else weights
    moved = np.einsum("fmij,vj->fvmi", T[..., :2], ex.vertices) + T[:, None, :, :, 2]  # (F, V, m, 2)
    return np.einsum("vm,fvmi->fvi", w, moved)


def project_render(ex: Export, angles: np.ndarray) -> torch.Tensor:
    """The picture posed by our image LBS (`skinning.render_skinned`, each pixel moved by the rig's weights there):
    `(F, 4, H, W)` premultiplied, for angles `(F, m)` — what the project draws, beside which a reader's render is
    judged."""
    from . import images, skinning

    H, W = ex.picture.shape
    w = torch.cat([ex.framed.weights_rows(ex.model_weights, r, min(H, r + images.STRIP)) for r in range(0, H, images.STRIP)], 1)
    a = torch.as_tensor(ex.picture.alpha.astype(np.float32) / ex.picture.peak)  # (H, W)
    rgb = torch.as_tensor(ex.picture.rgb.astype(np.float32) / ex.picture.peak).permute(2, 0, 1)  # (3, H, W)
    bind = torch.cat([rgb * a, a[None]])[None]  # (1, 4, H, W)
    T = torch.as_tensor(world_transforms(ex, np.atleast_2d(angles)), dtype=torch.float32)  # (F, m, 2, 3) edge coordinates
    T = torch.cat([T[..., :2], T[..., 2:] + (T[..., :2] @ torch.full((2, 1), 0.5)) - 0.5], -1)  # ... pixel centres at integers
    return skinning.render_skinned(bind, w[None], T[None])[0]


def mesh_render(ex: Export, angles: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """The exported mesh drawn by us: its vertices posed by `project_lbs` (default with the 4 weights glTF keeps), each
    pixel centre inside a triangle coloured by the picture at the interpolated UV (bilinear, straight alpha, as a GPU
    samples a texture), triangles blended over white in index order (as three.js draws them) -> `(F, H, W, 3)`."""
    H, W = ex.picture.shape
    weights = kept_weights(ex.weights, ".glb") if weights is None else weights
    tex = np.concatenate([ex.picture.rgb, ex.picture.alpha[..., None]], -1).astype(np.float64) / ex.picture.peak  # (H, W, 4)
    uv = ex.vertices / [W, H]
    frames = []
    for posed in project_lbs(ex, np.atleast_2d(angles), weights):  # (V, 2)
        img = np.ones((H, W, 3))
        for tri in ex.triangles:
            p = posed[tri]  # (3, 2)
            x0, y0 = np.floor(p.min(0)).astype(int)
            x1, y1 = np.ceil(p.max(0)).astype(int)
            x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
            if x1 <= x0 or y1 <= y0:
                continue
            ys, xs = np.mgrid[y0:y1, x0:x1]
            c = np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5], 1)  # pixel centres
            M = np.array([p[1] - p[0], p[2] - p[0]]).T  # (2, 2)
            if abs(np.linalg.det(M)) < 1e-9:
                continue
            b12 = np.linalg.solve(M, (c - p[0]).T).T  # (K, 2)
            bary = np.concatenate([1 - b12.sum(1, keepdims=True), b12], 1)  # (K, 3)
            on = (bary >= -1e-9).all(1)
            if not on.any():
                continue
            t = bary[on] @ uv[tri] * [W, H] - 0.5  # texel index coordinates
            i0 = np.clip(np.floor(t).astype(int), 0, [W - 1, H - 1])
            i1 = np.minimum(i0 + 1, [W - 1, H - 1])
            f = np.clip(t - i0, 0, 1)
            sample = (tex[i0[:, 1], i0[:, 0]] * ((1 - f[:, 0]) * (1 - f[:, 1]))[:, None]
                      + tex[i0[:, 1], i1[:, 0]] * (f[:, 0] * (1 - f[:, 1]))[:, None]
                      + tex[i1[:, 1], i0[:, 0]] * ((1 - f[:, 0]) * f[:, 1])[:, None]
                      + tex[i1[:, 1], i1[:, 0]] * (f[:, 0] * f[:, 1])[:, None])  # (K, 4) straight RGBA
            yy, xx = ys.ravel()[on], xs.ravel()[on]
            a = sample[:, 3:]
            img[yy, xx] = sample[:, :3] * a + img[yy, xx] * (1 - a)
        frames.append(img)
    return np.stack(frames).astype(np.float32)


def psnr_on_character(a: np.ndarray, b: np.ndarray) -> list:
    """PSNR (dB) of renders over white `(F, H, W, 3)`, frame by frame, on the pixels that either draws (not white)."""
    out = []
    for x, y in zip(a, b):
        drawn = (x < 0.99).any(-1) | (y < 0.99).any(-1)  # (H, W)
        out.append(float(10 * np.log10(1 / max(np.mean((x[drawn] - y[drawn]) ** 2), 1e-12))))
    return out


def top_k(weights: np.ndarray, k: int = TOP_K) -> tuple:
    """`(joints (V, k) int, weights (V, k))`: each vertex's k largest weights renormalised (ties: the lower index)."""
    idx = np.argsort(-weights, axis=1, kind="stable")[:, :k]
    w = np.take_along_axis(weights, idx, 1)
    w = w / w.sum(1, keepdims=True)
    return idx, w


def kept_weights(weights: np.ndarray, suffix: str) -> np.ndarray:
    """The weights `(V, m)` as the format of `suffix` keeps them, as a dense `(V, m)`: glTF (`.glb`, `.gltf`) the 4
    largest per vertex, Spine (`.json`) those of at least `SPINE_MIN_WEIGHT` (the largest where none is); renormalised."""
    if suffix in (".glb", ".gltf"):
        idx, w = top_k(weights)
        out = np.zeros_like(weights)
        np.put_along_axis(out, idx, w, 1)
        return out
    out = np.where(weights >= SPINE_MIN_WEIGHT, weights, 0.0)
    none = out.sum(1) == 0
    out[none, weights[none].argmax(1)] = weights[none].max(1)
    return out / out.sum(1, keepdims=True)


# --------------------------------------------------------------------------------------------------
# glTF 2.0


def _quaternions(angles: np.ndarray) -> np.ndarray:
    """Our angles `(F,)` -> unit quaternions `(F, 4)` (x, y, z, w) about +z with y up (so -θ), each key within 180° of the
    one before (the shorter way)."""
    q = np.stack([np.zeros_like(angles), np.zeros_like(angles), np.sin(-angles / 2), np.cos(-angles / 2)], 1)
    for f in range(1, len(q)):
        if np.dot(q[f - 1], q[f]) < 0:
            q[f] = -q[f]
    return q


def _png_bytes(picture) -> bytes:
    import io

    from PIL import Image

    rgba = np.concatenate([picture.rgb, picture.alpha[..., None]], -1)
    if picture.peak != 255:
        rgba = (rgba.astype(np.float64) * (255 / picture.peak)).round().astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(rgba.astype(np.uint8), "RGBA").save(buf, format="PNG")
    return buf.getvalue()


def gltf_document(ex: Export, embed_uri: bool) -> tuple:
    """`(the glTF JSON, the binary buffer)`; with `embed_uri` the buffer and image are data URIs (`.gltf`)."""
    H, W = ex.picture.shape
    pos = np.concatenate([ex.vertices * [UNITS, -UNITS], np.zeros((len(ex.vertices), 1))], 1).astype(np.float32)  # (V, 3)
    uv = (ex.vertices / [W, H]).astype(np.float32)  # v = 0 at the image's top row, as glTF has it
    joints, weights = top_k(ex.weights)
    weights = weights.astype(np.float32)
    weights[:, 0] += 1 - weights.sum(1)  # exactly 1 in float32 (the validator's tolerance is tight)
    joints = np.where(weights > 0, joints, 0).astype(np.uint16)
    pivots = ex.joints * [UNITS, -UNITS]  # (m, 2)
    ibm = np.tile(np.eye(4, dtype=np.float32), (ex.m, 1, 1))
    ibm[:, :2, 3] = -pivots
    ibm = np.ascontiguousarray(ibm.transpose(0, 2, 1))  # column-major
    times = (np.arange(len(ex.angles)) / ex.fps).astype(np.float32)
    blobs, views, accessors = [], [], []

    def add(array, kind, component, target=None, minmax=False):
        data = np.ascontiguousarray(array).tobytes()
        offset = sum(len(b) for b in blobs)
        blobs.append(data + b"\0" * (-len(data) % 4))
        views.append({"buffer": 0, "byteOffset": offset, "byteLength": len(data), **({"target": target} if target else {})})
        acc = {"bufferView": len(views) - 1, "componentType": component, "count": int(array.shape[0]), "type": kind}
        if minmax:
            acc.update(min=np.asarray(array).min(0).reshape(-1).tolist(), max=np.asarray(array).max(0).reshape(-1).tolist())
        accessors.append(acc)
        return len(accessors) - 1

    FLOAT, USHORT, UINT = 5126, 5123, 5125
    a_pos = add(pos, "VEC3", FLOAT, 34962, minmax=True)
    a_uv = add(uv, "VEC2", FLOAT, 34962)
    a_j = add(joints, "VEC4", USHORT, 34962)
    a_w = add(weights, "VEC4", FLOAT, 34962)
    a_idx = add(ex.triangles.reshape(-1).astype(np.uint32), "SCALAR", UINT, 34963)
    a_ibm = add(ibm.reshape(ex.m, 16), "MAT4", FLOAT)
    a_t = add(times[:, None], "SCALAR", FLOAT, minmax=True)
    a_rot = [add(_quaternions(ex.angles[:, j]).astype(np.float32), "VEC4", FLOAT) for j in range(ex.m)]
    png = _png_bytes(ex.picture)
    image = {"mimeType": "image/png"}
    if embed_uri:
        image["uri"] = "data:image/png;base64," + base64.b64encode(png).decode()
    else:
        offset = sum(len(b) for b in blobs)
        blobs.append(png + b"\0" * (-len(png) % 4))
        views.append({"buffer": 0, "byteOffset": offset, "byteLength": len(png)})
        image["bufferView"] = len(views) - 1
    binary = b"".join(blobs)
    J = 1  # node 0 is the mesh; the joints are nodes 1 … m
    nodes = [{"name": "character", "mesh": 0, "skin": 0}]
    for j in range(ex.m):
        p = ex.parents[j]
        t = pivots[j] - (pivots[p] if p >= 0 else 0)
        nodes.append({"name": ex.names[j], "translation": [float(t[0]), float(t[1]), 0.0],
                      **({"children": [J + int(c) for c in np.flatnonzero(ex.parents == j)]} if (ex.parents == j).any() else {})})
    roots = [J + int(j) for j in np.flatnonzero(ex.parents < 0)]
    doc = {
        "asset": {"version": "2.0", "generator": "deeprig-lite export"},
        "scene": 0, "scenes": [{"nodes": [0, *roots]}], "nodes": nodes,
        "meshes": [{"name": "character", "primitives": [{"attributes": {"POSITION": a_pos, "TEXCOORD_0": a_uv, "JOINTS_0": a_j,
                                                                       "WEIGHTS_0": a_w}, "indices": a_idx, "material": 0}]}],
        "skins": [{"name": "rig", "joints": [J + j for j in range(ex.m)], "inverseBindMatrices": a_ibm, "skeleton": roots[0]}],
        "materials": [{"name": "character", "pbrMetallicRoughness": {"baseColorTexture": {"index": 0}, "metallicFactor": 0.0,
                                                                      "roughnessFactor": 1.0},
                       "alphaMode": "BLEND", "doubleSided": True, "extensions": {"KHR_materials_unlit": {}}}],
        "extensionsUsed": ["KHR_materials_unlit"],
        "textures": [{"sampler": 0, "source": 0}],
        "samplers": [{"magFilter": 9729, "minFilter": 9729, "wrapS": 33071, "wrapT": 33071}],
        "images": [image],
        "animations": [{"name": "demo" if len(ex.angles) else "pose",
                        "samplers": [{"input": a_t, "output": a, "interpolation": "LINEAR"} for a in a_rot],
                        "channels": [{"sampler": j, "target": {"node": J + j, "path": "rotation"}} for j in range(ex.m)]}],
        "buffers": [{"byteLength": len(binary), **({"uri": "data:application/octet-stream;base64," + base64.b64encode(binary).decode()}
                                                   if embed_uri else {})}],
        "bufferViews": views, "accessors": accessors,
    }
    return doc, binary


def flipped_v(doc: dict, binary: bytes) -> bytes:
    """The binary buffer with every TEXCOORD_0's v replaced by 1 - v: the mistake a validator cannot see (teaching and
    tests only)."""
    acc = doc["accessors"][doc["meshes"][0]["primitives"][0]["attributes"]["TEXCOORD_0"]]
    view = doc["bufferViews"][acc["bufferView"]]
    out = bytearray(binary)
    uv = np.frombuffer(binary, np.float32, acc["count"] * 2, view["byteOffset"]).reshape(-1, 2).copy()
    uv[:, 1] = 1 - uv[:, 1]
    out[view["byteOffset"]:view["byteOffset"] + uv.nbytes] = uv.tobytes()
    return bytes(out)


def glb_bytes(doc: dict, binary: bytes) -> bytes:
    """A binary glTF: header, the JSON chunk (padded with spaces), the BIN chunk (padded with zeros)."""
    js = json.dumps(doc, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)
    binary += b"\0" * (-len(binary) % 4)
    total = 12 + 8 + len(js) + 8 + len(binary)
    return (struct.pack("<4sII", b"glTF", 2, total) + struct.pack("<I4s", len(js), b"JSON") + js
            + struct.pack("<I4s", len(binary), b"BIN\0") + binary)


# --------------------------------------------------------------------------------------------------
# Spine 4.x


def spine_origin(ex: Export) -> np.ndarray:
    """The picture point that is Spine's skeleton origin: its bottom centre."""
    H, W = ex.picture.shape
    return np.array([W / 2, H])


def to_spine(ex: Export, points: np.ndarray) -> np.ndarray:
    """Picture pixels -> Spine's skeleton coordinates (y up, the origin at the picture's bottom centre)."""
    return (points - spine_origin(ex)) * [1, -1]


def spine_document(ex: Export, stem: str) -> dict:
    """The skeleton JSON: a `root` bone at the origin, the rig's bones under it (parents first, setup rotation 0), one
    slot with the character's weighted mesh, and the animation's rotate keys."""
    H, W = ex.picture.shape
    pivots = to_spine(ex, ex.joints)  # (m, 2) world, y up
    bones = [{"name": "root"}]
    for j in range(ex.m):
        p = ex.parents[j]
        t = pivots[j] - (pivots[p] if p >= 0 else 0)
        bones.append({"name": ex.names[j], "parent": ex.names[p] if p >= 0 else "root", "x": round(float(t[0]), 3),
                      "y": round(float(t[1]), 3)})
    verts = to_spine(ex, ex.vertices)  # (V, 2)
    flat = []
    for v, w in zip(verts, kept_weights(ex.weights, ".json")):
        keep = np.flatnonzero(w)
        flat.append(len(keep))
        for j, wj in zip(keep, w[keep]):
            local = v - pivots[j]  # the bone's setup pose: unrotated, at its pivot
            flat.extend([int(j) + 1, round(float(local[0]), 3), round(float(local[1]), 3), round(float(wj), 5)])
    uvs = (ex.vertices / [W, H]).reshape(-1)
    attachment = {"type": "mesh", "path": stem, "uvs": [round(float(u), 6) for u in uvs],
                  "triangles": ex.triangles.reshape(-1).tolist(), "vertices": flat, "hull": int(ex.hull), "width": W, "height": H}
    rotate = {}
    for j in range(ex.m):
        keys = [{"time": round(f / ex.fps, 5), "value": round(float(-np.degrees(a)), 4)} for f, a in enumerate(ex.angles[:, j])]
        rotate[ex.names[j]] = {"rotate": keys}
    x0, y0 = to_spine(ex, np.array([[0.0, H]]))[0]
    return {"skeleton": {"hash": "", "spine": "4.2.00", "x": float(x0), "y": float(y0), "width": W, "height": H, "images": "./",
                         "audio": ""},
            "bones": bones,
            "slots": [{"name": "character", "bone": "root", "attachment": stem}],
            "skins": [{"name": "default", "attachments": {"character": {stem: attachment}}}],
            "animations": {"demo": {"bones": rotate}}}


def atlas_text(stem: str, png_name: str, W: int, H: int) -> str:
    """A Spine 4 atlas: one page (the picture), one region covering it."""
    return f"{png_name}\nsize: {W}, {H}\nfilter: Linear, Linear\n{stem}\nbounds: 0, 0, {W}, {H}\n"


# --------------------------------------------------------------------------------------------------
# writing


def _atomic_write(path: Path, data: bytes) -> None:
    from .runs import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def check_format(out) -> str:
    """The format `out`'s extension names (one of `FORMATS`), or an `ExportError`."""
    suffix = Path(out).suffix.lower()
    if suffix not in FORMATS:
        raise ExportError(f"unknown format {Path(out).suffix or '(no extension)'!r}: give a .glb, .gltf or .json file")
    return suffix


def write(ex: Export, out) -> list:
    """Write `ex` in the format `out`'s extension names; returns the files written. Each file goes through a temporary
    file and a rename; for Spine the image and atlas are written before the skeleton that names them."""
    out = Path(out)
    suffix = check_format(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if suffix in (".glb", ".gltf"):
        doc, binary = gltf_document(ex, embed_uri=suffix == ".gltf")
        _atomic_write(out, glb_bytes(doc, binary) if suffix == ".glb" else json.dumps(doc).encode())
        return [out]
    H, W = ex.picture.shape
    png, atlas = out.with_suffix(".png"), out.with_suffix(".atlas")
    _atomic_write(png, _png_bytes(ex.picture))
    _atomic_write(atlas, atlas_text(out.stem, png.name, W, H).encode())
    _atomic_write(out, json.dumps(spine_document(ex, out.stem), indent=1).encode())
    return [out, atlas, png]


# --------------------------------------------------------------------------------------------------
# a browser's render


def find_chromium() -> str | None:
    """Debian's chromium (playwright's own browser download is out of reach here), or None."""
    import shutil

    return next((p for p in (shutil.which("chromium"), shutil.which("chromium-browser"), "/usr/bin/chromium") if p and Path(p).exists()),
                None)


class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):  # the page's requests are not the user's business
        pass


def browser_frames(glb, times, site, size: tuple, units: float = UNITS, chromium: str | None = None) -> np.ndarray:
    """The exported `glb` of a picture of `size` (W, H) rendered by three.js in headless Chromium at each of `times`
    (seconds): `(F, H, W, 3)` floats over white. `site` is a folder holding `viewer.html` and `node_modules/three`
    (tests/js); it is served over local HTTP, with the file beside it, by a server thread that ends with the call."""
    import functools
    import io
    import shutil
    import tempfile
    import threading

    from PIL import Image
    from playwright.sync_api import sync_playwright

    chromium = chromium or find_chromium()
    if chromium is None:
        raise ExportError("no chromium found (apt-get install chromium)")
    W, H = size
    site = Path(site)
    shots = []
    with tempfile.TemporaryDirectory() as root:
        root = Path(root)
        (root / "node_modules").symlink_to(site.resolve() / "node_modules")
        shutil.copy(site / "viewer.html", root / "viewer.html")
        shutil.copy(glb, root / "rig.glb")
        handler = functools.partial(_Quiet, directory=str(root))
        server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
        threading.Thread(target=server.serve_forever, daemon=True).start()
        def shoot():
            with sync_playwright() as p:
                browser = p.chromium.launch(executable_path=chromium, args=["--use-angle=swiftshader", "--enable-unsafe-swiftshader"])
                page = browser.new_page(viewport={"width": W, "height": H})
                page.goto(f"http://127.0.0.1:{server.server_port}/viewer.html?w={W}&h={H}&units={units}")
                page.wait_for_function("window.ready === true", timeout=30_000)
                for t in times:
                    page.evaluate(f"window.pose({float(t)})")
                    shots.append(np.asarray(Image.open(io.BytesIO(page.screenshot())).convert("RGB"), np.float32) / 255)
                browser.close()

        try:  # on a thread of its own: playwright's sync API refuses a thread with an event loop (a notebook's)
            from concurrent.futures import ThreadPoolExecutor

            with ThreadPoolExecutor(1) as pool:
                pool.submit(shoot).result()
        finally:
            server.shutdown()
    return np.stack(shots)
