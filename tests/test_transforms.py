import math

import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

from deeprig_lite import transforms as tf

angles = st.floats(-math.pi, math.pi, allow_nan=False)
shifts = st.floats(-50, 50, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(angles, shifts, shifts, st.floats(0, 63), st.floats(0, 63))
def test_inverse_after_transform_is_identity(theta, dx, dy, px, py):
    T = tf.rigid(torch.tensor(theta, dtype=torch.float64), torch.tensor(dx, dtype=torch.float64),
                 torch.tensor(dy, dtype=torch.float64))
    p = torch.tensor([[px, py]], dtype=torch.float64)
    back = tf.apply(tf.invert(T), tf.apply(T, p))
    torch.testing.assert_close(back, p, atol=1e-9, rtol=0)
    torch.testing.assert_close(tf.compose(tf.invert(T), T), tf.identity(dtype=torch.float64), atol=1e-12, rtol=0)


@settings(max_examples=30, deadline=None)
@given(angles, shifts, shifts, st.integers(8, 128), st.integers(8, 128))
def test_normalized_round_trip(theta, dx, dy, H, W):
    T = tf.rigid(torch.tensor(theta, dtype=torch.float64), torch.tensor(dx, dtype=torch.float64),
                 torch.tensor(dy, dtype=torch.float64))
    torch.testing.assert_close(tf.to_pixel(tf.to_normalized(T, H, W), H, W), T, atol=1e-9, rtol=0)


def test_rotation_about_keeps_pivot_and_turns_clockwise_on_screen():
    c = torch.tensor([10.0, 20.0])
    T = tf.rotation_about(torch.tensor(math.pi / 2), c)
    torch.testing.assert_close(tf.apply(T, c[None]), c[None])
    # a point to the right of the pivot goes below it (y down): clockwise on screen
    torch.testing.assert_close(tf.apply(T, torch.tensor([[11.0, 20.0]])), torch.tensor([[10.0, 21.0]]), atol=1e-6, rtol=0)


def test_normalized_transform_matches_grid_sample_pixel_shift():
    # moving content 3 px right: output(x) = input(x - 3), i.e. sample at tinv = translate(-3)
    img = torch.rand(1, 1, 10, 12, dtype=torch.float64)
    tinv = tf.rigid(torch.tensor(0.0, dtype=torch.float64), torch.tensor(-3.0, dtype=torch.float64),
                    torch.tensor(0.0, dtype=torch.float64))
    theta = tf.to_normalized(tinv, 10, 12)[None]
    grid = F.affine_grid(theta, [1, 1, 10, 12], align_corners=False)
    out = F.grid_sample(img, grid, align_corners=False)
    torch.testing.assert_close(out[..., 3:], img[..., :-3])
    assert out[..., :3].abs().max() == 0


def test_compose_order_applies_right_first():
    A = tf.rigid(torch.tensor(0.0), torch.tensor(5.0), torch.tensor(0.0))
    B = tf.rotation_about(torch.tensor(math.pi), torch.tensor([0.0, 0.0]))
    p = torch.tensor([[1.0, 0.0]])
    torch.testing.assert_close(tf.apply(tf.compose(A, B), p), torch.tensor([[4.0, 0.0]]), atol=1e-6, rtol=0)


def test_bad_input_raises_value_error():
    with pytest.raises(ValueError, match=r"\(\.\.\., 2, 3\)"):
        tf.invert(torch.zeros(3, 3))
    with pytest.raises(ValueError, match="singular"):
        tf.invert(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="non-finite"):
        tf.invert(torch.full((2, 3), float("nan")))
    with pytest.raises(ValueError, match=r"\(\.\.\., N, 2\)"):
        tf.apply(tf.identity(), torch.zeros(4, 3))
