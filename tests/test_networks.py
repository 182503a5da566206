import math

import pytest
import torch

from deeprig_lite import characters as ch
from deeprig_lite import networks as nw
from deeprig_lite import procedure as pr
from deeprig_lite import transforms as tf


@pytest.mark.parametrize("S,m,n", [(16, 1, 1), (32, 5, 2), (64, 15, 4), (48, 13, 3)])
def test_shapes_and_dtypes_through_both_networks(S, m, n):
    a, b = nw.NetworkA(m=m), nw.NetworkB(m=m, n=n, seed=0)
    stack = torch.rand(2, n + 1, 4, S, S)
    w, tinv = a(stack[:, 0]), b(stack)
    assert w.shape == (2, m, S, S) and w.dtype == torch.float32
    assert tinv.shape == (2, n, m, 2, 3) and tinv.dtype == torch.float32
    out = pr.procedure_a(a, b, stack)
    assert out.output.shape == (2, n, 4, S, S) and out.mask is None


def test_softmax_is_a_partition_of_unity_and_the_thesis_sigmoid_is_not():
    x = torch.rand(3, 4, 32, 32)
    w = nw.NetworkA(m=7)(x)
    assert (w.sum(1) - 1).abs().max() < 1e-5 and (w >= 0).all()
    ws = nw.NetworkA(m=7, activation="sigmoid")(x)
    assert (ws.sum(1) - 1).abs().mean() > 1.0  # seven sigmoids near 0.5 sum to ~3.5, not 1


def test_mask_head_is_separate_and_in_0_1():
    a = nw.NetworkA(m=5, mask=True)
    w, mask = a(torch.rand(2, 4, 32, 32))
    assert mask.shape == (2, 1, 32, 32) and (mask > 0).all() and (mask < 1).all()
    assert (w.sum(1) - 1).abs().max() < 1e-5
    ids = {id(p) for p in a.mask_parameters()}
    assert ids and all(id(p) in {id(q) for q in a.mask_out.parameters()} for p in a.mask_parameters())
    assert not ids & {id(p) for p in a.weights_out.parameters()}


def test_joint_hints_add_input_channels():
    joints = torch.tensor([[[10.0, 12.0], [20.0, 5.0]]])
    h = nw.joint_hints(joints, 32, sigma=2.0, per_joint=True)
    assert h.shape == (1, 2, 32, 32) and h[0, 0, 12, 10] == 1 and h[0, 1, 5, 20] == 1
    a = nw.NetworkA(m=4, hints=2)
    assert a(torch.rand(1, 4, 32, 32), h).shape == (1, 4, 32, 32)
    with pytest.raises(ValueError, match="takes 2 joint-hint channels"):
        a(torch.rand(1, 4, 32, 32))


def test_fraction_sets_the_weights_texture_size():
    # a weights texture of w2 pixels cannot hold detail finer than S / w2: compare high frequencies
    x = torch.rand(1, 4, 64, 64)
    torch.manual_seed(0)
    hi = nw.NetworkA(m=3, fraction=1.0).logits(x)
    torch.manual_seed(0)
    lo = nw.NetworkA(m=3, fraction=0.25).logits(x)
    rough = lambda z: (z[..., 1:] - z[..., :-1]).abs().mean()
    assert rough(lo) < 0.6 * rough(hi)


def test_identity_transforms_from_network_b_reproduce_the_bind_image():
    b = nw.NetworkB(m=6, n=3, init="identity")
    with torch.no_grad():
        b.fc[-1].weight.zero_()
    stack = ch.generate(2, ch.CharacterConfig(size=32, n=3), seed=0)
    s = torch.cat([stack["bind"][:, None], stack["targets"]], 1)
    torch.testing.assert_close(b(s), tf.identity(2, 3, 6), atol=1e-5, rtol=0)
    out = pr.procedure_a(nw.NetworkA(m=6), b, s)
    torch.testing.assert_close(out.output, s[:, :1].expand(2, 3, 4, 32, 32), atol=1e-5, rtol=0)


