"""Real motion for Dataset A: DeepMimic motion-capture clips retargeted to the 15-bone skeleton and projected to 2D.

The clips are the humanoid motions that `pybullet`'s `pybullet_data` ships (`data/motions/humanoid3d_*.txt`, zlib
licence): JSON with `"Frames"`, each frame 44 numbers — its duration, the root's position (3) and rotation (a quaternion
w, x, y, z), then the local rotations of chest, neck, right hip, right knee (an angle), right ankle, right shoulder, right
elbow (an angle), left hip, left knee, left ankle, left shoulder, left elbow. The humanoid (`pybullet_data/humanoid/
humanoid.urdf`) is y-up, faces +x, its right side +z; in its rest pose the arms hang down.

A pose is seen by a camera on the horizontal circle around the character, `view` radians from its front (its root's
heading), and each of our parts gets the 2D angle that turns its bind-pose direction (`characters`: a T-pose, arms out,
legs down) into its bone's projected direction (`retarget`; a bone that points at the camera keeps its parent's). The
character's right side is the image's left, as a person seen from the front. Hands follow their forearms (the
humanoid's wrists are fixed); a foot, whose bone points at the camera from the front, takes the ankle's rotation about
the view axis.
"""

import json
import math
from pathlib import Path

import numpy as np
import torch

# clips of a person on their feet (the floor and upside-down ones leave a character's canvas)
CLIPS = ("walk", "run", "jump", "kick", "spinkick", "punch", "dance_a", "dance_b", "spin")
# the humanoid's joint offsets from their parents (urdf, y up, +z the right side)
_OFFSET = {"chest": (0.0, 0.944604, 0.0), "neck": (0.0, 0.895576, 0.0), "r_hip": (0.0, 0.0, 0.339548),
           "l_hip": (0.0, 0.0, -0.339548), "knee": (0.0, -1.686184, 0.0), "ankle": (0.0, -1.639480, 0.0),
           "r_shoulder": (-0.0962, 0.974, 0.73244), "l_shoulder": (-0.0962, 0.974, -0.73244), "elbow": (0.0, -1.099152, 0.0),
           "wrist": (0.0, -1.035788, 0.0), "head": (0.0, 0.8, 0.0)}
# where each quaternion or angle starts in a frame's 44 numbers
_Q = {"root": 4, "chest": 8, "neck": 12, "r_hip": 16, "r_ankle": 21, "r_shoulder": 25, "l_hip": 30, "l_ankle": 35, "l_shoulder": 39}
_A = {"r_knee": 20, "r_elbow": 29, "l_knee": 34, "l_elbow": 43}
FRAME = 44


def clip_paths(folder=None) -> list:
    """The clip files: `folder/humanoid3d_NAME.txt` for NAME in `CLIPS`, or those of the installed `pybullet_data`."""
    if folder is None:
        try:
            import pybullet_data
        except ImportError as e:
            raise ImportError("motion-capture poses need the DeepMimic clips that pybullet ships: pip install pybullet") from e
        folder = Path(pybullet_data.getDataPath()) / "data" / "motions"
    paths = [Path(folder) / f"humanoid3d_{name}.txt" for name in CLIPS]
    found = [p for p in paths if p.exists()]
    if not found:
        raise FileNotFoundError(f"no DeepMimic clips (humanoid3d_{{{','.join(CLIPS)}}}.txt) in {folder}")
    return found


def load_frames(paths) -> np.ndarray:
    """The frames of DeepMimic clip files, stacked: `(F, 44)`. A file that is not one is a clear error."""
    frames = []
    for p in paths:
        try:
            data = np.asarray(json.loads(Path(p).read_text())["Frames"], dtype=np.float64)
        except (ValueError, KeyError, TypeError) as e:
            raise ValueError(f"{p} is not a DeepMimic motion file (JSON with 'Frames'): {e}") from e
        if data.ndim != 2 or data.shape[1] != FRAME:
            raise ValueError(f"{p}: frames must have {FRAME} numbers each, got shape {data.shape}")
        frames.append(data)
    return np.concatenate(frames)


