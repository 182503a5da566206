import math

import numpy as np
import pytest
import torch

from deeprig_lite import baselines, rigging, widgets
from deeprig_lite import characters as ch


@pytest.fixture(scope="module")
def gt():
    d = ch.generate(1, ch.CharacterConfig(size=64), seed=3)
    ideal = ch.idealised_weights(d["parts"])[0]
    skel = ch.skeleton_of(d, 0)
    bh = baselines.baseline_weights("bone_heat", d["joints"][0], d["parents"], d["parts"][0], d["bind"][0, 3])
    rigs = {"idealised": rigging.Rig(d["bind"][0], ideal, skel), "bone heat": rigging.Rig(d["bind"][0], bh, skel)}
    return d, rigs


def test_zero_angles_reproduce_the_bind_image(gt):
    d, rigs = gt
    w = widgets.pose_widget(rigs)
    torch.testing.assert_close(w.last_image, d["bind"][0], atol=2e-3, rtol=0)
    assert w.last_png.startswith(b"\x89PNG") and w.image.value == w.last_png
    w.random_pose()
    assert (w.last_image - d["bind"][0]).abs().max() > 0.3
    w.reset_button.click()
    torch.testing.assert_close(w.last_image, d["bind"][0], atol=2e-3, rtol=0)


def test_rotating_the_left_forearm_moves_the_left_hand_where_fk_says(gt):
    d, rigs = gt
    w = widgets.pose_widget(rigs)
    w.sliders["l_forearm"].value = 90.0
    img = w.last_image
    angles = torch.zeros(15)
    angles[4] = math.pi / 2
    T = rigs["idealised"].pose(angles)  # (P, 2, 3)
    ys, xs = torch.nonzero(d["parts"][0] == 5, as_tuple=True)  # the left hand's bind pixels
    pts = torch.stack([xs, ys], -1).float()
    moved = (pts @ T[5, :, :2].T + T[5, :, 2]).round().long()
    assert (moved - pts.long()).abs().sum(1).float().mean() > 5  # it really moved
    ok = (moved >= 0).all(1) & (moved < 64).all(1)
    alpha_there = img[3, moved[ok, 1], moved[ok, 0]]
    assert (alpha_there > 0.5).float().mean() > 0.9
    colour_there = img[:3, moved[ok, 1], moved[ok, 0]]
    colour_bind = d["bind"][0, :3, ys[ok], xs[ok]]
    assert (colour_there - colour_bind).abs().mean() < 0.1
    right = torch.isin(d["parts"][0], torch.tensor([6, 7, 8, 12, 13, 14]))  # the right arm and leg
    assert (img - d["bind"][0]).abs().amax(0)[right].max() < 0.02


def test_source_and_skinning_toggles_change_the_output(gt):
    d, rigs = gt
    w = widgets.pose_widget(rigs)
    w.set_angles({"l_upper_arm": 60.0, "r_forearm": -70.0, "l_thigh": 30.0})
    lbs = w.last_image.clone()
    w.skinning.value = "Eq. 3.2"
    eq32 = w.last_image.clone()
    w.skinning.value = "DQS"
    dqs = w.last_image.clone()
    assert (lbs - eq32).abs().max() > 0.1 and (lbs - dqs).abs().max() > 0.05
    w.skinning.value = "exact LBS"
    w.source.value = "bone heat"
    assert w.sliders["l_upper_arm"].value == 60.0  # angles carried across sources by joint name
    assert (w.last_image - lbs).abs().max() > 0.1
    w.show_weights.value = True
    w.joint.value = "l_hand"
    assert len(w.last_png) > 100


def test_a_callback_error_surfaces_in_the_error_line(gt, caplog):
    _, rigs = gt
    w = widgets.pose_widget(rigs)

    def broken():
        raise RuntimeError("renderer exploded")

    w.render = broken
    w.sliders["head"].value = 10.0
    assert "RuntimeError: renderer exploded" in w.error.value
    assert "pose widget callback failed" in caplog.text
    w.render = widgets.PoseWidget.render.__get__(w)
    w.sliders["head"].value = 0.0
    assert w.error.value == ""


def test_generated_rig_gets_its_own_sliders(gt):
    d, _ = gt
    ideal = ch.idealised_weights(d["parts"])[0]
    gen = rigging.Rig.from_weights(d["bind"][0], ideal[torch.randperm(15, generator=torch.Generator().manual_seed(1))])
    w = widgets.pose_widget({"generated": gen})
    assert len(w.sliders) == 15 and all(n.startswith("channel") for n in w.sliders)
    torch.testing.assert_close(w.last_image, d["bind"][0], atol=2e-3, rtol=0)
    _ = np
