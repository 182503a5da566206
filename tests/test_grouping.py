import json
import time

import pytest
import torch

from deeprig_lite import characters, grouping, metrics, procedure, recipes, runs, training, transforms

from helpers import ROOT, SMALL


@pytest.fixture(scope="module")
def one_character():
    """One 64² Dataset A character (mono paint: its colours say nothing of its parts) in 24 samples of 4 poses, with the
    true transforms."""
    return characters.generate(24, characters.CharacterConfig(size=64, n=4, paint="mono"), seed=3, same_character=True)


def _colour_audit():
    import importlib.util

    spec = importlib.util.spec_from_file_location("colour_audit", ROOT / "benchmarks" / "colour_audit.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _stack(sample, k=slice(None)):
    return sample["bind"][:1], sample["targets"][k], transforms.invert(sample["target_transforms"][k])


def test_residuals_are_zero_where_nothing_moved_and_shaped_per_pose_and_channel():
    s = characters.generate(2, characters.CharacterConfig(size=16, n=3), seed=0)
    bind = s["bind"]
    tinv = transforms.identity(2, 3, 5)  # (B, n, m, 2, 3)
    e = grouping.residuals(bind, bind[:, None].expand(2, 3, *bind.shape[1:]), tinv)
    assert e.shape == (2, 3, 5, 16, 16) and float(e.abs().max()) < 1e-10
    moved = grouping.residuals(bind, s["targets"], tinv)  # the targets are posed: the identity no longer explains them
    assert float(moved.mean()) > 1e-3


def test_the_true_transforms_explain_each_pixel_best_with_its_own_part_even_in_one_colour(one_character):
    bind, targets, tinv = _stack(one_character)
    v = grouping.votes(bind, targets.flatten(0, 1), tinv.flatten(0, 1))  # (15, S, S)
    parts = one_character["parts"][0]
    fg = parts >= 0
    own = v.gather(0, parts.clamp_min(0)[None])[0]  # the vote share of each pixel's own part
    assert v.shape == (15, 64, 64) and float(v.min()) >= 0 and float(v.sum(0).min()) >= 1 - 1e-6  # ties count for each
    assert float(own[fg].mean()) > float(v[:, fg].mean()) + 0.2  # its own part's transform wins far more often than most
    lab = grouping.smooth(v[None]).argmax(1)[0]
    assert float((lab[fg] == parts[fg]).float().mean()) > 0.6  # a third of the pixels of one colour still tie (aperture)


def test_votes_name_what_they_need():
    bind = torch.zeros(2, 4, 8, 8)
    with pytest.raises(ValueError, match="one character"):
        grouping.votes(bind, torch.zeros(3, 4, 8, 8), transforms.identity(3, 2))
    with pytest.raises(ValueError, match="same P poses"):
        grouping.votes(bind[:1], torch.zeros(3, 4, 8, 8), transforms.identity(4, 2))


def test_relabel_gives_a_part_back_to_the_channel_whose_motion_it_follows(one_character):
    bind, targets, tinv = _stack(one_character)
    parts = one_character["parts"][:1]  # (1, S, S)
    wrong = parts.clone()
    wrong[parts == 4] = 3  # the left forearm given to the upper arm's channel, as a rig that merged them
    wrong = wrong.clamp_min(0)
    m = 15
    ideal = {k: v[:1] for k, v in one_character.items() if torch.is_tensor(v) and v.ndim > 1}
    score = lambda lab: metrics.evaluate_weights(procedure.one_hot(lab, m), {**one_character, **ideal}, poses=0)["part_miou"]
    # the true transforms, kept; a firmer prior than the event's, whose start (a trained rig's labels) is further from the truth
    labels, refit = grouping.relabel(bind, wrong, tinv, targets, iterations=1, steps=0, prior=0.2)
    assert torch.equal(refit, tinv)
    assert score(wrong) < score(labels)
    fg, part4 = parts[0] >= 0, parts[0] == 4
    assert float((labels[0][part4] == 4).float().mean()) > 0.4  # the forearm's far end: its elbow end ties (it moves least)
    assert float((labels[0][fg] == parts[0][fg]).float().mean()) > 0.95 > float((wrong[0][fg] == parts[0][fg]).float().mean())
    # motion_fit: the true labels' motion explains the poses better than the merged ones'
    assert grouping.motion_fit(bind, parts.clamp_min(0), tinv, targets, m, steps=0) < grouping.motion_fit(bind, wrong, tinv, targets, m, steps=0)


def test_fragments_cut_each_channel_into_compact_pieces_of_its_own_pixels(one_character):
    labels = one_character["parts"][0].clamp_min(0)  # (S, S)
    inside = grouping._inside(one_character["bind"][:1])[0]
    frag, parent = grouping.fragments(labels, inside, 15, cell=18.0, generator=torch.Generator().manual_seed(0))
    K = len(parent)
    assert torch.equal(frag >= 0, inside) and int(frag.max()) == K - 1
    size = torch.bincount(frag[inside], minlength=K)
    assert int(size.min()) > 0  # every fragment holds pixels, numbered without gaps
    assert all(bool((labels[frag == a] == parent[a]).all()) for a in range(K))  # each inside one channel
    for j in range(15):  # a channel's pixels in round(|j| / cell) pieces of about cell pixels
        assert int((parent == j).sum()) == max(1, round(int(((labels == j) & inside).sum()) / 18.0))
    assert 12 < float(size.float().mean()) < 24
    again, _ = grouping.fragments(labels, inside, 15, cell=18.0, generator=torch.Generator().manual_seed(0))
    assert torch.equal(again, frag)  # a seeded generator gives the same cut


def test_fragment_costs_are_zero_within_one_motion_and_larger_across_parts(one_character):
    bind, targets, tinv = _stack(one_character, slice(0, 8))
    labels = one_character["parts"][0].clamp_min(0)
    frag, parent = grouping.fragments(labels, grouping._inside(bind)[0], 15, generator=torch.Generator().manual_seed(0))
    cost, size = grouping.fragment_costs(bind, frag, tinv[:, :, parent], targets)  # each fragment moves as its true part
    touch = grouping.touching(frag, len(parent))
    same = parent[:, None] == parent[None, :]
    assert torch.allclose(cost, cost.T) and torch.equal(size, torch.bincount(frag[frag >= 0]).to(size.dtype))
    assert float(cost[same].abs().max()) < 1e-6  # one motion: no fragment fits worse under its neighbour's
    assert float(cost[touch & ~same].min()) > 0  # two parts' motions: every touching pair of fragments across them
    assert float(cost[touch & ~same].mean()) > 1e-3
    assert bool(touch.equal(touch.T)) and not bool(touch.diagonal().any())


def test_agglomerate_merges_the_cheapest_touching_clusters_first_and_never_across_a_gap():
    cost = torch.tensor([[0.0, 0.1, 5.0, 0.0], [0.1, 0.0, 1.0, 5.0], [5.0, 1.0, 0.0, 0.2], [0.0, 5.0, 0.2, 0.0]])
    adjacent = torch.tensor([[0, 1, 0, 0], [1, 0, 1, 0], [0, 1, 0, 1], [0, 0, 1, 0]], dtype=torch.bool)  # a chain 0-1-2-3
    size = torch.ones(4)
    assert grouping.agglomerate(cost, size, adjacent, 3).tolist() == [0, 0, 1, 2]
    assert grouping.agglomerate(cost, size, adjacent, 2).tolist() == [0, 0, 1, 1]  # 0 and 3 cost nothing but do not touch
    assert grouping.agglomerate(cost, size, adjacent, 1).tolist() == [0, 0, 0, 0]
    apart = torch.zeros(4, 4, dtype=torch.bool)
    assert grouping.agglomerate(cost, size, apart, 1).tolist() == [0, 1, 2, 3]  # nothing touches: nothing merges


def test_motion_clusters_give_the_parts_of_a_merged_channel_channels_of_their_own(one_character):
    bind, targets, tinv = _stack(one_character, slice(0, 16))
    parts = one_character["parts"][:1]  # (1, S, S)
    merged = torch.where(parts == 4, 3, parts).clamp_min(0)  # the left forearm given to the upper arm's channel; 4 dead
    start = tinv.clone()
    start[:, :, 4] = start[:, :, 3]  # and nothing tells the forearm's motion
    m, part3, part4 = 15, parts[0] == 3, parts[0] == 4
    labels, origin = grouping.motion_clusters(bind, merged, start, targets, m, generator=torch.Generator().manual_seed(0))
    forearm, upper = int(labels[0][part4].mode().values), int(labels[0][part3].mode().values)
    assert forearm != upper and origin[forearm] == origin[upper] == 3  # both start from the channel that held them
    assert float((labels[0][part4] == upper).float().mean()) < 0.2  # the forearm has left the upper arm's channel
    assert float((labels[0][part3] == upper).float().mean()) > 0.7  # (a fragment across the elbow moves as neither)
    iou = lambda lab, j, part: float(((lab == j) & part).sum() / ((lab == j) | part).sum())
    assert iou(labels[0], forearm, part4) > 0.4 > iou(merged[0], 4, part4) == 0
    assert torch.equal(labels[0][parts[0] < 0], merged[0][parts[0] < 0])  # the background keeps its labels
    assert sorted(set(labels[0][parts[0] >= 0].tolist())) == list(range(m))  # m channels, each with pixels
    # (exactly m clusters also merges parts that move alike, so from labels this near the truth part mIoU can fall:
    # the event keeps the regrouped labels only where they fit the motion better, next test)


def test_the_motion_event_s_last_stage_keeps_the_regrouped_labels_only_where_they_fit_better(one_character, monkeypatch):
    from deeprig_lite.model import RigModel

    for name, value in (("SAMPLES", 4), ("CHECK_SAMPLES", 4), ("CLUSTER_SAMPLES", 4), ("TEACH_STEPS", 3), ("B_STEPS", 0)):
        monkeypatch.setattr(grouping, name, value)  # cheap, and Network B not refitted afterwards
    monkeypatch.setattr(grouping, "motion_splits", lambda bind, labels, tinv, targets, m, *a, **k: (labels, tinv, torch.arange(m)))
    proposal = one_character["parts"][:1].clamp_min(0)
    origin = torch.arange(15)
    origin[4] = 3  # channel 4 starts from channel 3's motion
    monkeypatch.setattr(grouping, "motion_clusters", lambda *a, **k: (proposal, origin))
    stack = torch.cat([one_character["bind"][:, None], one_character["targets"]], 1)[:8]  # (8, n+1, C, S, S)
    for better in (True, False):
        fits = lambda bind, labels, *a, **k: 1.0 - 0.5 * (torch.equal(labels, proposal) == better)  # the judge's verdict
        monkeypatch.setattr(grouping, "motion_fit", fits)
        torch.manual_seed(0)
        rig = RigModel(recipes.TrainConfig(size=64, n=4, m=15, a_segments=2.0, a_band=2).resolved())
        with torch.no_grad():
            b_before, a_before = rig.net_b(stack), {k: v.clone() for k, v in rig.net_a.state_dict().items()}
        out = grouping.after_training(rig, lambda k: stack[4 * k:4 * k + 4], 0, iterations=1, clusters=True)
        assert out["motion_kept"] is False and out["motion_clusters_kept"] is better
        assert out["motion_clusters_fit"] < out["motion_clusters_fit_before"] if better else True
        with torch.no_grad():
            b_after = rig.net_b(stack)
        if better:  # taught, the colour steps off, Network B moving channel 4 as channel 3 did
            assert "motion_clusters_taught" in out and rig.band == 0 and rig.net_a.config.segments == 0.0
            torch.testing.assert_close(b_after[:, :, 4], b_before[:, :, 3])
            torch.testing.assert_close(b_after[:, :, :4], b_before[:, :, :4])
        else:  # the rig as it was
            assert "motion_clusters_taught" not in out and rig.band == 2
            torch.testing.assert_close(b_after, b_before, rtol=0, atol=0)
            torch.testing.assert_close(rig.net_a.state_dict(), a_before, rtol=0, atol=0)
        assert out["motion_clusters_rounds"] == grouping.CLUSTER_ROUNDS > 1  # no time limit: every round
    out = grouping.after_training(rig, lambda k: stack[4 * k:4 * k + 4], 0, iterations=1, clusters=True, time_left=lambda: 0.0)
    assert out["motion_clusters_rounds"] == 1  # out of time: the first round only
    off = grouping.after_training(rig, lambda k: stack[4 * k:4 * k + 4], 0, iterations=1)
    assert not any(k.startswith("motion_clusters") for k in off)  # clusters off: no last stage
    alone = grouping.after_training(rig, lambda k: stack[4 * k:4 * k + 4], 0, iterations=0, splits=0, clusters=True)
    assert "motion_fit_relabelled" not in alone and alone["motion_kept"] is False  # no EM, no splits: the last stage alone,
    assert alone["motion_clusters_fit_before"] == alone["motion_fit_before"] and "motion_clusters_kept" in alone  # on the rig's fit


def test_motion_fit_is_the_residual_of_each_character_pixel_under_its_own_channel(one_character):
    bind, targets, tinv = _stack(one_character, slice(0, 6))
    labels = one_character["parts"][:1].clamp_min(0)  # (1, S, S)
    inside = grouping._inside(bind)[0]
    r = grouping.residuals(bind, targets, tinv)  # (N, n, m, S, S)
    own = r.gather(2, labels[None, None].expand(6, 4, 1, -1, -1))[:, :, 0]  # (N, n, S, S)
    got = grouping.motion_fit(bind, labels, tinv, targets, 15, steps=0)
    assert got == pytest.approx(float(own[:, :, inside].mean()), rel=1e-5)
    assert got < float(r[:, :, :, inside].mean()) / 2  # its own part's transform, not any channel's
    background = labels.clone()
    background[0][~inside] = 7  # the labels outside the character count for nothing
    assert grouping.motion_fit(bind, background, tinv, targets, 15, steps=0) == got


def test_motion_splits_give_a_dead_channel_the_part_a_merged_channel_holds_without_its_motion(one_character):
    bind, targets, tinv = _stack(one_character, slice(0, 12))
    parts = one_character["parts"][:1]  # (1, S, S)
    merged = parts.clone()
    merged[parts == 4] = 3  # the left forearm given to the upper arm's channel; channel 4 wins nothing (dead)
    merged = merged.clamp_min(0)
    start = tinv.clone()
    start[:, :, 4] = start[:, :, 3]  # and its transforms are the upper arm's: nothing tells the forearm's motion yet
    m, part4 = 15, parts[0] == 4
    labels, refit, origin = grouping.motion_splits(bind, merged, start, targets, m, rounds=1)
    assert origin.tolist() == [3 if j == 4 else j for j in range(m)]  # channel 4 split off channel 3, no other split
    assert float((labels[0][part4] == 4).float().mean()) > 0.5
    ideal = {k: v[:1] for k, v in one_character.items() if torch.is_tensor(v) and v.ndim > 1}
    score = lambda lab: metrics.evaluate_weights(procedure.one_hot(lab, m), {**one_character, **ideal}, poses=0)["part_miou"]
    alone, _ = grouping.relabel(bind, merged, start, targets, grouping.SPLIT_ITERATIONS)  # the same EM without the split
    assert float((labels[0][part4] == 4).float().mean()) > float((alone[0][part4] == 4).float().mean()) + 0.2
    assert score(labels) > score(alone)  # (one colour: the EM also moves tied pixels elsewhere, with or without the split)
    # its transforms were refitted to the forearm: they fit it better than the upper arm's it started from
    err = grouping.residuals(bind, targets, refit)  # (N, n, m, S, S)
    assert float(err[:, :, 4][..., part4].mean()) < float(err[:, :, 3][..., part4].mean())


def test_motion_splits_leave_a_rig_without_dead_channels_as_it_is(one_character):
    bind, targets, tinv = _stack(one_character, slice(0, 4))
    labels = one_character["parts"][:1].clamp_min(0)
    got, refit, origin = grouping.motion_splits(bind, labels, tinv, targets, 15)
    assert torch.equal(got, labels) and torch.equal(refit, tinv) and torch.equal(origin, torch.arange(15))


def test_motion_splits_start_no_round_they_cannot_end_in_time(one_character):
    bind, targets, tinv = _stack(one_character, slice(0, 12))
    parts = one_character["parts"][:1]
    merged = torch.where(parts == 4, 3, parts).clamp_min(0)  # channel 4 dead: a split would give it the forearm
    start = tinv.clone()
    start[:, :, 4] = start[:, :, 3]
    said = []
    got, refit, origin = grouping.motion_splits(bind, merged, start, targets, 15, rounds=1, until=time.perf_counter() - 1, say=said.append)
    assert torch.equal(got, merged) and torch.equal(refit, start) and torch.equal(origin, torch.arange(15))
    assert said == ["  motion splits: out of time after 0 of 1 rounds"]
    _, _, origin = grouping.motion_splits(bind, merged, start, targets, 15, rounds=1, until=time.perf_counter() + 600)
    assert int(origin[4]) == 3  # with the time, the same call splits


def test_the_motion_event_leaves_the_time_it_is_given(one_character, monkeypatch):
    from deeprig_lite.model import RigModel

    for name, value in (("SAMPLES", 4), ("CHECK_SAMPLES", 4), ("TEACH_STEPS", 2), ("B_STEPS", 0), ("CHECK_STEPS", 0)):
        monkeypatch.setattr(grouping, name, value)
    stack = torch.cat([one_character["bind"][:, None], one_character["targets"]], 1)[:8]  # (8, n+1, C, S, S)
    calls = []
    monkeypatch.setattr(grouping, "motion_splits", lambda *a, until=None, **k: calls.append(until) or (a[1], a[2], torch.arange(a[4])))
    torch.manual_seed(0)
    rig = RigModel(recipes.TrainConfig(size=64, n=4, m=15, a_segments=0.0, a_band=0).resolved())
    end = time.perf_counter() + 100.0
    out = grouping.after_training(rig, lambda k: stack[4 * k:4 * k + 4], 0, iterations=1, time_left=lambda: end - time.perf_counter())
    assert len(calls) == 1 and calls[0] < end - grouping.CLOSING_SECONDS  # the splits end early enough for what follows
    assert 0 < out["motion_time_left"] < 100.0 and "motion_fit_split" not in out  # no split made: nothing judged
    assert out["motion_kept"] is False
    out = grouping.after_training(rig, lambda k: stack[4 * k:4 * k + 4], 0, iterations=1)
    assert calls[-1] is None and "motion_time_left" not in out


def test_the_motion_event_s_splits_give_network_b_each_split_channel_s_source_motion(one_character, monkeypatch):
    from deeprig_lite.model import RigModel

    for name, value in (("MARGIN", -10.0), ("SAMPLES", 4), ("CHECK_SAMPLES", 4), ("TEACH_STEPS", 5), ("GAIN_SAMPLES", 2),
                        ("GAIN_STEPS", 2), ("B_STEPS", 0)):
        monkeypatch.setattr(grouping, name, value)  # always kept, cheap, and Network B not refitted afterwards
    torch.manual_seed(0)
    rig = RigModel(recipes.TrainConfig(size=64, n=4, m=15, a_segments=0.0, a_band=0).resolved())
    stack = torch.cat([one_character["bind"][:, None], one_character["targets"]], 1)[:8]  # (8, n+1, C, S, S)
    with torch.no_grad():
        before = rig.net_b(stack)  # (8, n, m, 2, 3)
        dead = int((procedure.labels(rig.net_a(stack[:1, 0])) == torch.arange(15)[:, None, None]).sum((1, 2)).eq(0).sum())
    out = grouping.after_training(rig, lambda k: stack[4 * k:4 * k + 4], 0, iterations=1, splits=1)
    assert dead > 0 and out["motion_kept"] and "motion_fit_split" in out
    pairs = out["motion_splits"]
    assert pairs and all(0 <= j < 15 and 0 <= s < 15 and j != s for j, s in pairs)
    with torch.no_grad():
        after = rig.net_b(stack)
    for j, s in pairs:  # a split channel moves as its source did, which moves as before
        torch.testing.assert_close(after[:, :, j], before[:, :, s])
        torch.testing.assert_close(after[:, :, s], before[:, :, s])
    others = [k for k in range(15) if k not in {j for j, _ in pairs}]
    torch.testing.assert_close(after[:, :, others], before[:, :, others])


def test_the_motion_event_keeps_the_relabelled_labels_alone_only_without_splits(one_character, monkeypatch):
    from deeprig_lite.model import RigModel

    for name, value in (("MARGIN", -10.0), ("SAMPLES", 4), ("CHECK_SAMPLES", 4), ("TEACH_STEPS", 2), ("B_STEPS", 0), ("CHECK_STEPS", 0)):
        monkeypatch.setattr(grouping, name, value)  # any labelling fits "better"; cheap
    monkeypatch.setattr(grouping, "motion_splits", lambda bind, labels, tinv, targets, m, *a, **k: (labels, tinv, torch.arange(m)))
    stack = torch.cat([one_character["bind"][:, None], one_character["targets"]], 1)[:8]  # (8, n+1, C, S, S)
    for splits, kept in ((1, False), (0, True)):  # no split found: the relabelling alone is kept only where splits are off
        torch.manual_seed(0)
        rig = RigModel(recipes.TrainConfig(size=64, n=4, m=15, a_segments=0.0, a_band=0).resolved())
        out = grouping.after_training(rig, lambda k: stack[4 * k:4 * k + 4], 0, iterations=1, splits=splits)
        assert out["motion_kept"] is kept and out["motion_changed"] > 0 and out["motion_splits"] == []
        assert ("motion_taught" in out) is kept


def test_refit_network_b_fits_the_rig_s_weights_and_leaves_network_a_as_it_is():
    from deeprig_lite.model import RigModel

    torch.manual_seed(0)
    s = characters.generate(16, characters.CharacterConfig(size=32, n=2), seed=5, same_character=True)
    stack = torch.cat([s["bind"][:, None], s["targets"]], 1)  # (16, n+1, C, S, S)
    rig = RigModel(recipes.TrainConfig(size=32, n=2, m=4, a_segments=0.0, a_band=0).resolved()).eval()
    a_before = {k: v.clone() for k, v in rig.net_a.state_dict().items()}
    loss = lambda: float(procedure.l2(rig.procedure(stack).output, stack[:, 1:]))
    with torch.no_grad():
        start = loss()
    grouping.refit_network_b(rig, lambda k: stack[4 * (k % 4):4 * (k % 4) + 4], 0, steps=40, lr=3e-3)
    with torch.no_grad():
        assert loss() < 0.8 * start
    torch.testing.assert_close(rig.net_a.state_dict(), a_before, rtol=0, atol=0)


def test_teach_makes_network_a_give_the_labels_pixel_by_pixel(one_character):
    from deeprig_lite.networks import NetworkA

    torch.manual_seed(0)
    net = NetworkA(m=15, segments=0.0)
    bind, labels = one_character["bind"][:1], one_character["parts"][:1].clamp_min(0)
    agreement = grouping.teach(net, bind, labels, steps=150, lr=3e-3)
    fg = bind[0, 3] > 0.5
    got = net(bind).argmax(1)[0]
    assert agreement == pytest.approx(float((got[fg] == labels[0][fg]).float().mean()))
    assert agreement > 0.9


def test_the_motion_event_needs_one_character_s_file():
    with pytest.raises(ValueError, match="needs a dataset file"):
        recipes.TrainConfig(events=dict(motion=2)).resolved()
    with pytest.raises(ValueError, match="events.motion"):
        recipes.TrainConfig(data="x.npz", events=dict(motion=-1)).resolved()
    assert recipes.TrainConfig(data="x.npz").resolved().events.motion == grouping.ITERATIONS  # the parts recipe, on a file
    assert recipes.TrainConfig().resolved().events.motion == 0 and recipes.TrainConfig(recipe="thesis", data="x").resolved().events.motion == 0


@pytest.mark.parametrize("margin", [-10.0, 10.0])  # always kept / never kept
def test_a_per_character_run_keeps_the_relabelled_rig_with_its_settings_where_it_fits_better(tmp_path, monkeypatch, margin):
    monkeypatch.setattr(grouping, "MARGIN", margin)
    monkeypatch.setattr(grouping, "SAMPLES", 4)
    monkeypatch.setattr(grouping, "CHECK_SAMPLES", 2)
    monkeypatch.setattr(grouping, "TEACH_STEPS", 20)
    data = tmp_path / "one.npz"
    characters.make_dataset_a(data, 10, characters.CharacterConfig(size=16, n=2), quiet=True, same_character=True)
    base = {k: v for k, v in SMALL.items() if k not in ("size", "n")}
    cfg = recipes.TrainConfig(data=str(data), epochs=2, test_fraction=0.2,
                              **{**base, "a_segments": 5.0, "a_band": 2, "events": dict(splits=0, recuts=0, motion=1, clusters=0)})
    res = training.train(cfg, tmp_path / "run", quiet=True)
    last = json.loads((tmp_path / "run" / "history.jsonl").read_text().splitlines()[-1])
    assert last["motion_kept"] is (margin < 0) and "motion_fit_after" in last and "motion_clusters_kept" not in last
    assert "motion_fit_split" in last and isinstance(last["motion_splits"], list)  # the splits were tried in the run
    ck = torch.load(tmp_path / "run" / "checkpoints" / "last.pt", weights_only=False)
    rig, c = runs.load_run(tmp_path / "run")
    assert c.a_segments == 5.0 and c.a_band == 2  # the run's own config ...
    test_bind = training.Batches(c).test["bind"]
    if margin < 0:  # ... the kept rig made without superpixels and the band, and it gives what the run's rig gave
        assert ck["kept"]["from"] == "motion relabelling" and ck["kept"]["settings"] == grouping.KEPT_SETTINGS
        assert rig.net_a.config.segments == 0 and rig.band == 0 and "motion_taught" in last and "motion_b_loss" in last
        audit = _colour_audit().variants(tmp_path / "run")[0]  # the audit compares it with the rig trained
        assert audit["no motion"].net_a.config.segments == 5.0 and audit["no motion"].band == 2
        torch.testing.assert_close(audit["no motion"].state_dict(), {k: v for k, v in ck["model"].items()})
    else:
        assert ck["kept"]["from"] == "last step" and "settings" not in ck["kept"]
        assert rig.net_a.config.segments == 5.0 and rig.band == 2
    torch.testing.assert_close(metrics.learned_weights(rig, test_bind), metrics.learned_weights(res["rig"].eval(), test_bind))


@pytest.mark.parametrize("better, motion", [(True, 1), (False, 1), (True, 0)])
def test_a_per_character_run_keeps_the_regrouped_rig_with_its_settings_where_the_judge_says(tmp_path, monkeypatch, better, motion):
    for name, value in (("MARGIN", 10.0), ("SAMPLES", 4), ("CHECK_SAMPLES", 2), ("CLUSTER_SAMPLES", 4), ("TEACH_STEPS", 5)):
        monkeypatch.setattr(grouping, name, value)  # the first stages never kept
    proposal = {}

    def clusters(bind, labels, tinv, targets, m, **k):  # any other labelling, remembered
        proposal["labels"] = (labels + 1) % m
        return proposal["labels"], torch.arange(m).roll(1)

    judge = grouping.motion_fit
    monkeypatch.setattr(grouping, "motion_clusters", clusters)
    verdict = 0.5 if better else 2.0  # the regrouped labels' fit against the rig's own
    monkeypatch.setattr(grouping, "motion_fit", lambda bind, labels, *a, **k:
                        judge(bind, labels, *a, **k) * (verdict if labels is proposal.get("labels") else 1.0))
    data = tmp_path / "one.npz"
    characters.make_dataset_a(data, 10, characters.CharacterConfig(size=16, n=2), quiet=True, same_character=True)
    base = {k: v for k, v in SMALL.items() if k not in ("size", "n")}
    cfg = recipes.TrainConfig(data=str(data), epochs=2, test_fraction=0.2,
                              **{**base, "a_segments": 5.0, "a_band": 2, "events": dict(splits=0, recuts=0, motion=motion)})
    assert cfg.resolved().events.clusters == 1  # the recipe's on a file
    res = training.train(cfg, tmp_path / "run", quiet=True)
    last = json.loads((tmp_path / "run" / "history.jsonl").read_text().splitlines()[-1])
    assert last["motion_kept"] is False and last["motion_clusters_kept"] is better
    assert ("motion_fit_relabelled" in last) is bool(motion)  # motion 0: the last stage alone
    assert last["motion_clusters_rounds"] == grouping.CLUSTER_ROUNDS
    ck = torch.load(tmp_path / "run" / "checkpoints" / "last.pt", weights_only=False)
    rig, _ = runs.load_run(tmp_path / "run")
    if better:
        assert ck["kept"]["from"] == "motion relabelling" and ck["kept"]["settings"] == grouping.KEPT_SETTINGS
        assert rig.net_a.config.segments == 0 and rig.band == 0 and "motion_clusters_taught" in last
    else:
        assert ck["kept"]["from"] == "last step" and rig.net_a.config.segments == 5.0 and rig.band == 2
    test_bind = training.Batches(cfg.resolved()).test["bind"]
    torch.testing.assert_close(metrics.learned_weights(rig, test_bind), metrics.learned_weights(res["rig"].eval(), test_bind))


def test_a_file_of_many_characters_skips_the_motion_event(tmp_path):
    data = tmp_path / "many.npz"
    characters.make_dataset_a(data, 10, characters.CharacterConfig(size=16, n=2), quiet=True)  # ten characters
    base = {k: v for k, v in SMALL.items() if k not in ("size", "n")}
    cfg = recipes.TrainConfig(data=str(data), epochs=1, test_fraction=0.2, **{**base, "events": dict(splits=0, recuts=0, motion=1)})
    training.train(cfg, tmp_path / "run", quiet=True)
    records = [json.loads(line) for line in (tmp_path / "run" / "history.jsonl").read_text().splitlines()]
    assert records and not any("motion_kept" in r for r in records)
    assert torch.load(tmp_path / "run" / "checkpoints" / "last.pt", weights_only=False)["kept"]["from"] == "last step"


def _one_character_run(tmp_path):
    """A one-epoch run at 16² on a file of one character's poses, its motion event on, in `tmp_path / "run"`."""
    data = tmp_path / "one.npz"
    characters.make_dataset_a(data, 10, characters.CharacterConfig(size=16, n=2), quiet=True, same_character=True)
    base = {k: v for k, v in SMALL.items() if k not in ("size", "n")}
    training.train(recipes.TrainConfig(data=str(data), epochs=1, test_fraction=0.2, **{**base, "events": dict(splits=0, recuts=0, motion=1)}),
                   tmp_path / "run", quiet=True)


def test_motion_event_benchmark_pairs_the_event_s_variants_on_one_run_s_trained_rig(tmp_path, monkeypatch, capsys):
    import importlib.util

    for name, value in (("SAMPLES", 4), ("CHECK_SAMPLES", 2), ("TEACH_STEPS", 5), ("B_STEPS", 3), ("GAIN_SAMPLES", 2),
                        ("CLUSTER_SAMPLES", 4), ("CLUSTER_STEPS", 2)):
        monkeypatch.setattr(grouping, name, value)
    _one_character_run(tmp_path)
    spec = importlib.util.spec_from_file_location("motion_event", ROOT / "benchmarks" / "motion_event.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    monkeypatch.setitem(module.VARIANTS, "splits", dict(splits=1, b_steps=3))
    monkeypatch.setitem(module.VARIANTS, "clusters", dict(splits=1, b_steps=3, clusters=True))
    module.main([str(tmp_path / "run"), "--figure", str(tmp_path / "w.png"), "--out", str(tmp_path / "rows.jsonl"),
                 "--variants", "before", "splits", "clusters"])
    row = json.loads(capsys.readouterr().out.splitlines()[0])
    assert row == json.loads((tmp_path / "rows.jsonl").read_text())
    for k in ("trained", "before", "splits", "clusters"):
        assert row[k]["mse"] > 0 and 0 <= row[k]["part_miou"] <= 1 and "rig_psnr_gap" in row[k]
    assert row["before"]["splits"] == [] and isinstance(row["splits"]["kept"], bool)
    assert isinstance(row["clusters"]["clusters_kept"], bool) and "clusters_kept" not in row["splits"] and "clusters alone" not in row
    assert grouping.B_STEPS == 3  # the variants leave the module's setting as they found it
    assert (tmp_path / "w.png").stat().st_size > 1000
    with pytest.raises(SystemExit, match="one character's file"):
        stream = tmp_path / "stream"
        training.train(recipes.TrainConfig(max_steps=2, **SMALL), stream, quiet=True)
        module.main([str(stream)])


def test_motion_clusters_benchmark_scores_the_rig_and_each_round(tmp_path, monkeypatch, capsys):
    import importlib.util

    for name, value in (("SAMPLES", 4), ("CHECK_SAMPLES", 2), ("CLUSTER_SAMPLES", 4), ("CLUSTER_STEPS", 2), ("CHECK_STEPS", 2)):
        monkeypatch.setattr(grouping, name, value)
    _one_character_run(tmp_path)
    spec = importlib.util.spec_from_file_location("motion_clusters", ROOT / "benchmarks" / "motion_clusters.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.main([str(tmp_path / "run"), "--rounds", "2", "--out", str(tmp_path / "rows.jsonl")])
    row = json.loads(capsys.readouterr().out.splitlines()[0])
    assert row == json.loads((tmp_path / "rows.jsonl").read_text())
    assert list(row)[-3:] == ["rig", "round 1", "round 2"]
    for k in ("rig", "round 1", "round 2"):
        assert 0 <= row[k]["part_miou"] <= 1 and row[k]["fit"] > 0


def test_motion_judge_benchmark_scores_each_labelling_and_the_true_parts_by_both_fits(tmp_path, monkeypatch, capsys):
    import importlib.util

    for name, value in (("SAMPLES", 4), ("CHECK_SAMPLES", 2), ("GAIN_SAMPLES", 2)):
        monkeypatch.setattr(grouping, name, value)
    _one_character_run(tmp_path)
    spec = importlib.util.spec_from_file_location("motion_judge", ROOT / "benchmarks" / "motion_judge.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.main([str(tmp_path / "run"), "--steps", "0", "2", "--out", str(tmp_path / "rows.jsonl")])
    row = json.loads(capsys.readouterr().out.splitlines()[0])
    assert row == json.loads((tmp_path / "rows.jsonl").read_text())
    truth, rig = row["true parts"], row["rig"]
    assert truth["part_miou"] == 1.0 and set(truth) == {"part_miou", "render_0", "bind_0", "render_2", "bind_2"}
    assert truth["bind_0"] < rig["bind_0"] and truth["render_0"] < rig["render_0"]  # an untrained rig's labels against the truth
    assert all(row[k]["bind_2"] > 0 for k in ("rig", "relabelled", "split"))
