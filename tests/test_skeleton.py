import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from deeprig_lite import skeleton
from deeprig_lite import transforms as tf

# a small arm: shoulder (root) -> elbow -> wrist, along +x
PARENTS = [-1, 0, 1]
JOINTS = torch.tensor([[10.0, 10.0], [20.0, 10.0], [30.0, 10.0]])


@settings(max_examples=25, deadline=None)
@given(st.lists(st.integers(-1, 30), min_size=1, max_size=15))
def test_fk_of_zero_angles_is_the_bind_pose(raw):
    parents = [-1] + [min(max(p, 0), j) for j, p in enumerate(raw[1:])]  # any valid tree
    P = len(parents)
    joints = torch.rand(P, 2) * 64
    world = skeleton.forward_kinematics(torch.zeros(P), joints, parents)
    torch.testing.assert_close(world, tf.identity(P), atol=1e-6, rtol=0)


def test_fk_propagates_parent_rotation_to_children():
    world = skeleton.forward_kinematics(torch.tensor([math.pi / 2, 0.0, 0.0]), JOINTS, PARENTS)
    pos = skeleton.world_joint_positions(world, JOINTS)
    # rotating the shoulder by 90 deg (clockwise on screen) swings elbow and wrist below it
    torch.testing.assert_close(pos, torch.tensor([[10.0, 10.0], [10.0, 20.0], [10.0, 30.0]]), atol=1e-5, rtol=0)
    world = skeleton.forward_kinematics(torch.tensor([0.0, math.pi / 2, 0.0]), JOINTS, PARENTS)
    pos = skeleton.world_joint_positions(world, JOINTS)
    torch.testing.assert_close(pos, torch.tensor([[10.0, 10.0], [20.0, 10.0], [20.0, 20.0]]), atol=1e-5, rtol=0)


def test_fk_is_batched_and_root_translation_moves_everything():
    angles = torch.zeros(5, 4, 3)
    world = skeleton.forward_kinematics(angles, JOINTS, PARENTS, root_translation=torch.tensor([3.0, -2.0]))
    assert world.shape == (5, 4, 3, 2, 3)
    pos = skeleton.world_joint_positions(world, JOINTS)
    torch.testing.assert_close(pos, (JOINTS + torch.tensor([3.0, -2.0])).expand(5, 4, 3, 2))


def test_skeleton_dataclass_and_descendants():
    s = skeleton.Skeleton(parents=np.array([-1, 0, 1, 0]), joints=np.zeros((4, 2)), names=list("abcd"))
    assert s.P == 4 and s.children(0) == [1, 3] and s.descendants(0) == [1, 2, 3] and s.descendants(1) == [2]
    assert s.pose(torch.zeros(4)).shape == (4, 2, 3)


def test_bad_parents_and_shapes_raise():
    with pytest.raises(ValueError, match="parents\\[0\\] must be -1"):
        skeleton.check_parents([0, 0])
    with pytest.raises(ValueError, match="parents\\[2\\] = 3"):
        skeleton.check_parents([-1, 0, 3, 0])
    with pytest.raises(ValueError, match="for 3 joints"):
        skeleton.forward_kinematics(torch.zeros(4), JOINTS, PARENTS)
    with pytest.raises(ValueError, match="non-finite"):
        skeleton.forward_kinematics(torch.tensor([0.0, float("nan"), 0.0]), JOINTS, PARENTS)
    with pytest.raises(ValueError, match="joints must have shape"):
        skeleton.Skeleton(parents=[-1, 0], joints=np.zeros((3, 2)))