def test_network_b_random_init_and_affine_variant():
    b = nw.NetworkB(m=5, n=2, init="random", init_angle=0.5, seed=1)
    p = b.params(torch.rand(1, 3, 4, 32, 32))
    assert p[..., 0].abs().max() <= 0.5 + 0.05 and p[..., 0].std() > 0.1  # random angles
    assert nw.NetworkB(m=5, n=2, seed=1).params(torch.zeros(1, 3, 4, 32, 32)).shape == (1, 2, 5, 3)
    aff = nw.NetworkB(m=5, n=2, transform="affine", init="random", seed=1)
    tinv = aff(torch.rand(1, 3, 4, 32, 32))
    R = tf.to_normalized(tinv, 32, 32)[..., :2]
    det = torch.linalg.det(R)
    assert tinv.shape == (1, 2, 5, 2, 3) and (det - 1).abs().max() < 0.1  # starts near rotations


def test_rigid_outputs_use_the_renderer_convention():
    """θ, Δ are normalised: a rotation about the image centre (which stays put in pixels)."""
    b = nw.NetworkB(m=1, n=1, init="identity")
    with torch.no_grad():
        b.fc[-1].weight.zero_()
        b.fc[-1].bias.copy_(torch.tensor([math.pi / 2, 0.0, 0.0]))
    tinv = b(torch.rand(1, 2, 4, 32, 32))[0, 0, 0]
    centre = torch.tensor([[15.5, 15.5]])
    torch.testing.assert_close(tf.apply(tinv, centre), centre, atol=1e-4, rtol=0)


def test_gradients_reach_every_parameter_of_both_networks():
    a, b = nw.NetworkA(m=4, mask=True), nw.NetworkB(m=4, n=2, seed=0)
    s = torch.rand(2, 3, 4, 32, 32)
    loss, _, _ = pr.training_loss(a, b, s, "none")
    loss.backward()
    for net in (a, b):
        for name, p in net.named_parameters():
            assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_the_usage_floor_adds_each_channel_s_shortfall_below_its_floor():
    d = ch.generate(2, ch.CharacterConfig(size=32, n=2), seed=0)
    s = torch.cat([d["bind"][:, None], d["targets"]], 1)
    a, b = nw.NetworkA(m=5), nw.NetworkB(m=5, n=2, seed=0)
    with torch.no_grad():
        a.weights_out.bias.copy_(torch.tensor([3.0, 0.0, 0.0, -2.0, -2.0]))  # two channels nearly dead
    base, _, out = pr.training_loss(a, b, s, "none")
    fg = pr.bind_foreground(s)
    mass = (out.weights * fg).sum((2, 3))  # (B, m)
    share = mass / mass.sum(1, keepdim=True)
    for floor, want_floor in ((0.0, 0.1), (0.3, 0.3)):  # 0: 1/(2m)
        loss, _, _ = pr.training_loss(a, b, s, "none", usage=2.0, usage_floor=floor)
        want = 2.0 * (want_floor - share).clamp_min(0).sum(1).mean()
        assert want > 0
        torch.testing.assert_close(loss - base, want, atol=1e-6, rtol=1e-4)
    # a floor below every channel's share adds nothing
    torch.testing.assert_close(pr.training_loss(a, b, s, "none", usage=2.0, usage_floor=float(share.min()) / 2)[0], base)


def test_regularizers_are_zero_exactly_when_the_text_says():
    d = ch.generate(2, ch.CharacterConfig(size=32, n=2), seed=0)
    s = torch.cat([d["bind"][:, None], d["targets"]], 1)
    a, b = nw.NetworkA(m=5), nw.NetworkB(m=5, n=2, seed=0)
    loss_none, t_none, _ = pr.training_loss(a, b, s, "none")
    _, t_thesis, _ = pr.training_loss(a, b, s, "thesis")
    assert t_thesis["reg"] == 0.0  # Network A sees the same bind image twice: Weights A == Weights B
    _, t_id, _ = pr.training_loss(a, b, s, "identity")
    assert t_id["reg"] > 1e-4  # random initial transforms do not reproduce the bind copies
    bi = nw.NetworkB(m=5, n=2, init="identity")
    with torch.no_grad():
        bi.fc[-1].weight.zero_()
    assert pr.training_loss(a, bi, s, "identity")[1]["reg"] < 1e-10  # ... the identity does
    # equivariance: zero for weights that move with the image (a constant), non-zero for a network
    # that pins its weights to the canvas
    _, t_eq, _ = pr.training_loss(a, b, s, "equivariance", generator=torch.Generator().manual_seed(0))
    assert t_eq["reg"] >= 0

    class Pinned(torch.nn.Module):
        def forward(self, x):
            xs = torch.linspace(0, 1, x.shape[-1])
            w = torch.stack([xs.expand(x.shape[-2], -1), 1 - xs.expand(x.shape[-2], -1)])
            return w.expand(x.shape[0], 2, *x.shape[-2:])

    class Uniform(torch.nn.Module):
        def forward(self, x):
            return torch.full((x.shape[0], 2, *x.shape[-2:]), 0.5)

    b2 = nw.NetworkB(m=2, n=2, seed=0)
    g = lambda: torch.Generator().manual_seed(0)
    assert pr.training_loss(Pinned(), b2, s, "equivariance", generator=g())[1]["reg"] > 1e-4
    assert pr.training_loss(Uniform(), b2, s, "equivariance", generator=g())[1]["reg"] < 1e-3


