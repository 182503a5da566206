import copy

import pytest
import torch

from deeprig_lite import characters, networks, procedure, recipes, reseeding, runs, training
from deeprig_lite.model import RigModel

from helpers import SMALL, losses


def _rig(design):
    cfg = recipes.TrainConfig(**{**SMALL, "m": 5, "b_design": design}).resolved()
    return RigModel(cfg, in_channels=4), cfg


@pytest.mark.parametrize("design", ["keypoints", "regress"])
def test_reseeding_restarts_a_dead_channel_as_a_noisy_copy_of_the_worst_fitting_one(design):
    torch.manual_seed(0)
    rig, cfg = _rig(design)
    with torch.no_grad():
        rig.net_a.weights_out.bias[3] = -50.0  # channel 3 holds no pixels: dead
    opt = torch.optim.Adam(rig.parameters(), lr=1e-3)
    d = characters.generate(4, characters.CharacterConfig(size=16, n=2), seed=1)
    stack = torch.cat([d["bind"][:, None], d["targets"]], 1)
    loss, _, out = rig(stack)
    loss.backward()
    opt.step()
    won, blame = reseeding.channel_fit(out, stack)
    assert won.shape == blame.shape == (5,) and won.sum().item() == pytest.approx(1.0, abs=1e-5)
    assert won[3] == 0 and blame[3] < 1e-6 * blame.sum()  # a dead channel is blamed for nothing
    fg = procedure.bind_foreground(stack)
    share = (out.weights * fg).sum((0, 2, 3)) / (out.weights * fg).sum()  # (an untrained network's channels all hold some weight)
    src = int(torch.argmax(torch.where(share >= 0.01, blame, torch.zeros(5))))
    pairs = reseeding.reseed_dead_channels(rig, opt, share, blame, min_share=0.01, seed=0)
    assert pairs == [(3, src)]
    a = rig.net_a.weights_out
    assert a.bias[3] == a.bias[src]
    diff = (a.weight[3] - a.weight[src]).abs().max()
    assert 0 < diff < 0.5 * a.weight[src].abs().max()  # a copy, with a little noise to break the tie
    assert torch.equal(opt.state[a.weight]["exp_avg"][3], opt.state[a.weight]["exp_avg"][src])
    with torch.no_grad():
        new = rig.net_a(stack[:, 0])
        before = out.weights
    # the two copies now share what the source held
    share_new = (new * stack[:, 0, 3:4]).sum((0, 2, 3)) / (stack[:, 0, 3:4].sum() + 1e-9)
    share_old = (before * stack[:, 0, 3:4]).sum((0, 2, 3)) / (stack[:, 0, 3:4].sum() + 1e-9)
    assert share_new[3] > 0.2 * share_old[src] and share_new[src] < 0.8 * share_old[src]
    with torch.no_grad():
        p = rig.net_b.params(stack)  # (B, n, m, 3): the copy moves like its source, up to the noise
    assert (p[:, :, 3] - p[:, :, src]).abs().max() < 0.5 * p[:, :, src].abs().max() + 0.05
    # nothing dead: nothing changes
    assert reseeding.reseed_dead_channels(rig, opt, torch.full((5,), 0.2), blame) == []
    # the source with the largest score, sources to avoid, and live channels freed for a split (refinement's merges)
    share2, blame2 = torch.tensor([0.0, 0.4, 0.3, 0.2, 0.1]), torch.tensor([0.0, 0.1, 0.2, 0.3, 0.4])
    assert reseeding.reseed_dead_channels(rig, opt, share2, blame2) == [(0, 4)]
    assert reseeding.reseed_dead_channels(rig, opt, share2, blame2, avoid=[4]) == [(0, 3)]
    assert reseeding.reseed_dead_channels(rig, opt, share2, blame2, freed=[2]) == [(0, 4), (2, 3)]
    assert reseeding.reseed_dead_channels(rig, opt, share2, lambda: blame2, max_new=1) == [(0, 4)]  # a score asked for when due
    # every live channel avoided: they are copied all the same (else nothing would ever be split again)
    assert reseeding.reseed_dead_channels(rig, opt, share2, blame2, avoid=[1, 2, 3, 4]) == [(0, 4)]


