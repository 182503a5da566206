import json
import time

import pytest
import torch

from deeprig_lite import characters, grouping, metrics, procedure, recipes, runs, training, transforms

from helpers import SMALL, benchmark


@pytest.fixture(scope="module")
def one_character():
    """One 64² Dataset A character (mono paint: its colours say nothing of its parts) in 24 samples of 4 poses, with the
    true transforms."""
    return characters.generate(24, characters.CharacterConfig(size=64, n=4, paint="mono"), seed=3, same_character=True)


def _colour_audit():
    return benchmark("colour_audit")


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


def test_the_motion_event_keeps_the_regrouped_labels_only_where_they_fit_better(one_character, monkeypatch):
    from deeprig_lite.model import RigModel

    for name, value in (("SAMPLES", 4), ("CHECK_SAMPLES", 4), ("TEACH_STEPS", 3), ("B_STEPS", 0)):
        monkeypatch.setattr(grouping, name, value)  # cheap, and Network B not refitted afterwards
    proposal = one_character["parts"][:1].clamp_min(0)
    origin = torch.arange(15)
    origin[4] = 3  # channel 4 starts from channel 3's motion
    rounds = []
    monkeypatch.setattr(grouping, "motion_clusters", lambda *a, **k: rounds.append(a[1]) or (proposal, origin))
    stack = torch.cat([one_character["bind"][:, None], one_character["targets"]], 1)[:8]  # (8, n+1, C, S, S)
    for better in (True, False):
        fits = lambda bind, labels, *a, **k: 1.0 - 0.5 * (torch.equal(labels, proposal) == better)  # the judge's verdict
        monkeypatch.setattr(grouping, "motion_fit", fits)
        torch.manual_seed(0)
        rig = RigModel(recipes.TrainConfig(size=64, n=4, m=15, a_segments=2.0, a_band=2).resolved())
        with torch.no_grad():
            b_before, a_before = rig.net_b(stack), {k: v.clone() for k, v in rig.net_a.state_dict().items()}
            own = procedure.labels(grouping.rig_weights(rig.eval(), stack[:1, 0]))  # the labels the event reads
        rounds.clear()
        out = grouping.after_training(rig, lambda k: stack[4 * k:4 * k + 4], 0)
        assert out["motion_kept"] is better and (out["motion_fit"] < out["motion_fit_before"]) is better
        assert out["motion_rounds"] == len(rounds) == grouping.ROUNDS > 1  # no time limit: every round, ...
        assert torch.equal(rounds[0], own) and all(r is proposal for r in rounds[1:])  # ... each from the last one's labels
        with torch.no_grad():
            b_after = rig.net_b(stack)
        if better:  # taught, the colour steps off, Network B moving channel 4 as channel 3 did
            assert "motion_taught" in out and rig.band == 0 and rig.net_a.config.segments == 0.0
            torch.testing.assert_close(b_after[:, :, 4], b_before[:, :, 3])
            torch.testing.assert_close(b_after[:, :, :4], b_before[:, :, :4])
        else:  # the rig as it was
            assert "motion_taught" not in out and rig.band == 2
            torch.testing.assert_close(b_after, b_before, rtol=0, atol=0)
            torch.testing.assert_close(rig.net_a.state_dict(), a_before, rtol=0, atol=0)
    with pytest.raises(ValueError, match="one character"):
        two = stack.clone()
        two[1, 0] = two[1, 0].flip(-1)  # another bind image
        grouping.after_training(rig, lambda k: two[4 * k:4 * k + 4], 0)


