import math

import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

from deeprig_lite import skinning as sk
from deeprig_lite import transforms as tf


def two_part_bar(S=32, width=8, smooth=None, dtype=torch.float32):
    """A horizontal bar split at x = S/2 into part 0 (left) and part 1 (right), premultiplied RGBA
    with a smooth colour ramp; one-hot weights, or a sigmoid blend of scale `smooth` px."""
    xy = tf.pixel_grid(S, S, dtype=dtype)
    x, y = xy[..., 0], xy[..., 1]
    alpha = ((x >= 4) & (x <= S - 5) & ((y - S / 2).abs() <= width / 2)).to(dtype)
    rgb = torch.stack([x / S, y / S, 0.5 + 0 * x])
    bind = torch.cat([rgb * alpha, alpha[None]])[None]  # (1, 4, S, S)
    w1 = torch.sigmoid((x - S / 2) / smooth) if smooth else (x >= S / 2).to(dtype)
    weights = torch.stack([1 - w1, w1])[None]  # (1, 2, S, S)
    return bind, weights


def test_identity_transforms_reproduce_the_bind_image():
    g = torch.Generator().manual_seed(0)
    bind = torch.rand(2, 4, 24, 20, generator=g)
    weights = torch.softmax(torch.randn(2, 5, 24, 20, generator=g), 1)
    I = tf.identity(2, 3, 5)
    for layout in sk.EQ32_LAYOUTS:
        torch.testing.assert_close(sk.render_eq32(bind, weights, I, layout=layout), bind[:, None].expand(2, 3, 4, 24, 20))
    torch.testing.assert_close(sk.render_lbs(bind, weights, I), bind[:, None].expand(2, 3, 4, 24, 20), atol=5e-4, rtol=0)
    torch.testing.assert_close(sk.render_dqs(bind, weights, I), bind[:, None].expand(2, 3, 4, 24, 20), atol=5e-4, rtol=0)


def test_layouts_agree():
    g = torch.Generator().manual_seed(1)
    bind = torch.rand(2, 3, 16, 16, generator=g)
    weights = torch.softmax(torch.randn(2, 4, 16, 16, generator=g), 1)
    tinv = tf.rigid(torch.randn(2, 3, 4, generator=g), 3 * torch.randn(2, 3, 4, generator=g), 3 * torch.randn(2, 3, 4, generator=g))
    ref = sk.render_eq32(bind, weights, tinv, layout="replicated")
    for layout in ("loop", "stacked", "sparse"):
        torch.testing.assert_close(sk.render_eq32(bind, weights, tinv, layout=layout), ref, atol=1e-5, rtol=0)