def test_a_training_run_reseeds_dead_channels_and_logs_it(tmp_path):
    cfg = recipes.TrainConfig(epochs=6, reseed=dict(every=4, share=0.1), **{**SMALL, "m": 8})
    training.train(cfg, tmp_path / "run", quiet=True)
    events = [e for e in losses(tmp_path / "run") if "reseeded" in e]
    assert events and all(len(pair) == 2 for e in events for pair in e["reseeded"])


def test_a_training_run_teaches_the_split_from_the_weights_the_channel_was_judged_dead_on(tmp_path, monkeypatch):
    seen, split = [], reseeding.split_targets

    def spy(weights, fg, pairs, **kw):
        if any(new >= weights.shape[1] for new, _ in pairs):  # split_gains' candidate cuts (the far half as channel m)
            return split(weights, fg, pairs, **kw)
        won = (procedure.hard_weights(weights) * fg).sum((2, 3))  # (B, m) pixels won, as channel_fit judges them
        seen.append([(float((won[:, new] / won.sum(1)).mean()), int(won[:, src].sum())) for new, src in pairs])
        return split(weights, fg, pairs)

    monkeypatch.setattr(reseeding, "split_targets", spy)
    cfg = recipes.TrainConfig(epochs=6, reseed=dict(every=4, share=0.02, teach=3), **{**SMALL, "m": 8})
    training.train(cfg, tmp_path / "run", quiet=True)
    assert seen and all(pairs for pairs in seen)
    # the weights from before the copy: the new channel still wins (almost) nothing, the source its whole region
    assert all(share < 0.02 and src_pixels > 0 for pairs in seen for share, src_pixels in pairs), seen


def test_a_cut_gives_the_far_side_the_fraction_asked_for():
    fg = torch.zeros(1, 1, 16, 16)
    fg[0, 0, 2:14, 6:10] = 1  # a vertical bar with a crossbar at the top: the bar's lower end is the far one
    fg[0, 0, 2:4, 2:14] = 1
    whole = torch.full((1, 3, 16, 16), 0.1)
    whole[0, 0][fg[0, 0] > 0] = 1.0
    half, mask = reseeding.split_targets(whole, fg, [(2, 0)])
    assert torch.equal(reseeding.split_targets(whole, fg, [(2, 0)], cuts={2: None})[0], half)  # None: the centroid's cut
    region = int(mask.sum())
    for f in (0.2, 0.4):
        cut, cut_mask = reseeding.split_targets(whole, fg, [(2, 0)], cuts={2: f})
        far = cut[mask] == 2
        assert torch.equal(cut_mask, mask) and abs(int(far.sum()) - f * region) <= 4, (int(far.sum()), f * region)  # a row is 4 pixels
        assert ((cut == 2) <= (half == 2)).all()  # the far end of the centroid's far half
        assert (cut[0, 13, 6:10] == 2).all() and (cut[0, 2:4] != 2).all()  # the bar's foot goes, the crossbar stays
    assert reseeding.split_targets(whole, fg, [(2, 0)], cuts={1: 0.2})[0].equal(half)  # a cut for another channel changes nothing


def test_channel_fit_counts_the_pixels_each_channel_wins():
    from deeprig_lite import transforms

    stack = torch.rand(2, 3, 4, 16, 16)
    stack[:, :, 3] = 1.0
    logits = torch.zeros(2, 4, 16, 16)
    logits[:, 0] = 0.1  # channel 0 wins every pixel by a hair; all four hold about the same mass
    w = torch.softmax(logits, 1)
    assert (w * stack[:, 0, 3:4]).sum((0, 2, 3)).div(2 * 256).min() > 0.2
    out = procedure.ProcedureOutput(stack[:, 1:], w, transforms.identity(2, 2, 4))
    won, _ = reseeding.channel_fit(out, stack)
    torch.testing.assert_close(won, torch.tensor([1.0, 0.0, 0.0, 0.0]))
    torch.testing.assert_close(reseeding.channel_shares(w, stack[:, 0, 3:4]), won)


def _before_a_split(net, bind, labels, inside, steps=60):
    """The state a re-seeding meets: Network A trained to `labels` (channels 0 and 1), channel 2 made a copy of channel 1."""
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    for _ in range(steps):
        ce = torch.nn.functional.cross_entropy(net.weight_logits(net.logits(bind), bind), labels, reduction="none")[inside]
        opt.zero_grad()
        ce.mean().backward()
        opt.step()
    for param in (net.weights_out.weight, net.weights_out.bias):  # the re-seeding's own copy, without its noise
        reseeding.copy_rows(param, None, [2], [1], 0.0, None)