def test_the_motion_event_starts_no_round_it_cannot_end_in_time(one_character, monkeypatch):
    from deeprig_lite.model import RigModel

    for name, value in (("SAMPLES", 4), ("CHECK_SAMPLES", 4), ("TEACH_STEPS", 2), ("B_STEPS", 0), ("CHECK_STEPS", 0)):
        monkeypatch.setattr(grouping, name, value)
    stack = torch.cat([one_character["bind"][:, None], one_character["targets"]], 1)[:8]  # (8, n+1, C, S, S)
    monkeypatch.setattr(grouping, "motion_clusters", lambda bind, labels, tinv, targets, m, **k: (labels, torch.arange(m)))
    torch.manual_seed(0)
    rig = RigModel(recipes.TrainConfig(size=64, n=4, m=15, a_segments=0.0, a_band=0).resolved())
    out = grouping.after_training(rig, lambda k: stack[4 * k:4 * k + 4], 0, time_left=lambda: 0.0)
    assert out["motion_rounds"] == 1 and out["motion_time_left"] == 0.0  # out of time: the first round only
    end = time.perf_counter() + 100.0
    out = grouping.after_training(rig, lambda k: stack[4 * k:4 * k + 4], 0, time_left=lambda: end - time.perf_counter())
    assert out["motion_rounds"] == grouping.ROUNDS and 0 < out["motion_time_left"] < 100.0
    assert out["motion_kept"] is False and out["motion_changed"] == 0.0  # the same labels: nothing to keep
    assert "motion_time_left" not in grouping.after_training(rig, lambda k: stack[4 * k:4 * k + 4], 0, rounds=1)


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
    batches = lambda k: stack[4 * (k % 4):4 * (k % 4) + 4]
    _, done = grouping.refit_network_b(rig, batches, 0, steps=40, lr=3e-3)
    with torch.no_grad():
        assert done == 40 and loss() < 0.8 * start
    torch.testing.assert_close(rig.net_a.state_dict(), a_before, rtol=0, atol=0)
    # with a time limit no step starts once it has run out: none where none is left, five where it runs out after five
    b_before = {k: v.clone() for k, v in rig.net_b.state_dict().items()}
    assert grouping.refit_network_b(rig, batches, 0, steps=40, time_left=lambda: 0.0)[1] == 0
    torch.testing.assert_close(rig.net_b.state_dict(), b_before, rtol=0, atol=0)
    clock = iter(range(5, -100, -1))
    assert grouping.refit_network_b(rig, batches, 0, steps=40, time_left=lambda: next(clock))[1] == 5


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
        recipes.TrainConfig(events=dict(motion=1)).resolved()
    with pytest.raises(ValueError, match=r"events.motion \(the motion event\) must be 0 or 1"):
        recipes.TrainConfig(data="x.npz", events=dict(motion=4)).resolved()
    assert recipes.TrainConfig(data="x.npz").resolved().events.motion == 1  # the parts recipe, on a file
    assert recipes.TrainConfig().resolved().events.motion == 0 and recipes.TrainConfig(recipe="thesis", data="x").resolved().events.motion == 0


@pytest.mark.parametrize("better", [True, False])
def test_a_per_character_run_keeps_the_regrouped_rig_with_its_settings_where_the_judge_says(tmp_path, monkeypatch, better):
    for name, value in (("SAMPLES", 4), ("CHECK_SAMPLES", 2), ("TEACH_STEPS", 5)):
        monkeypatch.setattr(grouping, name, value)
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
                              **{**base, "a_segments": 5.0, "a_band": 2, "events": dict(splits=0, recuts=0)})
    assert cfg.resolved().events.motion == 1  # the recipe's on a file
    res = training.train(cfg, tmp_path / "run", quiet=True)
    last = json.loads((tmp_path / "run" / "history.jsonl").read_text().splitlines()[-1])
    assert last["motion_kept"] is better and last["motion_rounds"] == grouping.ROUNDS
    ck = torch.load(tmp_path / "run" / "checkpoints" / "last.pt", weights_only=False)
    rig, c = runs.load_run(tmp_path / "run")
    assert c.a_segments == 5.0 and c.a_band == 2  # the run's own config ...
    if better:  # ... the kept rig made without superpixels and the band, and it gives what the run's rig gave
        assert ck["kept"]["from"] == "motion relabelling" and ck["kept"]["settings"] == grouping.KEPT_SETTINGS
        assert rig.net_a.config.segments == 0 and rig.band == 0 and "motion_taught" in last and "motion_b_loss" in last
        audit = _colour_audit().variants(tmp_path / "run")[0]  # the audit compares it with the rig trained
        assert audit["no motion"].net_a.config.segments == 5.0 and audit["no motion"].band == 2
        torch.testing.assert_close(audit["no motion"].state_dict(), {k: v for k, v in ck["model"].items()})
    else:
        assert ck["kept"]["from"] == "last step" and "settings" not in ck["kept"]
        assert rig.net_a.config.segments == 5.0 and rig.band == 2
    test_bind = training.Batches(cfg.resolved()).test["bind"]
    torch.testing.assert_close(metrics.learned_weights(rig, test_bind), metrics.learned_weights(res["rig"].eval(), test_bind))