def test_the_sparse_layout_is_eq32_where_its_layers_vanish_and_skips_only_values_below_its_threshold(monkeypatch):
    # a character on a transparent canvas, some channels one-hot (exact zeros), others soft; layers moved partly
    # out of the frame: with sparse_below=0 the same picture, the same gradient for the transforms, and for the weights
    # wherever they are not 0 (the renderer's softmax weights never are)
    g = torch.Generator().manual_seed(7)
    B, m, n, H, W = 2, 6, 3, 22, 18
    bind = torch.rand(B, 4, H, W, generator=g, dtype=torch.float64)
    bind = bind * ((tf.pixel_grid(H, W, dtype=torch.float64) - torch.tensor([8.0, 11.0], dtype=torch.float64)).norm(dim=-1) < 5)
    logits = 3 * torch.randn(B, m, H, W, generator=g, dtype=torch.float64)
    hard = F.one_hot(logits[:, :3].argmax(1), 3).permute(0, 3, 1, 2).to(torch.float64)
    weights = torch.cat([0.5 * hard, 0.5 * torch.softmax(logits[:, 3:], 1)], 1)  # (B, m, H, W), a partition of unity
    tinv = tf.rigid(0.5 * torch.randn(B, n, m, generator=g), 6 * torch.randn(B, n, m, generator=g),
                    6 * torch.randn(B, n, m, generator=g)).to(torch.float64)
    target = torch.rand(B, n, 4, H, W, generator=g, dtype=torch.float64)

    dense = []  # the calls that rendered densely
    monkeypatch.setattr(sk, "_eq32_sum", lambda *a, f=sk._eq32_sum, **k: dense.append(k.get("layout", a[3:4])) or f(*a, **k))

    def run(layout, below=0.0, bind_grad=False, image=bind):
        w, t, b = weights.clone().requires_grad_(), tinv.clone().requires_grad_(), image.clone().requires_grad_(bind_grad)
        out = sk.render_eq32(b, w, t, layout=layout, composite="normalized", sparse_below=below)
        (out - target).square().sum().backward()
        return out.detach(), w.grad, t.grad, b.grad

    ref, got = run("stacked"), run("sparse")
    assert dense == ["stacked"]  # the reference only
    torch.testing.assert_close(got[0], ref[0], atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(got[2], ref[2], atol=1e-10, rtol=1e-10)
    live = weights > 0
    assert 0.3 < live.double().mean() < 0.7
    torch.testing.assert_close(got[1][live], ref[1][live], atol=1e-10, rtol=1e-10)
    assert ref[2].abs().sum() > 0 and ref[1][live].abs().sum() > 0
    # the default threshold skips soft values below 1e-3 only: the picture moves by less than m · 1e-3
    coarse = run("sparse", below=1e-3)[0]
    assert 0 < (coarse - ref[0]).abs().max() < m * 1e-3
    # a bind image that needs a gradient is rendered densely: the same gradient for it
    dense.clear()
    torch.testing.assert_close(run("sparse", bind_grad=True)[3], run("stacked", bind_grad=True)[3])
    assert len(dense) == 2
    # so is an opaque one (every layer-pixel counts: as fast)
    dense.clear()
    torch.testing.assert_close(run("sparse", image=bind + 0.1)[0], run("stacked", image=bind + 0.1)[0])
    assert len(dense) == 2


@pytest.mark.parametrize("layout", sk.EQ32_LAYOUTS)
def test_a_shared_bind_image_renders_and_backpropagates_as_its_copies(layout):
    # one character in every sample (the per-character regime): bind and weights of batch 1 are
    # sampled from once, with the same output and the same gradients as B copies of them
    # (the sparse layout's samples carry ~1e-5 px of float32 rounding from their place in its atlas, which differs with the
    # batch: near a pixel boundary that moves a sample's cell, so it is compared in float64)
    g = torch.Generator().manual_seed(3)
    dt = torch.float64 if layout == "sparse" else torch.float32
    bind = torch.rand(1, 4, 16, 12, generator=g, dtype=dt)
    w1 = torch.softmax(torch.randn(1, 5, 16, 12, generator=g, dtype=dt), 1).requires_grad_(True)
    tinv = tf.rigid(torch.randn(3, 2, 5, generator=g), 3 * torch.randn(3, 2, 5, generator=g),
                    3 * torch.randn(3, 2, 5, generator=g)).to(dt).requires_grad_(True)
    target = torch.rand(3, 2, 4, 16, 12, generator=g, dtype=dt)
    outs, grads = [], []
    for b, w in ((bind, w1), (bind.expand(3, -1, -1, -1), w1.expand(3, -1, -1, -1))):
        out = sk.render_eq32(b, w, tinv, layout=layout, composite="normalized")
        (out - target).square().sum().backward()
        outs.append(out.detach())
        grads.append((w1.grad.clone(), tinv.grad.clone()))
        w1.grad, tinv.grad = None, None
    assert outs[0].shape == (3, 2, 4, 16, 12)
    torch.testing.assert_close(outs[0], outs[1], atol=1e-5, rtol=0)
    torch.testing.assert_close(grads[0][0], grads[1][0], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(grads[0][1], grads[1][1], atol=1e-4, rtol=1e-4)
    assert grads[0][0].abs().sum() > 0 and grads[0][1].abs().sum() > 0


def test_sampling_grid_is_affine_grid():
    g = torch.Generator().manual_seed(4)
    theta = torch.randn(6, 2, 3, generator=g, dtype=torch.float64)
    for H, W in ((5, 7), (16, 16)):
        torch.testing.assert_close(sk.sampling_grid(theta, H, W), F.affine_grid(theta, [6, 1, H, W], align_corners=False))


def _interior(weights, T, erode=2):
    """Output pixels that only one part reaches, and deep inside it (its eroded mask)."""
    tinv = tf.invert(T)
    ones = torch.ones_like(weights[:, :1])
    warp = lambda masks: torch.stack(
        [sk.render_eq32(ones, masks[:, j:j + 1], tinv[:, :, j:j + 1])[:, :, 0] for j in range(masks.shape[1])], 2
    )  # (1, n, m, S, S)
    eroded = (F.max_pool2d(1 - weights, 2 * erode + 1, 1, erode) < 0.5).float()
    return ((warp(eroded) > 0.999).sum(2) == 1) & ((warp(weights) > 0.001).sum(2) == 1)  # (1, n, S, S)


def _opaque(*imgs):
    return torch.stack([img[:, :, 3] > 0.999 for img in imgs]).all(0)


def test_eq32_matches_exact_lbs_for_hard_weights_away_from_boundaries():
    S = 32
    bind, weights = two_part_bar(S)
    pivot = torch.tensor([S / 2, S / 2])
    # exact resampling case: quarter turns about a pixel centre and integer shifts
    T = torch.stack([
        torch.stack([tf.identity(), tf.rotation_about(torch.tensor(math.pi / 2), pivot)]),
        torch.stack([tf.rigid(torch.tensor(0.), torch.tensor(2.), torch.tensor(-3.)),
                     tf.rotation_about(torch.tensor(-math.pi / 2), pivot)]),
    ])[None]  # (1, n=2, m=2, 2, 3)
    eq32 = sk.render_eq32(bind, weights, tf.invert(T))
    exact = sk.render_lbs(bind, weights, T)
    inside = _interior(weights, T) & _opaque(eq32, exact)
    assert inside.sum() > 60
    diff = (eq32 - exact).abs().amax(2)[inside]
    assert diff.max() < 5e-3  # the 1e-3 priority of the transparent canvas
    # general angles: the two resamplings differ only by interpolation of the smooth colour ramp
    T2 = torch.stack([tf.identity(), tf.rotation_about(torch.tensor(0.6), pivot)])[None, None]
    eq32 = sk.render_eq32(bind, weights, tf.invert(T2))
    exact = sk.render_lbs(bind, weights, T2)
    inside = _interior(weights, T2) & _opaque(eq32, exact)
    assert inside.sum() > 60
    assert (eq32 - exact).abs().amax(2)[inside].max() < 0.03
    # ...while at the soft seam they do differ: that is the approximation
    assert (eq32 - exact).abs().max() > 0.1


def test_eq32_weights_at_target_is_the_literal_reading_and_differs():
    bind, weights = two_part_bar(32, smooth=2.0)
    T = torch.stack([tf.identity(), tf.rotation_about(torch.tensor(0.8), torch.tensor([16.0, 16.0]))])[None, None]
    a = sk.render_eq32(bind, weights, tf.invert(T), weights_at="source")
    b = sk.render_eq32(bind, weights, tf.invert(T), weights_at="target")
    assert (a - b).abs().max() > 0.2


@settings(max_examples=20, deadline=None)
@given(st.floats(-3, 3), st.floats(-5, 5), st.floats(-5, 5), st.integers(1, 6), st.integers(0, 10_000))
def test_partition_of_unity_reproduces_a_shared_transform(theta, dx, dy, m, seed):
    """With Σ_j w_j = 1 and every joint moved alike, LBS is that one rigid motion (points), and Eq. 3.2
    is a single warp of the whole bind image (images): the weights then cannot matter."""
    g = torch.Generator().manual_seed(seed)
    T = tf.rigid(torch.tensor(theta, dtype=torch.float64), torch.tensor(dx, dtype=torch.float64),
                 torch.tensor(dy, dtype=torch.float64))
    pts = 30 * torch.rand(50, 2, generator=g, dtype=torch.float64)
    w = torch.softmax(torch.randn(50, m, generator=g, dtype=torch.float64), -1)
    torch.testing.assert_close(sk.lbs_points(pts, w, T.expand(m, 2, 3)), tf.apply(T, pts))
    torch.testing.assert_close(sk.dqs_points(pts, w, T.expand(m, 2, 3)), tf.apply(T, pts))
    bind = torch.rand(1, 2, 12, 12, generator=g, dtype=torch.float64)
    wi = torch.softmax(torch.randn(1, m, 12, 12, generator=g, dtype=torch.float64), 1)
    tinv = tf.invert(T).expand(1, 1, m, 2, 3)
    torch.testing.assert_close(sk.render_eq32(bind, wi, tinv), sk.render_eq32(bind, torch.ones(1, 1, 12, 12, dtype=torch.float64), tinv[:, :, :1]))


def test_gradcheck_eq32_in_float64():
    g = torch.Generator().manual_seed(3)
    bind = torch.rand(1, 2, 6, 7, generator=g, dtype=torch.float64, requires_grad=True)
    weights = torch.softmax(torch.randn(1, 2, 6, 7, generator=g, dtype=torch.float64), 1).requires_grad_(True)
    theta = (0.3 * torch.randn(1, 2, 2, generator=g, dtype=torch.float64)).requires_grad_(True)
    shift = (0.7 * torch.randn(1, 2, 2, 2, generator=g, dtype=torch.float64)).requires_grad_(True)

    def fn(bind, weights, theta, shift):
        return sk.render_eq32(bind, weights, tf.rigid(theta, shift[..., 0], shift[..., 1]))

    assert torch.autograd.gradcheck(fn, (bind, weights, theta, shift), eps=1e-6, atol=1e-5)


def test_exact_lbs_leaves_no_holes_when_a_limb_is_stretched():
    S = 48
    bind, weights = two_part_bar(S)
    T = torch.stack([tf.identity(), tf.rigid(torch.tensor(0.0), torch.tensor(7.0), torch.tensor(0.0))])[None, None]
    out, cov = sk.render_lbs(bind, weights, T, return_coverage=True)
    row = out[0, 0, 3, S // 2]  # alpha along the bar's centre line
    span = row[5:S + 7 - 6]  # from the left end to the shifted right end
    assert span.min() > 0.5, "a crack opened between the parts"
    # plain splatting (no supersampling) does crack: the test can fail
    plain = sk.render_lbs(bind, weights, T, supersample=1)[0, 0, 3, S // 2]
    assert plain[5:S + 1].min() < 0.05


def test_dqs_keeps_a_bent_limb_width_where_lbs_collapses_it():
    """Thesis Fig. 2-1 (candy wrapper / buckling) measured: the width of the cross-section at the elbow."""
    angle = math.radians(120)
    elbow = torch.tensor([32.0, 32.0])
    T = torch.stack([tf.identity(), tf.rotation_about(torch.tensor(angle), elbow)])  # (2, 2, 3)
    section = torch.stack([torch.full((9,), 32.0), torch.linspace(28, 36, 9)], -1)  # across the limb at the elbow
    w = torch.tensor([0.5, 0.5]).expand(9, 2)
    width = lambda p: (p[-1] - p[0]).norm().item()
    lbs_w, dqs_w = width(sk.lbs_points(section, w, T)), width(sk.dqs_points(section, w, T))
    assert abs(lbs_w - 8 * math.cos(angle / 2)) < 1e-4  # LBS shrinks it to cos(60°) = half
    assert abs(dqs_w - 8.0) < 1e-4  # DQS keeps it
    # and the DQS blend at w = 1/2 is the half rotation about the elbow, as it should be
    half = tf.apply(tf.rotation_about(torch.tensor(angle / 2), elbow), section)
    torch.testing.assert_close(sk.dqs_points(section, w, T), half, atol=1e-4, rtol=0)
    # the same on images: along the outer bisector of the bend, DQS keeps the limb out to its half width
    bind, weights = two_part_bar(64, width=12, smooth=3.0)
    lbs, dqs = sk.render_lbs(bind, weights, T[None, None]), sk.render_dqs(bind, weights, T[None, None])
    d = torch.tensor([math.sin(angle / 2), -math.cos(angle / 2)])  # outer side of the bend
    reach = lambda img: max(r for r in range(12) if img[0, 0, 3, int(round(32 + r * d[1].item())), int(round(32 + r * d[0].item()))] > 0.5)
    assert reach(dqs) >= 5 and reach(dqs) - reach(lbs) >= 2, (reach(dqs), reach(lbs))  # half width 6 px


@pytest.mark.parametrize("fn", [sk.render_eq32, sk.render_lbs, sk.render_dqs])
def test_bad_input_names_the_shape_or_value(fn):
    bind, weights = torch.rand(2, 4, 8, 8), torch.rand(2, 3, 8, 8)
    T = tf.identity(2, 1, 3)
    with pytest.raises(ValueError, match=r"bind must be \(B, C, H, W\), got shape \(4, 8, 8\)"):
        fn(bind[0], weights, T)
    with pytest.raises(ValueError, match="m = 2 joints but weights have m = 3"):
        fn(bind, weights, tf.identity(2, 1, 2))
    with pytest.raises(ValueError, match="batch sizes differ"):
        fn(torch.rand(3, 4, 8, 8), weights, T)
    with pytest.raises(ValueError, match=r"weights are \(4, 4\) pixels but bind is \(8, 8\)"):
        fn(bind, weights[..., :4, :4], T)
    bad = weights.clone()
    bad[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="weights contains non-finite"):
        fn(bind, bad, T)
    with pytest.raises(ValueError, match=r"\(B, n, m, 2, 3\)"):
        fn(bind, weights, T[:, 0])


def test_normalized_composite_averages_overlaps_and_is_the_sum_elsewhere():
    # the two halves of the bar slide onto each other: where they overlap the sum doubles the
    # coverage and brightens the colour, the normalized composite averages the two colours
    S = 32
    bind, weights = two_part_bar(S)
    tinv = tf.invert(torch.stack([tf.rigid(torch.zeros(()), torch.tensor(3.0), torch.zeros(())),
                                  tf.rigid(torch.zeros(()), torch.tensor(-3.0), torch.zeros(()))])[None, None])  # (1, 1, 2, 2, 3)
    summed = sk.render_eq32(bind, weights, tinv)
    norm = sk.render_eq32(bind, weights, tinv, composite="normalized")
    cover = summed[0, 0, 3]
    over = cover > 1.5
    assert over.sum() >= 5 * 8  # a band of >= 5 columns overlaps
    torch.testing.assert_close(norm[0, 0, 3][over], torch.ones(int(over.sum())))
    torch.testing.assert_close(norm[0, 0, :3, over], summed[0, 0, :3, over] / cover[over])
    single = cover <= 1
    torch.testing.assert_close(norm[0, 0][:, single], summed[0, 0][:, single])
    with pytest.raises(ValueError, match="RGBA"):
        sk.render_eq32(bind[:, :3], weights, tinv, composite="normalized")
    with pytest.raises(ValueError, match="composite must be one of"):
        sk.render_eq32(bind, weights, tinv, composite="over")