def test_a_reseeded_copy_is_taught_the_far_half_of_its_sources_region():
    S = 32
    fg = torch.zeros(1, 1, S, S)
    fg[0, 0, 8:24, 4:12] = 1  # the body: a block on the left
    fg[0, 0, 14:18, 12:30] = 1  # an arm reaching right from it
    w = torch.zeros(1, 3, S, S)
    w[0, 0] = 1
    w[0, 0, 14:18, 12:30] = 0
    w[0, 1, 14:18, 12:30] = 1  # channel 1 holds the arm, channel 2 is dead
    target, where = reseeding.split_targets(w, fg, [(2, 1)])
    assert torch.equal(where[0], w[0, 1] > 0)
    arm = target[0, 14:18, 12:30]
    assert (arm[:, -6:] == 2).all() and (arm[:, :6] == 1).all()  # the hand end goes to the new channel
    assert (target[0][w[0, 0] > 0] == 0).all()  # other pixels keep their labels
    torch.manual_seed(0)
    net = networks.NetworkA(m=3)
    bind = torch.rand(1, 4, S, S) * fg
    _before_a_split(net, bind, w.argmax(1), fg[:, 0] > 0)
    before = torch.nn.functional.cross_entropy(net.logits(bind), target, reduction="none")[where].mean().item()
    params = {k: v.clone() for k, v in net.state_dict().items()}
    after = reseeding.teach_split(net, bind, target, where, [2], steps=300)
    assert after < 0.5 * before
    with torch.no_grad():
        lab = net(bind).argmax(1)[0]
    assert (lab[14:18, 26:30] == 2).float().mean() > 0.9 and (lab[14:18, 12:16] == 2).float().mean() < 0.1
    # only the new channel's row of the output layer learned
    changed = [k for k, v in net.state_dict().items() if not torch.equal(v, params[k])]
    assert changed == ["weights_out.weight", "weights_out.bias"], changed
    assert torch.equal(net.weights_out.weight[:2], params["weights_out.weight"][:2]) and torch.equal(net.weights_out.bias[:2], params["weights_out.bias"][:2])