@pytest.mark.parametrize("make,msg", [
    (lambda: nw.NetworkA(m=0), "m \\(weight channels\\) must be >= 1"),
    (lambda: nw.NetworkA(fraction=0.0), "fraction"),
    (lambda: nw.NetworkA(fraction=1.5), "fraction"),
    (lambda: nw.NetworkA(activation="relu"), "activation"),
    (lambda: nw.NetworkA(m=3)(torch.rand(1, 4, 8, 8)), "smaller than Network A's receptive field"),
    (lambda: nw.NetworkB(m=3, n=2)(torch.rand(1, 3, 4, 8, 8)), "smaller than Network B's receptive field"),
    (lambda: nw.NetworkB(m=3, n=2)(torch.rand(1, 4, 4, 32, 32)), "n\\+1=3"),
    (lambda: nw.NetworkB(m=0, n=2), "m and n must be >= 1"),
    (lambda: nw.NetworkB(transform="skew"), "transform"),
    (lambda: nw.NetworkB(init="zeros"), "init"),
    (lambda: pr.training_loss(nw.NetworkA(m=2), nw.NetworkB(m=2, n=1), torch.rand(1, 2, 4, 32, 32), "bogus"), "regularizer"),
])
def test_bad_configuration_is_a_clear_error(make, msg):
    with pytest.raises(ValueError, match=msg):
        make()


def test_keypoint_network_b_gives_the_identity_when_nothing_moved_and_has_gradients():
    b = nw.make_network_b(m=5, n=3, design="keypoints", seed=0)
    assert isinstance(b, nw.KeypointNetworkB)
    bind = torch.rand(2, 1, 4, 32, 32)
    same = bind.expand(2, 4, 4, 32, 32)  # every target is the bind image
    torch.testing.assert_close(b(same), tf.identity(2, 3, 5), atol=1e-4, rtol=0)
    stack = torch.rand(2, 4, 4, 32, 32)
    tinv = b(stack)
    R = tinv[..., :2]
    torch.testing.assert_close(R @ R.transpose(-1, -2), torch.eye(2).expand(2, 3, 5, 2, 2), atol=1e-4, rtol=0)  # rigid
    tinv.square().sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in b.parameters())
    with pytest.raises(ValueError, match="rigid transforms only"):
        nw.make_network_b(m=5, n=3, design="keypoints", transform="affine")
    with pytest.raises(ValueError, match="design"):
        nw.make_network_b(design="magic")


def test_edge_aware_smoothness_prefers_boundaries_on_the_parts_edges():
    d = ch.generate(4, ch.CharacterConfig(size=48), seed=2)
    ideal = ch.idealised_weights(d["parts"])  # boundaries exactly where one part's colour meets the next
    shifted = torch.roll(ideal, 2, -1)  # the same partition, 2 px off the edges
    constant = torch.zeros_like(ideal)
    constant[:, 0] = 1
    e = lambda w: pr.edge_aware_smoothness(w, d["bind"], sigma=0.05).item()
    assert e(constant) == 0.0
    assert e(shifted) > 5 * e(ideal) > 0
    w = ideal.clone().requires_grad_(True)
    pr.edge_aware_smoothness(torch.softmax(3 * w, 1), d["bind"]).backward()
    assert torch.isfinite(w.grad).all() and w.grad.abs().sum() > 0
    # and it enters the training loss with its weight
    net_a, net_b = nw.NetworkA(m=15), nw.make_network_b(m=15, n=4, design="keypoints")
    stack = torch.cat([d["bind"][:, None], d["targets"]], 1)
    torch.manual_seed(0)
    plain, _, out = pr.training_loss(net_a, net_b, stack)
    smooth, _, _ = pr.training_loss(net_a, net_b, stack, edge_smooth=0.5, edge_sigma=0.05)
    torch.testing.assert_close(smooth - plain, 0.5 * pr.edge_aware_smoothness(out.weights, stack[:, 0], 0.05))


