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


def test_the_pooling_gate_keeps_the_superpixels_only_where_they_agree_with_the_per_pixel_labels():
    bind = torch.zeros(3, 4, 8, 8)
    bind[:, 3, :, 1:7] = 1.0  # the character: columns 1-6; the background's pixels do not count
    own = torch.zeros(3, 2, 8, 8)
    own[:, 0, :, :4] = own[:, 1, :, 4:] = 1.0  # the network's own labels: channel 0 left, channel 1 right
    pooled = own.clone()
    pooled[1, :, :2, 1:4] = own[1, :, :2, 1:4].flip(0)  # pooling changes 6 of the 48 character pixels (12.5 %)
    pooled[2, :, :1, 1:4] = own[2, :, :1, 1:4].flip(0)  # ... 3 of 48 (6.25 %)
    pooled[2, :, :, 0] = own[2, :, :, 0].flip(0)  # and a background column, which does not count
    got = nw.pooling_gate(bind, pooled, own, gate=0.1)
    torch.testing.assert_close(got[0], pooled[0])  # nothing changed: pooled
    torch.testing.assert_close(got[1], own[1])  # more than the gate changed: the per-pixel logits
    torch.testing.assert_close(got[2], pooled[2])  # less than the gate: pooled
    torch.testing.assert_close(nw.pooling_gate(bind[:, :3], pooled, own, 0.1)[2], own[2])  # opaque RGB: every pixel counts (11 of 64)
    # one pass of a pooling Network A gives what forward gives and the per-pixel weights
    net = nw.NetworkA(m=4, segments=5.0).eval()
    d = ch.generate(2, ch.CharacterConfig(size=32, n=1), seed=3)
    with torch.no_grad():
        pooled_w, own_w, mask = net.pooled_and_own(d["bind"])
        torch.testing.assert_close(pooled_w, net(d["bind"]))
        torch.testing.assert_close(own_w, torch.softmax(net.logits(d["bind"])[:, :4], 1))
    assert mask is None and not torch.allclose(pooled_w, own_w)