def test_a_file_of_many_characters_skips_the_motion_event_and_the_colour_events(tmp_path):
    data = tmp_path / "many.npz"
    characters.make_dataset_a(data, 10, characters.CharacterConfig(size=16, n=2), quiet=True)  # ten characters
    base = {k: v for k, v in SMALL.items() if k not in ("size", "n")}
    cfg = recipes.TrainConfig(data=str(data), epochs=1, test_fraction=0.2, **{**base, "events": {}})
    assert cfg.resolved().events.motion == 1 and cfg.resolved().events.splits > 0  # the recipe's on a file: both on
    training.train(cfg, tmp_path / "run", quiet=True)
    records = [json.loads(line) for line in (tmp_path / "run" / "history.jsonl").read_text().splitlines()]
    assert records and not any("motion_kept" in r or "final_splits" in r for r in records)  # no motion to judge them by
    assert torch.load(tmp_path / "run" / "checkpoints" / "last.pt", weights_only=False)["kept"]["from"] == "last step"


def _one_character_run(tmp_path):
    """A one-epoch run at 16² on a file of one character's poses, its motion event on, in `tmp_path / "run"`."""
    data = tmp_path / "one.npz"
    characters.make_dataset_a(data, 10, characters.CharacterConfig(size=16, n=2), quiet=True, same_character=True)
    base = {k: v for k, v in SMALL.items() if k not in ("size", "n")}
    training.train(recipes.TrainConfig(data=str(data), epochs=1, test_fraction=0.2, **{**base, "events": dict(splits=0, recuts=0, motion=1)}),
                   tmp_path / "run", quiet=True)


def test_motion_event_benchmark_scores_the_rig_before_and_after_the_event(tmp_path, monkeypatch, capsys):
    for name, value in (("SAMPLES", 4), ("CHECK_SAMPLES", 2), ("TEACH_STEPS", 5), ("B_STEPS", 3), ("STEPS", 2)):
        monkeypatch.setattr(grouping, name, value)
    _one_character_run(tmp_path)
    module = benchmark("motion_event")
    module.main([str(tmp_path / "run"), "--figure", str(tmp_path / "w.png"), "--out", str(tmp_path / "rows.jsonl"), "--first", "0", "3"])
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()[:2]]
    assert rows == [json.loads(line) for line in (tmp_path / "rows.jsonl").read_text().splitlines()]
    assert [r["first"] for r in rows] == [0, 3] and rows[0]["trained"] == rows[1]["trained"]  # two draws of one rig
    for row in rows:
        for k in ("trained", "event"):
            assert row[k]["mse"] > 0 and 0 <= row[k]["part_miou"] <= 1 and "rig_psnr_gap" in row[k]
        assert isinstance(row["event"]["kept"], bool) and row["event"]["rounds"] == grouping.ROUNDS
        if not row["event"]["kept"]:  # nothing kept: the rig as it was
            assert {k: row["event"][k] for k in row["trained"]} == row["trained"]
    assert (tmp_path / "w.png").stat().st_size > 1000
    with pytest.raises(SystemExit, match="one character's file"):
        stream = tmp_path / "stream"
        training.train(recipes.TrainConfig(max_steps=2, **SMALL), stream, quiet=True)
        module.main([str(stream)])


def test_motion_judge_benchmark_scores_the_rig_each_round_and_the_true_parts_by_both_fits(tmp_path, monkeypatch, capsys):
    for name, value in (("SAMPLES", 4), ("CHECK_SAMPLES", 2), ("STEPS", 2)):
        monkeypatch.setattr(grouping, name, value)
    _one_character_run(tmp_path)
    module = benchmark("motion_judge")
    module.main([str(tmp_path / "run"), "--rounds", "2", "--steps", "0", "2", "--out", str(tmp_path / "rows.jsonl")])
    row = json.loads(capsys.readouterr().out.splitlines()[0])
    assert row == json.loads((tmp_path / "rows.jsonl").read_text())
    assert list(row)[-4:] == ["rig", "round 1", "round 2", "true parts"]
    truth, rig = row["true parts"], row["rig"]
    assert truth["part_miou"] == 1.0 and set(truth) == {"part_miou", "render_0", "bind_0", "render_2", "bind_2"}
    assert truth["bind_0"] < rig["bind_0"] and truth["render_0"] < rig["render_0"]  # an untrained rig's labels against the truth
    assert all(row[k]["bind_2"] > 0 and row[k]["seconds"] > 0 for k in ("round 1", "round 2"))