def _cell_centres(H, W):
    """`(2, H, W)` pixel centres in affine_grid's normalised units (align_corners=False): (2x + 1) / W - 1."""
    ys, xs = (2 * torch.arange(H) + 1.0) / H - 1, (2 * torch.arange(W) + 1.0) / W - 1
    return torch.stack(torch.meshgrid(ys, xs, indexing="ij")[::-1])


class _CentroidKeypoints:
    """A stand-in for Network B's keypoints: the coverage centroid, and the direction to the red centroid."""

    def keypoints(self, images):
        N, C, H, W = images.shape
        grid = _cell_centres(H, W)  # (2, H, W)
        a = images[:, 3]
        r = images[:, 0]
        c = torch.einsum("nhw,chw->nc", a, grid) / a.sum((1, 2))[:, None]
        cr = torch.einsum("nhw,chw->nc", r, grid) / r.sum((1, 2))[:, None]
        d = cr - c
        return c[:, None], torch.atan2(d[:, 1], d[:, 0])[:, None], None


class _FixedKeypoints:
    def keypoints(self, images):
        N = images.shape[0]
        return torch.full((N, 1, 2), 0.3), torch.zeros(N, 1), None


def test_keypoint_equivariance_is_small_for_equivariant_keypoints_and_not_for_fixed_ones():
    d = ch.generate(4, ch.CharacterConfig(size=48), seed=4)
    imgs = d["bind"]
    g = lambda: torch.Generator().manual_seed(0)
    eq = pr.keypoint_equivariance(_CentroidKeypoints(), imgs, g()).item()
    fixed = pr.keypoint_equivariance(_FixedKeypoints(), imgs, g()).item()
    assert eq < 0.05 * fixed and fixed > 1e-3
    net_b = nw.make_network_b(m=5, n=2, design="keypoints", seed=0)
    loss = pr.keypoint_equivariance(net_b, imgs, g())
    loss.backward()
    assert torch.isfinite(loss) and net_b.out.weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="keypoint design"):
        pr.keypoint_equivariance(nw.make_network_b(m=5, n=2), imgs, g())


def test_keypoint_network_b_with_a_read_size_reads_the_pooled_images():
    import torch.nn.functional as F

    torch.manual_seed(0)
    fine = nw.make_network_b(m=3, n=2, design="keypoints", seed=0, read_size=32)
    coarse = nw.make_network_b(m=3, n=2, design="keypoints", seed=0)
    coarse.load_state_dict(fine.state_dict())
    stack = torch.rand(2, 3, 4, 64, 64)
    pooled = F.avg_pool2d(stack.flatten(0, 1), 2).view(2, 3, 4, 32, 32)
    torch.testing.assert_close(fine.params(stack), coarse.params(pooled))  # normalised units: the same numbers
    assert fine(stack).shape == (2, 2, 3, 2, 3)
    torch.testing.assert_close(fine.params(pooled), coarse.params(pooled))  # images no larger are read as they are
    with pytest.raises(ValueError, match="read_size 8"):
        nw.make_network_b(m=3, n=2, design="keypoints", read_size=8)


@pytest.mark.parametrize("mask", [False, True])
def test_network_a_runs_once_on_one_characters_batch_with_the_same_values_and_gradients(mask):
    torch.manual_seed(0)
    d = ch.generate(1, ch.CharacterConfig(size=32, n=2), seed=3)
    stack = torch.cat([d["bind"][:, None], d["targets"]], 1).expand(3, -1, -1, -1, -1).contiguous()  # one character, 3 poses
    stack[1:, 1:] = stack[1:, 1:].roll(2, -1)  # other targets, the same bind image
    net_a, net_b = nw.NetworkA(m=5, mask=mask), nw.KeypointNetworkB(nw.NetworkBConfig(m=5, n=2))
    calls = []
    net_a.register_forward_hook(lambda mod, inp, out: calls.append(inp[0].shape[0]))
    out = pr.procedure_a(net_a, net_b, stack)
    grads = torch.autograd.grad(pr.l2(out.output, stack[:, 1:]), list(net_a.parameters()))
    assert calls == [1]
    # the reference: Network A on every sample, as for different characters
    a = net_a(stack[:, 0])
    w, m_ = a if mask else (a, None)
    torch.testing.assert_close(out.weights, w)
    if mask:
        torch.testing.assert_close(out.mask, m_)
    stack2 = stack.clone()
    stack2[2, 0] += 1e-7 * torch.rand(stack2[2, 0].shape)  # binds no longer equal: Network A on all three
    out2 = pr.procedure_a(net_a, net_b, stack2)
    grads2 = torch.autograd.grad(pr.l2(out2.output, stack2[:, 1:]), list(net_a.parameters()))
    assert calls[-1] == 3
    torch.testing.assert_close(out.output, out2.output, rtol=0, atol=1e-5)  # (the renderer sampled the shared layers once)
    for g1, g2 in zip(grads, grads2):
        torch.testing.assert_close(g1, g2, rtol=1e-4, atol=1e-7)