def _quat(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices `(..., 3, 3)` of quaternions `(..., 4)` (w, x, y, z; normalised here)."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    w, x, y, z = q.unbind(-1)
    return torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1).view(*q.shape[:-1], 3, 3)


def _about_z(a: torch.Tensor) -> torch.Tensor:
    """Rotations `(..., 3, 3)` by angles `(...)` about +z (the humanoid's knees and elbows)."""
    c, s, o, i = a.cos(), a.sin(), torch.zeros_like(a), torch.ones_like(a)
    return torch.stack([c, -s, o, s, c, o, o, o, i], -1).view(*a.shape, 3, 3)


def _about_y(a: torch.Tensor) -> torch.Tensor:
    """Rotations `(..., 3, 3)` by angles `(...)` about +y (up)."""
    c, s, o, i = a.cos(), a.sin(), torch.zeros_like(a), torch.ones_like(a)
    return torch.stack([c, o, s, o, i, o, -s, o, c], -1).view(*a.shape, 3, 3)


def retarget(frames: torch.Tensor, view: torch.Tensor) -> torch.Tensor:
    """World 2D rotations `(B, 15)` (radians, in `characters.PART_NAMES` order: how far each part turns from its bind-pose
    direction on screen, clockwise) of the poses `frames (B, 44)` seen from `view (B,)` radians round the character's front
    (0: face to face); `characters` makes them local to their parents."""
    f = frames.to(torch.float64)
    B = f.shape[0]
    R = {k: _quat(f[:, i:i + 4]) for k, i in _Q.items()}  # (B, 3, 3) local rotations
    R.update({k: _about_z(f[:, i]) for k, i in _A.items()})
    off = {k: torch.tensor(v, dtype=torch.float64) for k, v in _OFFSET.items()}
    # world rotations and joint positions (the root at the origin)
    W = {"root": R["root"]}
    W["chest"] = W["root"] @ R["chest"]
    W["neck"] = W["chest"] @ R["neck"]
    pos = {"root": torch.zeros(B, 3, dtype=torch.float64)}
    pos["chest"] = pos["root"] + W["root"] @ off["chest"]
    pos["neck"] = pos["chest"] + W["chest"] @ off["neck"]
    pos["head"] = pos["neck"] + W["neck"] @ off["head"]
    for s in ("r", "l"):
        pos[f"{s}_hip"] = pos["root"] + W["root"] @ off[f"{s}_hip"]
        W[f"{s}_hip"] = W["root"] @ R[f"{s}_hip"]
        W[f"{s}_knee"] = W[f"{s}_hip"] @ R[f"{s}_knee"]
        W[f"{s}_ankle"] = W[f"{s}_knee"] @ R[f"{s}_ankle"]
        pos[f"{s}_knee"] = pos[f"{s}_hip"] + W[f"{s}_hip"] @ off["knee"]
        pos[f"{s}_ankle"] = pos[f"{s}_knee"] + W[f"{s}_knee"] @ off["ankle"]
        pos[f"{s}_shoulder"] = pos["chest"] + W["chest"] @ off[f"{s}_shoulder"]
        W[f"{s}_shoulder"] = W["chest"] @ R[f"{s}_shoulder"]
        W[f"{s}_elbow"] = W[f"{s}_shoulder"] @ R[f"{s}_elbow"]
        pos[f"{s}_elbow"] = pos[f"{s}_shoulder"] + W[f"{s}_shoulder"] @ off["elbow"]
        pos[f"{s}_wrist"] = pos[f"{s}_elbow"] + W[f"{s}_elbow"] @ off["wrist"]
    # the camera: on the horizontal circle round the root's heading (its +x on the floor), `view` to the character's left
    fwd = W["root"][:, :, 0] * torch.tensor([1.0, 0.0, 1.0], dtype=torch.float64)  # (B, 3) the heading on the floor
    heading = torch.atan2(-fwd[:, 2], fwd[:, 0])  # about +y
    cam = _about_y(heading + view)  # (B, 3, 3): the character's front, turned by the view
    right = cam @ torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)  # the image's x: the character's left, face to face
    up = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64).expand(B, 3)
    depth = torch.cross(right, up, dim=-1)  # towards the camera's back
    img = lambda p: torch.stack([(p * right).sum(-1), -(p * up).sum(-1)], -1)  # (B, 2) image x right, y down
    angle = lambda v: torch.atan2(v[:, 1], v[:, 0])

    def bone(a, b, parent):  # the angle of the bone a -> b on screen less its bind direction's; along its parent where it
        d3 = pos[b] - pos[a]  # points at the camera (less than a fifth of it shows)
        d2 = img(d3)
        short = d2.norm(dim=-1) < 0.2 * d3.norm(dim=-1)
        return lambda bind: torch.where(short, parent, angle(d2) - bind)

    def in_plane(child, parent):  # the rotation about the view axis of a joint's rotation against its parent's (a foot's)
        basis = torch.stack([right, -up, depth], -1)  # (B, 3, 3): image x, image y, depth in world coordinates
        Rc = basis.transpose(1, 2) @ W[child] @ W[parent].transpose(1, 2) @ basis
        return torch.atan2(Rc[:, 1, 0] - Rc[:, 0, 1], Rc[:, 0, 0] + Rc[:, 1, 1])

    # world 2D angles of our parts: the bone's projected angle less its bind direction's (T-pose: arms out, legs down)
    LEFT, RIGHT, DOWN, UP = math.pi, 0.0, math.pi / 2, -math.pi / 2
    world = torch.zeros(B, 15, dtype=torch.float64)
    zero = torch.zeros(B, dtype=torch.float64)
    world[:, 0] = bone("r_hip", "l_hip", zero)(RIGHT)  # the pelvis: image left (the right hip) to image right
    world[:, 1] = bone("chest", "neck", world[:, 0])(UP)
    world[:, 2] = bone("neck", "head", world[:, 1])(UP)
    for s, (ua, fa, hd, th, sh, ft), out in (("r", (3, 4, 5, 9, 10, 11), LEFT), ("l", (6, 7, 8, 12, 13, 14), RIGHT)):
        world[:, ua] = bone(f"{s}_shoulder", f"{s}_elbow", world[:, 1])(out)
        world[:, fa] = bone(f"{s}_elbow", f"{s}_wrist", world[:, ua])(out)
        world[:, hd] = world[:, fa]
        world[:, th] = bone(f"{s}_hip", f"{s}_knee", world[:, 0])(DOWN)
        world[:, sh] = bone(f"{s}_knee", f"{s}_ankle", world[:, th])(DOWN)
        world[:, ft] = world[:, sh] + in_plane(f"{s}_ankle", f"{s}_knee")
    return world.to(torch.float32)


class MocapPoses:
    """A pose sampler for `characters.generate` (`CharacterConfig.poses = "mocap"`): frames drawn uniformly from the clips,
    each seen from a view uniform in [-max_view, max_view] degrees round the character's front."""

    def __init__(self, folder=None, max_view: float = 60.0):
        self.frames = torch.as_tensor(load_frames(clip_paths(folder)))  # (F, 44)
        self.max_view = max_view

    def sample(self, N: int, n: int, g: torch.Generator) -> torch.Tensor:
        """World 2D rotations `(N, n, 15)` (`retarget`) of N·n poses drawn with `g`."""
        idx = torch.randint(0, len(self.frames), (N * n,), generator=g)
        view = math.radians(self.max_view) * (2 * torch.rand(N * n, generator=g, dtype=torch.float64) - 1)
        return retarget(self.frames[idx], view).view(N, n, 15)


_SAMPLERS = {}


def sampler(folder=None) -> MocapPoses:
    """The `MocapPoses` of `folder` (None: pybullet's clips), loaded once per process."""
    key = str(folder)
    if key not in _SAMPLERS:
        _SAMPLERS[key] = MocapPoses(folder)
    return _SAMPLERS[key]