def test_teach_split_takes_the_same_steps_as_resizing_and_pooling_the_logits_every_step():
    d = characters.generate(4, characters.CharacterConfig(size=32, n=1), seed=2)
    bind = d["bind"]
    torch.manual_seed(0)
    net = networks.NetworkA(m=6, segments=5.0).eval()
    with torch.no_grad():
        lab = net(bind).argmax(1)
    target = torch.where(torch.rand(lab.shape, generator=torch.Generator().manual_seed(1)) < 0.5, lab, 2)  # (4, S, S)
    mask = bind[:, 3] > 0.5
    ref, before = copy.deepcopy(net), net.weights_out.weight.detach().clone()
    with torch.no_grad():
        feats = ref.features(bind)

    def ce():  # the cross-entropy the layer's output goes through, every step
        return torch.nn.functional.cross_entropy(ref.weight_logits(ref.output_logits(feats, bind.shape[-2:])[:, :6], bind), target,
                                                 reduction="none")[mask].mean()

    want = reseeding.train_rows(ref.weights_out, [2, 4], ce, 20, 1e-2)
    got = reseeding.teach_split(net, bind, target, mask, [2, 4], steps=20)
    assert abs(got - want) < 1e-4 * want
    torch.testing.assert_close(net.weights_out.weight, ref.weights_out.weight, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(net.weights_out.bias, ref.weights_out.bias, rtol=1e-4, atol=1e-5)
    moved = (net.weights_out.weight - before).flatten(1).abs().amax(1) > 0  # (6,) only the taught rows
    assert moved.tolist() == [False, False, True, False, True, False]
    assert reseeding.teach_split(net, bind, target, torch.zeros_like(mask), [2]) == 0.0  # nothing to teach: nothing changes
    torch.testing.assert_close(net.weights_out.bias, ref.weights_out.bias, rtol=1e-4, atol=1e-5)


def test_teaching_a_split_moves_whole_superpixels_when_network_a_pools():
    d = characters.generate(1, characters.CharacterConfig(size=64, n=1), seed=5)
    bind, parts = d["bind"], d["parts"][0]
    arm = (parts >= 3) & (parts <= 5)  # the left arm: upper arm, forearm, hand
    w = torch.stack([((parts >= 0) & ~arm).float(), arm.float(), torch.zeros_like(arm, dtype=torch.float)])[None]
    fg = (parts >= 0).float()[None, None]
    target, where = reseeding.split_targets(w, fg, [(2, 1)])
    torch.manual_seed(0)
    net = networks.NetworkA(m=3, segments=5.0)
    _before_a_split(net, bind, w.argmax(1), fg[:, 0] > 0)
    reseeding.teach_split(net, bind, target, where, [2], steps=300)
    with torch.no_grad():
        wt = net(bind)
    torch.testing.assert_close(networks.segment_mean(wt, net.segments(bind)), wt, atol=1e-4, rtol=0)  # one value per superpixel
    lab = wt.argmax(1)[0]
    assert (lab[(target[0] == 2) & where[0]] == 2).float().mean() > 0.9  # the hand end of the arm went to the new channel
    assert (lab[(target[0] == 1) & where[0]] == 2).float().mean() < 0.3  # the shoulder end stayed with the source
    assert (lab[(parts >= 0) & ~arm] == 0).all()  # and the body with its channel


def test_split_gains_pick_the_channel_that_holds_two_parts_moving_apart():
    from deeprig_lite import skinning, transforms

    S = 32
    d = characters.generate(4, characters.CharacterConfig(size=S, n=3), seed=5)
    names = d["part_names"]
    w = characters.idealised_weights(d["parts"])  # (4, 15, S, S) the true parts ...
    truth = transforms.invert(d["target_transforms"])  # (4, 3, 15, 2, 3)
    targets = skinning.render_eq32(d["bind"], w, truth, composite="normalized")  # ... reproduce these targets exactly
    shin, foot, chest = names.index("l_shin"), names.index("l_foot"), names.index("chest")
    w[:, shin] += w[:, foot]  # the foot carried by the shin's channel and transform
    w[:, foot] = 0.5 * w[:, chest]  # the foot's channel a second channel of the chest, moving with it
    w[:, chest] *= 0.5
    tinv = truth.clone()
    tinv[:, :, foot] = truth[:, :, chest]
    stack = torch.cat([d["bind"][:, None], targets], 1)
    out = procedure.ProcedureOutput(None, w, tinv, None)
    gain = reseeding.split_gains(out, stack, steps=5, lr=0.01, samples=4, composite="normalized")
    assert gain.shape == (15,) and int(gain.argmax()) == shin, gain
    assert gain[shin] > 0.1 and (gain[torch.arange(15) != shin] < 0.3 * gain[shin]).all(), gain  # a shared chest gains nothing
    # on fewer samples: the same shape, finite
    assert torch.isfinite(reseeding.split_gains(out, stack, steps=2, samples=2, composite="normalized")).all()
    # only the free joints are refined
    free = torch.zeros(4, 15, dtype=torch.bool)
    free[:, shin] = True
    moved = procedure.refine_transforms(d["bind"], w, tinv, targets, 3, 0.01, "normalized", free=free)
    assert torch.equal(moved[:, :, ~free[0]], tinv[:, :, ~free[0]]) and not torch.equal(moved[:, :, shin], tinv[:, :, shin])


def test_a_training_run_splits_by_gain(tmp_path, monkeypatch):
    gains, calls = [], []  # the gains computed, and per re-seeding call (the scores it ranked sources by, the gains just computed)
    split_gains, reseed = reseeding.split_gains, reseeding.reseed_dead_channels

    def spy_gains(*args, **kwargs):
        gains.append(split_gains(*args, **kwargs))
        return gains[-1]

    def spy_reseed(rig, opt, share, blame, *args, **kwargs):
        def score():  # what the re-seeding ranks the sources by, when it asks for it
            value = blame() if callable(blame) else blame
            calls.append((value.clone(), gains[-1] if gains and len(gains) > sum(g is not None for _, g in calls) else None))
            return value
        return reseed(rig, opt, share, score, *args, **kwargs)

    monkeypatch.setattr(reseeding, "split_gains", spy_gains)
    monkeypatch.setattr(reseeding, "reseed_dead_channels", spy_reseed)
    cfg = recipes.TrainConfig(epochs=6, reseed=dict(every=4, share=0.1, source="gain"), **{**SMALL, "m": 8})
    training.train(cfg, tmp_path / "run", quiet=True)
    events = [e for e in losses(tmp_path / "run") if "reseeded" in e]
    assert gains and len(gains) == len(events)  # the gains are computed when a split is due, and only then ...
    # ... and the sources are ranked by them
    assert calls and all(g.shape == (8,) and torch.equal(blame, g) for blame, g in calls if g is not None)


def test_a_split_on_trial_is_undone_when_its_copy_dies_and_its_source_is_then_avoided(tmp_path, monkeypatch):
    # a split whose copy is made to hold no pixels (its output bias far below the others) is judged 3 steps later and undone: the
    # run then holds exactly the state of a run stopped at the split, and the next split copies another channel
    real = reseeding.reseed_dead_channels

    def killing(rig, *args, **kwargs):
        pairs = real(rig, *args, **kwargs)
        with torch.no_grad():
            for d, _ in pairs:
                rig.net_a.weights_out.bias[d] = -1e4
        return pairs

    base = dict(epochs=10, ema=0.0, a_segments=0.0, **{**SMALL, "m": 8})
    r = dict(every=8, share=0.1, source="blame", trial=0.375, trial_from=0.0)  # judged 3 of 8 steps later
    training.train(recipes.TrainConfig(max_steps=8, reseed=dict(r, every=0), **base), tmp_path / "stopped", quiet=True)
    training.train(recipes.TrainConfig(max_steps=20, reseed=r, **base), tmp_path / "judged", quiet=True)
    monkeypatch.setattr(reseeding, "reseed_dead_channels", killing)
    training.train(recipes.TrainConfig(max_steps=11, reseed=r, **base), tmp_path / "undone", quiet=True)
    training.train(recipes.TrainConfig(max_steps=20, reseed=r, **base), tmp_path / "avoided", quiet=True)
    training.train(recipes.TrainConfig(max_steps=20, reseed=dict(r, trial_from=0.5), **base), tmp_path / "late", quiet=True)
    late = [e for e in losses(tmp_path / "late") if "reseeded" in e or "split_trial" in e]
    assert [e["step"] for e in late if "reseeded" in e] == [8, 16]  # the event at progress 7/20 is not judged, the one at 15/20 is
    assert [e["step"] for e in late if "split_trial" in e] == [19]
    judged = [e["split_trial"] for e in losses(tmp_path / "judged") if "split_trial" in e]
    assert judged and all(t["kept"] == (min(min(s) for s in t["shares"]) >= 0.1) for t in judged)  # the rule, as logged
    undone = [e for e in losses(tmp_path / "undone") if "split_trial" in e]
    assert len(undone) == 1 and undone[0]["step"] == 11 and not undone[0]["split_trial"]["kept"]
    assert all(s[0] == 0 for s in undone[0]["split_trial"]["shares"])  # the copies held nothing
    stopped, after = (runs.load_run(tmp_path / name)[0].state_dict() for name in ("stopped", "undone"))
    for k in stopped:
        torch.testing.assert_close(after[k], stopped[k], rtol=0, atol=0, msg=k)
    events = [e["reseeded"] for e in losses(tmp_path / "avoided") if "reseeded" in e]
    assert len(events) == 2 and not {k for _, k in events[0]} & {k for _, k in events[1]}  # the failed sources are not copied again
    assert recipes.TrainConfig().resolved().reseed.trial == 0.5 and recipes.TrainConfig(recipe="thesis").resolved().reseed.trial == 0


def test_restore_channels_puts_back_only_the_channels_rows_and_their_adam_moments():
    import copy

    cfg = recipes.TrainConfig(**{**SMALL, "m": 6}).resolved()
    rig = RigModel(cfg)
    opt = torch.optim.Adam(rig.parameters(), lr=1e-2)
    stack = torch.rand(2, 3, 4, 16, 16)

    def step():
        opt.zero_grad()
        rig(stack)[0].backward()
        opt.step()

    step()
    state = copy.deepcopy((rig.state_dict(), opt.state_dict()))
    before = {n: p.detach().clone() for n, p in rig.named_parameters()}
    step()
    after = {n: p.detach().clone() for n, p in rig.named_parameters()}
    moments = {n: opt.state[p]["exp_avg"].clone() for n, p in rig.named_parameters()}
    reseeding.restore_channels(rig, opt, state, [1, 4])
    now = dict(rig.named_parameters())
    last, rows = reseeding.joint_rows(rig.net_b, [1, 4])
    restored = {id(rig.net_a.weights_out.weight): [1, 4], id(rig.net_a.weights_out.bias): [1, 4], id(last.weight): rows,
                id(last.bias): rows}
    for name, p in now.items():
        r = restored.get(id(p), [])
        keep = torch.ones(p.shape[0], dtype=torch.bool)
        keep[r] = False
        assert torch.equal(p.detach()[keep], after[name][keep]) and torch.equal(opt.state[p]["exp_avg"][keep], moments[name][keep]), name
        if r:
            assert torch.equal(p.detach()[r], before[name][r]) and not torch.equal(after[name][r], before[name][r]), name
            saved = state[1]["state"][list(now).index(name)]["exp_avg"][r]  # (one parameter group: numbered as named_parameters)
            assert torch.equal(opt.state[p]["exp_avg"][r], saved), name
    assert len(restored) == 4 and sum(1 for p in now.values() if id(p) in restored) == 4


def test_a_trial_undoes_only_the_failed_split_of_an_event_and_the_whole_event_where_all_failed(tmp_path, monkeypatch):
    # an event with two splits, the first copy (or both) made to hold nothing and every other channel judged alive. Judged 3 steps
    # later, only the first pair's rows go back (to a run stopped before the event), the second split and the rest of the networks
    # keep their training; where both failed, everything goes back
    real, real_fit, killed = reseeding.reseed_dead_channels, reseeding.channel_fit, []

    def two_splits(kill):
        def reseed(rig, opt, share, *args, **kwargs):
            forced = share.clone()
            forced[torch.argsort(share)[:2]] = -1.0  # the two emptiest channels are dead: two splits
            pairs = real(rig, opt, forced, *args, **kwargs)
            killed[:] = [d for d, _ in pairs[:kill]]
            with torch.no_grad():
                rig.net_a.weights_out.bias[killed] = -1e4
            return pairs
        return reseed

    def fit(*args, **kwargs):  # every channel holds pixels but the killed copies
        share, blame = real_fit(*args, **kwargs)
        share = share.clamp_min(0.05)
        share[killed] = 0.0
        return share, blame

    base = dict(epochs=10, ema=0.0, a_segments=0.0, **{**SMALL, "m": 8})
    r = dict(every=8, share=0.01, source="blame", trial=0.375, trial_from=0.0)
    training.train(recipes.TrainConfig(max_steps=8, reseed=dict(r, every=0), **base), tmp_path / "stopped", quiet=True)
    monkeypatch.setattr(reseeding, "channel_fit", fit)
    for name, kill in (("one", 1), ("both", 2)):
        monkeypatch.setattr(reseeding, "reseed_dead_channels", two_splits(kill))
        training.train(recipes.TrainConfig(max_steps=11, reseed=r, **base), tmp_path / name, quiet=True)
    trial = [e["split_trial"] for e in losses(tmp_path / "one") if "split_trial" in e]
    assert len(trial) == 1 and len(trial[0]["pairs"]) == 2 and not trial[0]["kept"]
    (d1, k1), (d2, k2) = trial[0]["pairs"]
    assert trial[0]["shares"][0][0] == 0 and min(trial[0]["shares"][1]) >= 0.05 and trial[0]["undone"] == [[d1, k1]], trial
    stopped = runs.load_run(tmp_path / "stopped")[0]
    rig = runs.load_run(tmp_path / "one")[0]
    last, rows = reseeding.joint_rows(rig.net_b, [d1, k1])
    last_s, _ = reseeding.joint_rows(stopped.net_b, [d1, k1])
    _, rows2 = reseeding.joint_rows(rig.net_b, [d2])
    for p, q, r, r2 in ((rig.net_a.weights_out.weight, stopped.net_a.weights_out.weight, [d1, k1], [d2]),
                        (last.weight, last_s.weight, rows, rows2)):
        assert torch.equal(p[r], q[r]) and not torch.equal(p[r2], q[r2])  # the failed pair is back, the living split is not
    trained = dict(rig.named_parameters())  # the networks' other layers kept their three steps of training
    assert any(not torch.equal(p, trained[n]) for n, p in stopped.named_parameters() if ".out." not in n and "weights_out" not in n)
    whole = [e["split_trial"] for e in losses(tmp_path / "both") if "split_trial" in e]  # both failed: the whole event goes back
    assert not whole[0]["kept"] and whole[0]["undone"] is None
    for k, v in runs.load_run(tmp_path / "both")[0].state_dict().items():
        torch.testing.assert_close(v, stopped.state_dict()[k], rtol=0, atol=0, msg=k)


def test_a_split_on_trial_survives_a_resume(tmp_path):
    # the checkpoint at step 10 holds the trial of step 8's split (judged at 11): resumed, the run ends where an unbroken one does
    # (no schedule follows the run's progress here: no average, re-seeding to the end, a constant learning rate)
    base = dict(epochs=10, ema=0.0, a_segments=0.0, reseed=dict(every=8, share=0.1, source="blame", trial=0.375, trial_from=0.0, until=1.0),
                **{**SMALL, "m": 8, "checkpoint_every": 5})
    training.train(recipes.TrainConfig(max_steps=20, **base), tmp_path / "whole", quiet=True)
    training.train(recipes.TrainConfig(max_steps=10, **base), tmp_path / "broken", quiet=True)
    ck = torch.load(tmp_path / "broken" / "checkpoints" / "last.pt", weights_only=False)
    assert ck["step"] == 10 and ck["reseeding"]["split_trial"]["until"] == 11
    training.train(recipes.TrainConfig(max_steps=20, **base), tmp_path / "broken", resume=True, quiet=True)
    trials = [[e["step"] for e in losses(tmp_path / name) if "split_trial" in e] for name in ("whole", "broken")]
    assert trials[0] == trials[1] and 11 in trials[0]
    whole, broken = (torch.load(tmp_path / name / "checkpoints" / "last.pt", weights_only=False)["model"] for name in ("whole", "broken"))
    for k in whole:
        torch.testing.assert_close(broken[k], whole[k], rtol=0, atol=0, msg=k)


def test_split_gains_equal_the_gains_with_every_channel_rendered_at_every_step():
    """split_gains refines each candidate's own channel over the other channels' moved layers (`rest`): in float64 it must
    equal the move as defined — every channel rendered, only the candidate's joints free (`refine_transforms(free=...)`)."""
    from deeprig_lite import skinning

    S, b, steps, lr = 16, 2, 3, 0.01
    torch.manual_seed(0)
    d = characters.generate(b, characters.CharacterConfig(size=S, n=2), seed=9)
    stack = torch.cat([d["bind"][:, None], d["targets"]], 1).double()
    m = 5
    w = torch.softmax(3 * torch.randn(b, m, S, S, dtype=torch.float64), 1)
    tinv = (torch.eye(3, dtype=torch.float64)[:2] + 0.5 * torch.randn(b, 2, m, 2, 3, dtype=torch.float64)).contiguous()
    out = procedure.ProcedureOutput(None, w, tinv, None)
    fast = reseeding.split_gains(out, stack, steps=steps, lr=lr, samples=b, composite="normalized")
    bind, targets = stack[:, 0].repeat(m, 1, 1, 1), stack[:, 1:].repeat(m, 1, 1, 1, 1)
    fg = procedure.bind_foreground(stack)

    def error(weights, t, free):
        t = procedure.refine_transforms(bind, weights, t, targets, steps, lr, "normalized", free=free)
        return (skinning.render_eq32(bind, weights, t, composite="normalized") - targets).square().sum((1, 2, 3, 4))

    alone = torch.eye(m, dtype=torch.bool).repeat_interleave(b, 0)  # (m·b, m)
    one = error(w.repeat(m, 1, 1, 1), tinv.repeat(m, 1, 1, 1, 1), alone)
    split_w, split_t = [], []
    for j in range(m):
        far = (reseeding.split_targets(w, fg, [(m, j)])[0] == m).double()  # (b, S, S)
        near = w.clone()
        near[:, j] *= 1 - far
        split_w.append(torch.cat([near, (w[:, j] * far)[:, None]], 1))
        split_t.append(torch.cat([tinv, tinv[:, :, j:j + 1]], 2))
    two = error(torch.cat(split_w), torch.cat(split_t), torch.cat([alone, torch.ones(m * b, 1, dtype=torch.bool)], 1))
    slow = (one - two).view(m, b).sum(1)
    assert slow.abs().max() > 1e-3  # the gains are not all zero
    torch.testing.assert_close(fast, slow, rtol=1e-9, atol=1e-9)