@pytest.mark.parametrize("segments", [0.0, 5.0])
def test_the_output_layer_applied_to_row_inputs_gives_the_weight_logits(segments):
    d = ch.generate(2, ch.CharacterConfig(size=32, n=1), seed=4)
    torch.manual_seed(0)
    net = nw.NetworkA(m=6, segments=segments).eval()
    with torch.no_grad():
        h = net.features(d["bind"])  # (2, c2, 24, 24)
        x = net.row_inputs(h, d["bind"])  # (2, c2, 32, 32)
        want = net.weight_logits(net.output_logits(h, (32, 32))[:, :6], d["bind"])
    assert x.shape == (2, h.shape[1], 32, 32)
    torch.testing.assert_close(net.weights_out(x), want, rtol=1e-4, atol=1e-5)
    if segments:  # pooled: one value per superpixel
        torch.testing.assert_close(nw.segment_mean(x, net.segments(d["bind"])), x)


def test_superpixel_pooling_makes_the_weights_constant_on_segments_that_follow_the_parts():
    d = ch.generate(2, ch.CharacterConfig(size=64, n=1), seed=3)
    seg = nw.bind_segments(d["bind"])  # (2, 64, 64)
    assert seg.shape == (2, 64, 64) and seg.dtype == torch.int64
    assert not set(seg[0].unique().tolist()) & set(seg[1].unique().tolist())  # ids distinct across the batch
    # a superpixel rarely straddles two parts: labelling each by its majority part keeps >= 90 % of the character right
    parts = d["parts"]
    inside = parts >= 0
    majority = torch.zeros_like(parts)
    for k in seg.unique():
        sel = seg == k
        if (sel & inside).any():
            majority[sel] = parts[sel & inside].mode().values
    assert (majority[inside] == parts[inside]).float().mean() > 0.9
    # segment_mean: one value per segment, the segment's mean, and the gradient spread evenly over it
    z = torch.randn(2, 3, 64, 64, requires_grad=True)
    pooled = nw.segment_mean(z, seg)
    k = int(seg[0, 32, 32])
    sel = seg[0] == k
    torch.testing.assert_close(pooled[0, :, sel], z[0, :, sel].mean(1, keepdim=True).expand(-1, int(sel.sum())).detach())
    pooled[0, 0, 32, 32].backward()
    torch.testing.assert_close(z.grad[0, 0][sel], torch.full((int(sel.sum()),), 1.0 / float(sel.sum())))
    assert z.grad[0, 0][~sel].abs().max() == 0 and z.grad[1].abs().max() == 0
    # Network A with superpixels: partition of unity, constant on every segment; the segments are reused for the same image
    net = nw.NetworkA(m=5, segments=5.0)
    w = net(d["bind"])
    torch.testing.assert_close(w.sum(1), torch.ones(2, 64, 64))
    torch.testing.assert_close(nw.segment_mean(w.detach(), seg), w.detach())  # its own segment mean: constant on each segment
    first = net.segments(d["bind"])
    assert net.segments(d["bind"].clone()) is first and not torch.equal(net.segments(d["bind"].flip(-1)), first)
    flipped = net.segments(d["bind"].flip(-1))
    assert net.segments(d["bind"]) is first  # two batches are kept: a fixed test set and training's batch keep theirs
    net.segments(d["bind"][:1])  # a third batch evicts the one kept longest
    assert net.segments(d["bind"].flip(-1)) is flipped and net.segments(d["bind"]) is not first
    assert nw.NetworkA(m=5)(d["bind"]).detach().flatten(2).std(2).mean() > 0  # off by default: per-pixel weights
    with pytest.raises(ValueError, match="superpixel scale"):
        nw.NetworkA(m=5, segments=-1.0)


