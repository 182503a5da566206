
import pytest
import torch

from deeprig_lite import characters, networks, procedure



def test_refinement_through_the_renderer_recovers_perturbed_transforms():
    from deeprig_lite import skinning, transforms

    S = 32
    d = characters.generate(2, characters.CharacterConfig(size=S, n=2), seed=5)
    w = characters.idealised_weights(d["parts"])  # (2, 15, S, S) the true parts
    truth = transforms.invert(d["target_transforms"])  # (2, 2, 15, 2, 3) pixels
    g = torch.Generator().manual_seed(0)
    turn = transforms.rotation_about(0.15 * (2 * torch.rand(2, 2, 15, generator=g) - 1), torch.full((2, 2, 15, 2), S / 2))
    off = transforms.compose(transforms.rigid(torch.zeros(()), 1.5, -1.0), turn)  # up to 8.6° and 1.8 px
    start = transforms.compose(off, truth).requires_grad_(True)
    err = lambda t: procedure.l2(skinning.render_eq32(d["bind"], w, t, composite="normalized"), d["targets"]).item()
    assert procedure.refine_transforms(d["bind"], w, start, d["targets"], 0) is start
    refined = procedure.refine_transforms(d["bind"], w, start, d["targets"], steps=40, lr=0.02, composite="normalized")
    assert err(refined) < 0.5 * err(start), (err(start), err(refined), err(truth))
    grid = transforms.pixel_grid(S, S)
    centre = torch.einsum("bjhw,hwc->bjc", w, grid) / w.sum((2, 3))[..., None].clamp_min(1)  # (2, 15, 2) each part's centre
    present = w.sum((2, 3)) > 0  # (2, 15)

    def px(t):  # how far from the truth each part's centre lands in the targets (pixels)
        land = lambda T: torch.einsum("bnjik,bjk->bnji", transforms.invert(T)[..., :2], centre) + transforms.invert(T)[..., 2]
        return (land(t.detach()) - land(truth)).norm(dim=-1)[present[:, None].expand(-1, 2, -1)].mean().item()

    assert px(refined) < 0.5 * px(start), (px(start), px(refined))
    refined.sum().backward()  # the correction is a constant: the gradient reaches the unrefined transforms
    assert start.grad is not None and start.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="steps must be >= 0"):
        procedure.refine_transforms(d["bind"], w, start, d["targets"], -1)


def test_regularizers_are_zero_exactly_when_the_text_says():
    d = characters.generate(2, characters.CharacterConfig(size=32, n=2), seed=0)
    s = torch.cat([d["bind"][:, None], d["targets"]], 1)
    a, b = networks.NetworkA(m=5), networks.NetworkB(m=5, n=2, seed=0)
    loss_none, t_none, _ = procedure.training_loss(a, b, s, "none")
    _, t_thesis, _ = procedure.training_loss(a, b, s, "thesis")
    assert t_thesis["reg"] == 0.0  # Network A sees the same bind image twice: Weights A == Weights B
    _, t_id, _ = procedure.training_loss(a, b, s, "identity")
    assert t_id["reg"] > 1e-4  # random initial transforms do not reproduce the bind copies
    bi = networks.NetworkB(m=5, n=2, init="identity")
    with torch.no_grad():
        bi.fc[-1].weight.zero_()
    assert procedure.training_loss(a, bi, s, "identity")[1]["reg"] < 1e-10  # ... the identity does
    # equivariance: zero for weights that move with the image (a constant), non-zero for a network
    # that pins its weights to the canvas
    _, t_eq, _ = procedure.training_loss(a, b, s, "equivariance", generator=torch.Generator().manual_seed(0))
    assert t_eq["reg"] > 0  # a random Network A's weights do not move with the image (its coordinate channels pin them)

    class Pinned(torch.nn.Module):
        def forward(self, x):
            xs = torch.linspace(0, 1, x.shape[-1])
            w = torch.stack([xs.expand(x.shape[-2], -1), 1 - xs.expand(x.shape[-2], -1)])
            return w.expand(x.shape[0], 2, *x.shape[-2:])

    class Uniform(torch.nn.Module):
        def forward(self, x):
            return torch.full((x.shape[0], 2, *x.shape[-2:]), 0.5)

    b2 = networks.NetworkB(m=2, n=2, seed=0)
    g = lambda: torch.Generator().manual_seed(0)
    assert procedure.training_loss(Pinned(), b2, s, "equivariance", generator=g())[1]["reg"] > 1e-4
    assert procedure.training_loss(Uniform(), b2, s, "equivariance", generator=g())[1]["reg"] < 1e-3


@pytest.mark.parametrize("mask", [False, True])
def test_network_a_runs_once_on_one_characters_batch_with_the_same_values_and_gradients(mask):
    torch.manual_seed(0)
    d = characters.generate(1, characters.CharacterConfig(size=32, n=2), seed=3)
    stack = torch.cat([d["bind"][:, None], d["targets"]], 1).expand(3, -1, -1, -1, -1).contiguous()  # one character, 3 poses
    stack[1:, 1:] = stack[1:, 1:].roll(2, -1)  # other targets, the same bind image
    net_a, net_b = networks.NetworkA(m=5, mask=mask), networks.KeypointNetworkB(networks.NetworkBConfig(m=5, n=2))
    calls = []
    net_a.register_forward_hook(lambda mod, inp, out: calls.append(inp[0].shape[0]))
    out = procedure.procedure_a(net_a, net_b, stack)
    grads = torch.autograd.grad(procedure.l2(out.output, stack[:, 1:]), list(net_a.parameters()))
    assert calls == [1]
    # the reference: Network A on every sample, as for different characters
    a = net_a(stack[:, 0])
    w, m_ = a if mask else (a, None)
    torch.testing.assert_close(out.weights, w)
    if mask:
        torch.testing.assert_close(out.mask, m_)
    stack2 = stack.clone()
    stack2[2, 0] += 1e-7 * torch.rand(stack2[2, 0].shape)  # binds no longer equal: Network A on all three
    out2 = procedure.procedure_a(net_a, net_b, stack2)
    grads2 = torch.autograd.grad(procedure.l2(out2.output, stack2[:, 1:]), list(net_a.parameters()))
    assert calls[-1] == 3
    torch.testing.assert_close(out.output, out2.output, rtol=0, atol=1e-5)  # (the renderer sampled the shared layers once)
    for g1, g2 in zip(grads, grads2):
        torch.testing.assert_close(g1, g2, rtol=1e-4, atol=1e-7)
