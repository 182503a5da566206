"""The motion-capture poses, on a clip written here (pybullet's clips are not needed)."""

import json
import math

import numpy as np
import pytest
import torch

from deeprig_lite import characters, mocap

NAMES = characters.PART_NAMES


def _frame(root_yaw=0.0, r_knee=0.0, l_elbow=0.0):
    """A DeepMimic frame: the humanoid's rest pose (arms down), its root turned by `root_yaw` about +y, a knee and an elbow bent."""
    f = np.zeros(mocap.FRAME)
    f[0] = 1 / 30
    for i in mocap._Q.values():
        f[i] = 1.0  # identity quaternions (w first)
    f[4:8] = [math.cos(root_yaw / 2), 0.0, math.sin(root_yaw / 2), 0.0]
    f[mocap._A["r_knee"]], f[mocap._A["l_elbow"]] = r_knee, l_elbow
    return f


def test_a_rest_pose_seen_from_the_front_hangs_the_arms_and_a_turn_of_the_root_is_followed_by_the_camera():
    deg = lambda f, view=0.0: torch.rad2deg(mocap.retarget(torch.tensor(np.stack(f)), torch.full((len(f),), view, dtype=torch.float64)))
    rest = deg([_frame()])[0]
    want = torch.zeros(15)
    want[[3, 4, 5]], want[[6, 7, 8]] = -90.0, 90.0  # from the T-pose's arms out to hanging down
    torch.testing.assert_close(rest, want, atol=1e-4, rtol=0)
    torch.testing.assert_close(deg([_frame(root_yaw=0.7)])[0], rest, atol=1e-4, rtol=0)  # the camera follows the heading
    # a right knee bent a quarter turn: foreshortened from the front, a quarter turn on screen from the side
    bent = [_frame(r_knee=-math.pi / 2)]
    shin = NAMES.index("l_shin")  # the character's right is the image's left
    assert abs(float(deg(bent)[0, shin])) < 1e-3
    side = deg(bent, view=math.pi / 2)[0]
    assert abs(abs(float(side[shin] - side[NAMES.index("l_thigh")])) - 90.0) < 1e-3
    assert abs(float(side[NAMES.index("r_shin")])) < 1e-3  # the other leg is straight
    # the left elbow bent: the image's right forearm turns, its hand with it
    elbow = deg([_frame(l_elbow=1.0)], view=math.pi / 2)[0]
    fa, hand = NAMES.index("r_forearm"), NAMES.index("r_hand")
    assert abs(float(elbow[fa] - elbow[NAMES.index("r_upper_arm")])) > 30 and float(elbow[hand]) == float(elbow[fa])


def test_characters_posed_by_a_clip_keep_their_ground_truth_and_bad_files_are_refused(tmp_path, monkeypatch):
    frames = [_frame(r_knee=-0.3 * k, l_elbow=0.2 * k, root_yaw=0.1 * k) for k in range(12)]
    (tmp_path / "humanoid3d_walk.txt").write_text(json.dumps({"Loop": "wrap", "Frames": [list(f) for f in frames]}))
    monkeypatch.setitem(mocap._SAMPLERS, "None", mocap.MocapPoses(tmp_path))
    cfg = characters.CharacterConfig(size=48, n=3, poses="mocap")
    d = characters.generate(4, cfg, seed=2)
    alpha = characters.generate(4, characters.CharacterConfig(size=48, n=3), seed=2)
    assert torch.equal(d["bind"], alpha["bind"]) and torch.equal(d["parts"], alpha["parts"])  # the same characters ...
    assert not torch.equal(d["target_transforms"], alpha["target_transforms"])  # ... in other poses
    # the targets' ground truth is the poses': each part's world rotation is one the clip's frames give, at some view
    world = torch.atan2(d["target_transforms"][..., 1, 0], d["target_transforms"][..., 0, 0])  # (4, 3, P)
    arms = world[..., [NAMES.index("l_upper_arm"), NAMES.index("r_upper_arm")]]
    assert (arms[..., 0] < 0).all() and (arms[..., 1] > 0).all()  # arms down, not out as in the α sampler's T-pose bias
    assert torch.equal(characters.generate(4, cfg, seed=2)["targets"], d["targets"])  # deterministic from the seed
    (tmp_path / "humanoid3d_run.txt").write_text(json.dumps({"Frames": [[0.0] * 7]}))
    with pytest.raises(ValueError, match="frames must have 44 numbers"):
        mocap.MocapPoses(tmp_path)
    with pytest.raises(FileNotFoundError, match="no DeepMimic clips"):
        mocap.clip_paths(tmp_path / "nothing")
    with pytest.raises(ValueError, match="poses must be one of"):
        characters.CharacterConfig(poses="dance").validate()