def _two_colour_bind(S=16, boundary=8, blend=None):
    """An opaque-alpha RGBA bind image: red left of column `boundary`, blue from it on; `blend` (a red share) on that column."""
    bind = torch.zeros(1, 4, S, S)
    bind[0, 0, :, :boundary] = 1.0
    bind[0, 2, :, boundary:] = 1.0
    if blend is not None:
        bind[0, :3, :, boundary] = torch.tensor([blend, 0.0, 1 - blend])[:, None]
    bind[0, 3] = 1.0
    return bind


def _soft_split(S, column, m=3):
    """Weights `(1, m, S, S)`: channel 0 left of `column`, channel 1 from it on (0.8 / 0.15 / 0.05), channel 2 nowhere."""
    w = torch.full((1, m, S, S), 0.05)
    w[0, 0], w[0, 1] = 0.15, 0.15
    w[0, 0, :, :column], w[0, 1, :, column:] = 0.8, 0.8
    return w / w.sum(1, keepdim=True)


def test_band_recut_moves_a_boundary_one_pixel_off_onto_the_colour_boundary_and_keeps_the_partition():
    S = 16
    bind = _two_colour_bind(S, boundary=8)
    for column in (7, 9):  # the weights' boundary a pixel left of the colour boundary, and a pixel right of it
        w = _soft_split(S, column)
        out = nw.band_recut(bind, w, radius=3, passes=1)
        assert (out.argmax(1)[0, :, :8] == 0).all() and (out.argmax(1)[0, :, 8:] == 1).all()
        torch.testing.assert_close(out.sum(1), w.sum(1))  # the partition of unity stays
        moved = (out != w).any(1)[0]
        assert moved[:, min(column, 8):max(column, 8)].all() and moved.sum() == S  # only the wrong column: its two channels trade
        torch.testing.assert_close(out[0, :, 0, 7 if column == 9 else 8].sort().values, w[0, :, 0, 0].sort().values)
    aligned = _soft_split(S, 8)
    assert torch.equal(nw.band_recut(bind, aligned), aligned)  # weights already on the colour boundary: untouched
    # an antialiased column goes to the colour it is nearer, from the other side: 70 % red -> the red channel, 30 % -> the blue one
    for blend, want, column in ((0.7, 0, 8), (0.3, 1, 9)):
        w = _soft_split(S, column)
        assert (w.argmax(1)[0, :, 8] != want).all()
        assert (nw.band_recut(_two_colour_bind(S, 8, blend), w, 3, 1).argmax(1)[0, :, 8] == want).all()
    # outside the character (alpha 0) nothing moves, and an opaque RGB image works as one whose alpha is 1
    clear = bind.clone()
    clear[:, 3] = 0
    assert torch.equal(nw.band_recut(clear, _soft_split(S, 7)), _soft_split(S, 7))
    torch.testing.assert_close(nw.band_recut(bind[:, :3], _soft_split(S, 7)), nw.band_recut(bind, _soft_split(S, 7)))
    with pytest.raises(ValueError, match="radius must be >= 1"):
        nw.band_recut(bind, w, radius=0)
    with pytest.raises(ValueError, match="must agree in batch and size"):
        nw.band_recut(bind, w[..., :8])


def test_network_a_re_cuts_its_band_in_eval_mode_only_while_band_in_use():
    d = ch.generate(2, ch.CharacterConfig(size=32, n=1), seed=1)
    torch.manual_seed(0)
    net = nw.NetworkA(m=5, segments=5.0, band=3)
    plain = nw.NetworkA(m=5, segments=5.0)
    plain.load_state_dict(net.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(net.train()(d["bind"]), plain.train()(d["bind"]))  # training mode: Network A's own weights
        own = plain.eval()(d["bind"])
        torch.testing.assert_close(net.eval()(d["bind"]), nw.band_recut(d["bind"], own, 3, nw.BAND_PASSES))
        net.band_in_use = False
        torch.testing.assert_close(net(d["bind"]), own)
    assert nw.config_dict(net)["band"] == 3
    with pytest.raises(ValueError, match="band .* must be >= 0"):
        nw.NetworkA(m=5, band=-1)
