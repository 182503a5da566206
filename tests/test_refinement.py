import copy
import dataclasses
import json
import time

import pytest
import torch

from deeprig_lite import characters, grouping, metrics, procedure, recipes, refinement, reseeding, runs, training
from deeprig_lite.model import RigModel

from helpers import SMALL, benchmark


class _PartsNetworkA(torch.nn.Module):
    """A test double of Network A for one fixed set of characters: its features are the one-hot true part labels (and
    the `extra` feature maps `(N, k, S, S)`, if any), and its output layer (`weights_out`, what `teach_split` trains) starts
    with channel `owner[p]` holding part p; it can give any channel any set of parts."""

    def __init__(self, parts, owner, extra=None):
        super().__init__()
        feats = torch.nn.functional.one_hot(parts + 1, 16).permute(0, 3, 1, 2).float()  # (N, 16, S, S): background, 15 parts
        self.feats = 10.0 * (feats if extra is None else torch.cat([feats, extra], 1))
        m = len(owner)
        self.weights_out = torch.nn.Conv2d(self.feats.shape[1], m, 1)
        with torch.no_grad():
            self.weights_out.weight.zero_()
            self.weights_out.weight[owner, 1 + torch.arange(15), 0, 0] = 1.0
            self.weights_out.bias.zero_()
        self.config = type("Config", (), {"m": m, "segments": 0})()

    def features(self, bind):
        return self.feats

    def output_logits(self, feats, size):
        return self.weights_out(feats)

    def row_inputs(self, feats, bind):
        return feats

    def weight_logits(self, logits, bind):
        return logits

    def forward(self, bind):
        return torch.softmax(self.weight_logits(self.output_logits(self.features(bind), bind.shape[-2:]), bind), 1)


def test_the_events_judge_by_network_as_weights_alone():
    d = characters.generate(4, characters.CharacterConfig(size=32, n=2), seed=6)
    stacks = training.stack_of(d)
    torch.manual_seed(0)
    rig = RigModel(recipes.TrainConfig(**{**SMALL, "size": 32, "m": 6}).resolved()).eval()
    weights, share = refinement.won_shares(rig, stacks)
    with torch.no_grad():
        out = rig.procedure(stacks)
    torch.testing.assert_close(weights, out.weights)
    torch.testing.assert_close(share, reseeding.channel_fit(out, stacks)[0])
    torch.testing.assert_close(share.sum(), torch.tensor(1.0))


def test_colour_cuts_find_the_channel_that_holds_two_parts_and_cut_it_at_their_boundary():
    d = characters.generate(6, characters.CharacterConfig(size=64), seed=5)
    names = d["part_names"]
    w = characters.idealised_weights(d["parts"])  # (6, 15, S, S) the true parts ...
    shin, foot, hand, arm, chest = (names.index(k) for k in ("r_shin", "r_foot", "l_hand", "l_forearm", "chest"))
    w[:, shin] += w[:, foot]  # ... with the foot in the shin's channel
    w[:, foot] = 0
    w[:, arm] += w[:, hand]  # ... and the hand in the forearm's
    w[:, hand] = 0
    contrast, at = refinement.colour_cuts(d["bind"], w)
    assert contrast.shape == (15,) and at.shape == (6, 15)
    assert set(torch.argsort(contrast, descending=True)[:2].tolist()) == {shin, arm}, contrast  # the two fused channels first
    assert contrast[foot] == 0 and contrast[hand] == 0  # channels with no region have no cut
    # the cut each sample asks for gives the copy (almost) the foot: split_targets with the per-sample fractions
    target, mask = reseeding.split_targets(w, d["bind"][:, 3:4], [(foot, shin)], cuts={foot: at[:, shin]})
    copy, true_foot = target == foot, d["parts"] == foot
    iou = (copy & true_foot).sum((1, 2)) / (copy | true_foot).sum((1, 2))
    assert (iou > 0.6).all(), iou
    half, _ = reseeding.split_targets(w, d["bind"][:, 3:4], [(foot, shin)])  # the centroid's cut gives it much of the shin too
    iou_half = ((half == foot) & true_foot).sum((1, 2)) / ((half == foot) | true_foot).sum((1, 2))
    assert iou.mean() > iou_half.mean() + 0.2, (iou, iou_half)
    # a one-colour region scores nothing whatever the cut: two channels that share a one-colour character
    flat = torch.zeros(1, 4, 16, 16)
    flat[0, :, 2:14, 6:10] = torch.tensor([0.8, 0.2, 0.2, 1.0])[:, None, None]
    two = torch.zeros(1, 2, 16, 16)
    two[0, 0, 2:14] = 1.0
    assert float(refinement.colour_cuts(flat, two)[0][0]) < 1e-10
    flat[0, :3, 10:14, 6:10] = torch.tensor([0.1, 0.1, 0.9])[:, None, None]  # its far end another colour: a high score, cut there
    c, f = refinement.colour_cuts(flat, two)
    assert float(c[0]) > 0.1 and abs(float(f[0, 0]) - 16 / 48) < 0.06, (c, f)


def test_final_splits_give_a_dead_channel_the_far_side_of_the_most_two_coloured_channel():
    d = characters.generate(8, characters.CharacterConfig(size=32, n=2), seed=11)
    stacks = training.stack_of(d)
    names = d["part_names"]
    shin, foot = names.index("l_shin"), names.index("l_foot")
    rig = RigModel(recipes.TrainConfig(**{**SMALL, "size": 32, "m": 15}).resolved())
    owner = torch.arange(15)  # channel j holds part j, the shin's channel the foot too, and the foot's channel nothing
    owner[foot] = shin
    rig.net_a = _PartsNetworkA(d["parts"], owner)
    a_before = {k: v.clone() for k, v in rig.net_a.state_dict().items()}
    b_last, rows = reseeding.joint_rows(rig.net_b, [foot])
    made = refinement.final_splits(rig, stacks, events=3, min_share=0.01, teach_steps=10, seed=1)
    assert made == [(foot, shin)], made  # the dead channel split the two-coloured shin + foot ...
    with torch.no_grad():
        lab = rig.procedure(stacks).weights.argmax(1)
    copy, true_foot = lab == foot, d["parts"] == foot
    iou = (copy & true_foot).sum((1, 2)) / (copy | true_foot).sum((1, 2))
    assert iou.mean() > 0.7, iou  # ... at the colour boundary: the copy is (nearly) the foot
    assert refinement.final_splits(rig, stacks, events=3) == []  # nothing dead now: nothing made
    keep = torch.ones(15, dtype=torch.bool)
    keep[foot] = False
    assert torch.equal(rig.net_a.weights_out.weight[keep], a_before["weights_out.weight"][keep])  # only the copy's row learned
    _, rows_src = reseeding.joint_rows(rig.net_b, [shin])
    torch.testing.assert_close(b_last.bias[rows], b_last.bias[rows_src])  # Network B moves the copy as its source


def test_final_splits_teach_the_copy_on_the_whole_character(monkeypatch):
    d = characters.generate(8, characters.CharacterConfig(size=32, n=2), seed=11)
    stacks = training.stack_of(d)
    names = d["part_names"]
    shin, foot = names.index("l_shin"), names.index("l_foot")
    inside = procedure.bind_foreground(stacks)[:, 0] > 0.5  # (8, S, S)
    seen, teach = [], reseeding.teach_split
    monkeypatch.setattr(reseeding, "teach_split", lambda net_a, bind, target, mask, *a: (seen.append((mask, target)),
                                                                                         teach(net_a, bind, target, mask, *a))[1])
    rig = RigModel(recipes.TrainConfig(**{**SMALL, "size": 32, "m": 15}).resolved())
    owner = torch.arange(15)
    owner[foot] = shin
    rig.net_a = _PartsNetworkA(d["parts"], owner)
    with torch.no_grad():
        lab = rig.net_a(stacks[:, 0]).argmax(1)  # (8, S, S) the labels before
    source = inside & (lab == shin)  # the shin channel's pixels: shin and foot
    assert source.sum() > (inside & (d["parts"] == shin)).sum()
    assert refinement.final_splits(rig, stacks, events=1, teach_steps=10, seed=1) == [(foot, shin)]
    (mask, target), = seen
    assert torch.equal(mask, inside)  # every pixel of the character is taught ...
    assert torch.equal(target[inside & ~source], lab[inside & ~source])  # ... outside the source: the labels as they were
    assert set(target[source].unique().tolist()) == {shin, foot}  # the source's pixels: its two sides


def _foot_channel_on_the_chest(rows: int):
    """Eight 32² characters, their stacks, and a rig whose shin channel holds the foot too while the foot's channel shares the chest
    with the chest's channel on the image's upper `rows` (`_PartsNetworkA`): `(d, stacks, shin, foot, chest, rig)`."""
    d = characters.generate(8, characters.CharacterConfig(size=32, n=2), seed=11)
    names = d["part_names"]
    shin, foot, chest = names.index("l_shin"), names.index("l_foot"), names.index("chest")
    rig = RigModel(recipes.TrainConfig(**{**SMALL, "size": 32, "m": 15}).resolved())
    upper = (torch.arange(32)[:, None] < rows).float().expand(8, 1, 32, 32)  # (8, 1, S, S) the upper rows of the image
    owner = torch.arange(15)
    owner[foot] = shin
    rig.net_a = _PartsNetworkA(d["parts"], owner, extra=upper)  # a 17th feature: the upper rows ...
    with torch.no_grad():
        rig.net_a.weights_out.weight[foot, 1 + chest, 0, 0] = 1.0  # ... where the foot's channel wins the chest's upper part
        rig.net_a.weights_out.weight[foot, 16, 0, 0] = 0.1
    return d, training.stack_of(d), shin, foot, chest, rig


def test_final_splits_free_one_of_two_channels_sharing_a_part_for_a_two_coloured_one_with_merge_ratio():
    d, stacks, shin, foot, chest, rig = _foot_channel_on_the_chest(rows=11)
    with torch.no_grad():
        out = rig.procedure(stacks)
    share, _ = reseeding.channel_fit(out, stacks)
    assert (share >= 0.01).all() and share[foot] < share[chest]  # no channel dead: without merges nothing is made
    assert refinement.final_splits(copy.deepcopy(rig), stacks, events=3) == []
    made = refinement.final_splits(rig, stacks, events=3, merge_ratio=3.0)
    assert made and made[0] == (foot, shin), made  # the smaller chest channel is freed and splits the shin + foot
    with torch.no_grad():
        lab = rig.procedure(stacks).weights.argmax(1)
    true_foot, true_chest = d["parts"] == foot, d["parts"] == chest
    assert ((lab == foot) & true_foot).sum() / true_foot.sum() > 0.6  # the freed channel is the foot now ...
    assert ((lab == chest) & true_chest).sum() / true_chest.sum() > 0.9  # ... and the chest is one channel's again


def test_final_splits_with_a_weak_share_re_seed_a_weak_channel_only_where_the_labels_get_more_of_one_colour():
    d, stacks, shin, foot, chest, rig = _foot_channel_on_the_chest(rows=10)  # the foot's channel: a strip of the chest
    with torch.no_grad():
        share = reseeding.channel_fit(rig.procedure(stacks), stacks)[0]
    assert 0.01 <= share[foot] < 0.05 and share.min() >= 0.01, share  # weak, not dead: the default leaves it
    assert refinement.final_splits(copy.deepcopy(rig), stacks, events=3) == []
    made = refinement.final_splits(rig, stacks, events=3, dead_share=0.05)
    assert made == [(foot, shin)], made  # the weak channel splits the two-coloured shin + foot, once
    with torch.no_grad():
        lab = rig.procedure(stacks).weights.argmax(1)
    true_foot, true_chest = d["parts"] == foot, d["parts"] == chest
    assert ((lab == foot) & true_foot).sum() / ((lab == foot) | true_foot).sum() > 0.6  # the copy is the foot now ...
    assert ((lab == chest) & true_chest).sum() / true_chest.sum() > 0.9  # ... and the chest is one channel's again
    # a rig whose every part has a channel: re-seeding its small hands and feet would fuse them into their neighbours
    whole = RigModel(recipes.TrainConfig(**{**SMALL, "size": 32, "m": 15}).resolved())
    whole.net_a = _PartsNetworkA(d["parts"], torch.arange(15))
    before = copy.deepcopy(whole.state_dict())
    assert refinement.final_splits(whole, stacks, events=3, dead_share=0.05) == []
    assert refinement.final_splits(whole, stacks, events=3, dead_share=0.05, merge_ratio=1.5) == []  # nor is a part freed (the recipe's)
    assert all(torch.equal(v, whole.state_dict()[k]) for k, v in before.items())


def test_final_recuts_move_a_boundary_that_fell_inside_a_part_to_the_parts_colour_boundary():
    d = characters.generate(8, characters.CharacterConfig(size=64, n=2), seed=11)
    stacks = training.stack_of(d)
    names = d["part_names"]
    shin, foot = names.index("l_shin"), names.index("l_foot")
    true = torch.nn.functional.one_hot(d["parts"] + 1, 16).permute(0, 3, 1, 2)[:, 1:].float()  # (8, 15, S, S) the true parts
    sel, along = reseeding.principal_axis(true, procedure.bind_foreground(stacks), shin)
    lower = (sel & (along > 0)).float()[:, None]  # (8, 1, S, S) the shin's far half, a 17th feature ...
    rig = RigModel(recipes.TrainConfig(**{**SMALL, "size": 64, "m": 15}).resolved())
    rig.net_a = _PartsNetworkA(d["parts"], torch.arange(15), extra=lower)
    with torch.no_grad():
        rig.net_a.weights_out.weight[foot, 16, 0, 0] = 2.0  # ... where the foot's channel wins: the boundary is inside the shin
    a_before = {k: v.clone() for k, v in rig.net_a.state_dict().items()}

    def ious():
        with torch.no_grad():
            lab = rig.procedure(stacks).weights.argmax(1)
        return [float(((lab == p) & (d["parts"] == p)).sum() / ((lab == p) | (d["parts"] == p)).sum()) for p in (shin, foot)]

    assert max(ious()) < 0.75
    made = refinement.final_recuts(rig, stacks, events=4, teach_steps=30)
    assert (shin, foot) in made, made  # the pair was re-cut ...
    assert min(ious()) > 0.9, ious()  # ... at the colour boundary between the shin and the foot
    moved = sorted({c for pair in made for c in pair})
    keep = torch.ones(15, dtype=torch.bool)
    keep[moved] = False
    assert torch.equal(rig.net_a.weights_out.weight[keep], a_before["weights_out.weight"][keep])  # only the pairs' rows learned
    rig.net_a.load_state_dict(a_before)  # a re-cut the output layer cannot draw is undone: one step leaves it short of min_gain
    before = {k: v.clone() for k, v in rig.state_dict().items()}
    assert refinement.final_recuts(rig, stacks, events=1, teach_steps=1, min_gain=0.5) == []
    assert all(torch.equal(v, before[k]) for k, v in rig.state_dict().items())


def test_a_final_split_that_takes_its_source_s_whole_region_is_undone(tmp_path):
    rig = training.train(recipes.TrainConfig(epochs=2, **{**SMALL, "size": 32, "m": 6}), tmp_path / "run", quiet=True)["rig"]
    stacks = training.stack_of(characters.generate(8, characters.CharacterConfig(size=32, n=2), seed=11))
    rig.eval()
    with torch.no_grad():
        share, _ = reseeding.channel_fit(rig.procedure(stacks), stacks)
    assert (share < 0.01).any()  # (a short run leaves dead channels) ...
    before = {k: v.clone() for k, v in rig.state_dict().items()}
    made = refinement.final_splits(rig, stacks, events=3, teach_steps=10)
    with torch.no_grad():
        share_after, _ = reseeding.channel_fit(rig.procedure(stacks), stacks)
    for d, k in made:  # ... what was kept left both halves alive; what was not is undone
        assert share_after[d] >= 0.01 and share_after[k] >= 0.01
    if not made:
        assert all(torch.equal(v, before[k]) for k, v in rig.state_dict().items())


def test_a_training_run_ends_with_its_final_splits_and_keeps_the_split_rig(tmp_path, monkeypatch):
    calls, seen, changes = [], [], True

    def spy(rig, stacks, events, min_share, teach_steps, seed=0, merge_ratio=0.0, dead_share=None):  # the wiring only (tested above)
        calls.append((stacks.shape, events, min_share, teach_steps, dead_share, merge_ratio))
        seen.append(float(stacks.sum()))
        with torch.no_grad():
            rig.net_a.weights_out.bias[3] += 1.0  # a change the kept rig must carry
        return [(3, 0)] if changes else []

    def spy_recuts(rig, stacks, events, min_share):  # after the splits, on the same stacks
        assert float(rig.net_a.weights_out.bias[3].detach()) == calls[-1][-1]  # (the split rig)
        assert float(stacks.sum()) == seen[-1]
        calls.append((stacks.shape, events, min_share))
        return [(1, 2)] if changes else []

    def spy_splits(*args, **kwargs):
        made = spy(*args, **kwargs)
        calls[-1] += (float(args[0].net_a.weights_out.bias[3].detach()),)
        return made

    monkeypatch.setattr(refinement, "final_splits", spy_splits)
    monkeypatch.setattr(refinement, "final_recuts", spy_recuts)
    cfg = recipes.TrainConfig(epochs=2, reseed=dict(teach=7), **{**SMALL, "m": 6, "events": dict(splits=2, recuts=5, weak_share=0.04,
                                                                                                  merge_ratio=2.5)})
    res = training.train(cfg, tmp_path / "run", quiet=True)
    shape = torch.Size([refinement.BATCHES * SMALL["batch_size"], 3, 4, 16, 16])
    # the splits, the re-cuts, and the splits again (for a channel the re-cuts left dead), the splits with the weak share and the
    # merge ratio; a round that changed the rig is followed by another (FINAL_ROUNDS) on fresh batches
    teach = refinement.TEACH_STEPS  # (not reseed.teach's 7)
    share = cfg.reseed.share
    one_round = [(shape, 2, share, teach, 0.04, 2.5), (shape, 5, share), (shape, 2, share, teach, 0.04, 2.5)]
    rounds = refinement.ROUNDS
    assert rounds >= 2 and [c[:6] for c in calls] == one_round * rounds
    assert seen[0] == seen[1] != seen[2] == seen[3]  # the second round's characters are new
    last, before = res["history"][-1], res["history"][-2]
    assert [list(p) for p in last["final_splits"]] == [[3, 0]] * 2 * rounds and [list(p) for p in last["final_recuts"]] == [[1, 2]] * rounds
    assert last["step"] == before["step"] and "test_loss" in last and "final_splits" not in before and last["final_rounds"] == rounds
    assert json.loads((tmp_path / "run" / "history.jsonl").read_text().splitlines()[-1])["final_splits"] == [[3, 0]] * 2 * rounds
    kept = runs.load_run(tmp_path / "run")[0].state_dict()  # the split rig is what the run keeps ...
    for k, v in res["rig"].state_dict().items():
        assert torch.equal(kept[k], v), k
    ck = torch.load(tmp_path / "run" / "checkpoints" / "last.pt", weights_only=False)
    assert ck["kept"]["from"] == "events after training"
    trained = ck["model"]["net_a.weights_out.bias"][3]  # ... and the rig training ended with is kept too (no moving average here)
    assert abs(float(kept["net_a.weights_out.bias"][3]) - float(trained) - 2.0 * rounds) < 1e-5
    calls.clear()  # a round that changes nothing is the last (and re-cuts that change nothing call no second splits)
    changes = False
    res = training.train(cfg, tmp_path / "still", quiet=True)
    assert [c[:6] for c in calls] == one_round[:2] and res["history"][-1]["final_splits"] == []  # (the events' log is kept)
    calls.clear()  # a budget with no room left for a round as long as the first: one round
    changes = True
    monkeypatch.setattr(refinement, "final_recuts", lambda *a, **k: (time.sleep(1.0), spy_recuts(*a, **k))[1])
    res = training.train(dataclasses.replace(cfg, epochs=1_000_000, max_minutes=0.05), tmp_path / "budget", quiet=True)
    assert res["history"][-1]["final_rounds"] == 1 and [c[:6] for c in calls] == one_round
    calls.clear()  # off: no call, no record
    res = training.train(recipes.TrainConfig(epochs=1, **{**SMALL, "m": 6}), tmp_path / "off", quiet=True)
    assert calls == [] and all("final_splits" not in h and "final_recuts" not in h for h in res["history"])


def test_a_time_budget_keeps_room_for_the_events_after_training():
    want = training.FINAL_EVAL_SECONDS + refinement.SPLIT_SECONDS + refinement.RECUT_SECONDS
    want += refinement.ROUND_SECONDS * (refinement.ROUNDS - 1)
    assert training.event_reserve(recipes.TrainConfig(max_minutes=60.0).resolved()) == want  # 10 + 10 + 20 + 15 per further round
    assert training.event_reserve(recipes.TrainConfig(max_minutes=10.0).resolved()) == min(want, 90.0) == 90.0  # at most 15 %
    assert training.event_reserve(recipes.TrainConfig(max_minutes=1.0).resolved()) == 9.0
    assert training.event_reserve(recipes.TrainConfig(max_minutes=60.0, events=recipes.Events(recuts=0)).resolved()) == want - refinement.RECUT_SECONDS
    assert training.event_reserve(recipes.TrainConfig(max_minutes=10.0, recipe="thesis").resolved()) == 10.0  # no events: the closing
    on_file = recipes.TrainConfig(max_minutes=10.0, data="x.npz")  # per character: the closing evaluation's 10 s, the colour
    # events' on one sample and Network B's refit after them, and the motion event's own seconds beyond that, at most 15 %
    # of the budget again
    assert training.event_reserve(on_file.resolved()) == 10.0 + refinement.FILE_SECONDS + grouping.SECONDS == 120.0
    assert training.event_reserve(dataclasses.replace(on_file, max_minutes=1.0).resolved()) == 9.0 + 9.0
    assert training.event_reserve(dataclasses.replace(on_file, events=recipes.Events(motion=0)).resolved()) == 10.0 + refinement.FILE_SECONDS
    assert training.event_reserve(dataclasses.replace(on_file, events=recipes.Events(splits=0, recuts=0)).resolved()) == 10.0 + grouping.SECONDS
    assert training.event_reserve(on_file.resolved(), one_character=False) == 10.0  # a file of several characters: neither event
    assert training.event_reserve(recipes.TrainConfig().resolved()) == 0.0  # no budget


def test_the_band_re_cut_is_the_kept_rig_s_only_and_leaves_training_and_its_events_as_they_were(tmp_path, monkeypatch):
    seen = []
    real_splits = refinement.final_splits

    def spy(rig, stacks, *args, **kwargs):  # the events after training see Network A's own weights
        with torch.no_grad():
            seen.append(torch.equal(rig.attachment_weights(stacks[:, 0]), rig.net_a(stacks[:, 0])))
        return real_splits(rig, stacks, *args, **kwargs)

    monkeypatch.setattr(refinement, "final_splits", spy)
    base = {**SMALL, "m": 6, "events": dict(splits=2, recuts=0), "ema": 0.9, "reseed": dict(until=0.5)}
    trained = {band: training.train(recipes.TrainConfig(epochs=2, seed=1, **{**base, "a_band": band}), tmp_path / f"band_{band}", quiet=True)
               for band in (0, 3)}
    assert seen and all(seen)
    off, on = trained[0]["rig"], trained[3]["rig"]
    for k, v in off.state_dict().items():  # the same training, the same events: the same parameters
        torch.testing.assert_close(on.state_dict()[k], v, rtol=0, atol=0, msg=k)
    assert on.band == 3 and off.band == 0
    held = characters.generate(3, characters.CharacterConfig(size=16, n=2), seed=99)
    own = metrics.learned_weights(off, held["bind"])
    recut = metrics.learned_weights(on, held["bind"])
    torch.testing.assert_close(recut, refinement.band_recut(held["bind"], own, 3, refinement.BAND_PASSES))
    assert not torch.equal(recut.argmax(1), own.argmax(1))  # (it moved pixels here: 3 of 146)
    loaded = runs.load_run(tmp_path / "band_3")[0]  # a saved run comes back with its band
    torch.testing.assert_close(metrics.learned_weights(loaded, held["bind"]), recut)
    last = trained[3]["history"][-1]  # the last record is the kept rig's, with the band
    assert last["band"] == 3 and last["step"] == trained[3]["history"][-2]["step"] and "band" not in trained[0]["history"][-1]
    with pytest.raises(ValueError, match="a_band .* must be >= 0"):
        recipes.TrainConfig(a_band=-1).resolved()
    resolved = [recipes.TrainConfig(recipe=r, data=d).resolved().a_band for r, d in (("parts", None), ("parts", "x.npz"), ("thesis", None))]
    assert resolved == [4, 4, 0]  # the recipe's, in the stream and on a file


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
        out = refinement.band_recut(bind, w, radius=3, passes=1)
        assert (out.argmax(1)[0, :, :8] == 0).all() and (out.argmax(1)[0, :, 8:] == 1).all()
        torch.testing.assert_close(out.sum(1), w.sum(1))  # the partition of unity stays
        moved = (out != w).any(1)[0]
        assert moved[:, min(column, 8):max(column, 8)].all() and moved.sum() == S  # only the wrong column: its two channels trade
        torch.testing.assert_close(out[0, :, 0, 7 if column == 9 else 8].sort().values, w[0, :, 0, 0].sort().values)
    aligned = _soft_split(S, 8)
    assert torch.equal(refinement.band_recut(bind, aligned), aligned)  # weights already on the colour boundary: untouched
    # an antialiased column goes to the colour it is nearer, from the other side: 70 % red -> the red channel, 30 % -> the blue one
    for blend, want, column in ((0.7, 0, 8), (0.3, 1, 9)):
        w = _soft_split(S, column)
        assert (w.argmax(1)[0, :, 8] != want).all()
        assert (refinement.band_recut(_two_colour_bind(S, 8, blend), w, 3, 1).argmax(1)[0, :, 8] == want).all()
    # outside the character (alpha 0) nothing moves, and an opaque RGB image works as one whose alpha is 1
    clear = bind.clone()
    clear[:, 3] = 0
    assert torch.equal(refinement.band_recut(clear, _soft_split(S, 7)), _soft_split(S, 7))
    torch.testing.assert_close(refinement.band_recut(bind[:, :3], _soft_split(S, 7)), refinement.band_recut(bind, _soft_split(S, 7)))
    with pytest.raises(ValueError, match="radius must be >= 1"):
        refinement.band_recut(bind, w, radius=0)
    with pytest.raises(ValueError, match="must agree in batch and size"):
        refinement.band_recut(bind, w[..., :8])


def test_band_recut_leaves_a_boundary_where_the_colours_tie_and_a_channel_with_no_inside_pixel():
    S = 16
    one = _two_colour_bind(S, boundary=8)
    one[0, :3] = torch.tensor([0.2, 0.5, 0.3])[:, None, None]  # one garment over both channels: no colour boundary
    for column in (5, 7, 9):
        w = _soft_split(S, column)
        assert torch.equal(refinement.band_recut(one, w, 3), w)  # ties stay (the rule before round 29 walked them to channel 0)
    shaded = one.clone()  # light shading within the margin, brighter to the right: still a tie
    shaded[0, :3] *= torch.linspace(0.98, 1.02, S)
    assert torch.equal(refinement.band_recut(shaded, _soft_split(S, 7), 3), _soft_split(S, 7))
    # a channel two pixels wide is all band (no inside pixel): it keeps its pixels, though its neighbours' colour is nearer
    bind = _two_colour_bind(S, boundary=8)
    w = _soft_split(S, 8)
    w[0, 2, :, 8:10] = 0.9
    w = w / w.sum(1, keepdim=True)
    out = refinement.band_recut(bind, w, 3)
    assert (out.argmax(1)[0, :, 8:10] == 2).all()
    # the same boundary one pixel off a colour boundary still moves (the margin is far below red against blue)
    assert (refinement.band_recut(bind, _soft_split(S, 7), 3, 1).argmax(1)[0, :, 7] == 0).all()


def test_the_rig_re_cuts_its_band_in_eval_mode_only_and_where_asked():
    d = characters.generate(2, characters.CharacterConfig(size=32, n=2), seed=1)
    torch.manual_seed(0)
    cfg = recipes.TrainConfig(**{**SMALL, "size": 32, "m": 5, "a_segments": 5.0, "a_band": 3}).resolved()
    rig = RigModel(cfg)
    with torch.no_grad():
        torch.testing.assert_close(rig.train().attachment_weights(d["bind"]), rig.net_a(d["bind"]))  # training: Network A's own
        own = rig.eval().net_a(d["bind"])
        banded = rig.attachment_weights(d["bind"])
        pooled_cut = refinement.band_recut(d["bind"], own, 3, refinement.BAND_PASSES)
        pixel_cut = refinement.band_recut(d["bind"], rig.net_a.pooled_and_own(d["bind"])[1], 3, refinement.BAND_PASSES)
        inside = d["bind"][:, 3] > 0.5
        assert rig.gate == 0.1 and recipes.TrainConfig(data="one.npz").resolved().a_gate == 0  # the stream's rig gates, a file's not
        for i in range(2):  # each character pooled or per pixel, by the share of its labels the pooling changes
            changed = float(((pooled_cut[i].argmax(0) != pixel_cut[i].argmax(0)) & inside[i]).sum() / inside[i].sum())
            torch.testing.assert_close(banded[i], pixel_cut[i] if changed > rig.gate else pooled_cut[i])
        torch.testing.assert_close(rig.attachment_weights(d["bind"], band=False), own)
        torch.testing.assert_close(rig.procedure(training.stack_of(d)).weights, banded)  # a finished rig's Procedure A: its weights
        torch.testing.assert_close(rig.procedure(training.stack_of(d), band=False).weights, own)


def test_the_colour_audit_judges_a_rig_with_and_without_each_colour_step(tmp_path, capsys):
    audit = benchmark("colour_audit")
    cfg = recipes.TrainConfig(epochs=2, **{**SMALL, "size": 32, "m": 6, "a_segments": 5.0, "a_band": 2, "ema": 0.5,
                                           "reseed": dict(every=0), "events": dict(splits=3, recuts=0)})
    training.train(cfg, tmp_path / "run", quiet=True)
    rigs, _ = audit.variants(tmp_path / "run")
    assert set(rigs) == {"kept", "no band", "no events", "no events, no band", "no superpixels"}
    assert rigs["kept"].band == 2 and rigs["no band"].band == 0 and rigs["no superpixels"].net_a.config.segments == 0
    audit.main([str(tmp_path / "run"), "--paints", "parts", "mono", "--held-out", "3"])
    table = json.loads(capsys.readouterr().out.strip().splitlines()[-1])[str(tmp_path / "run")]
    assert set(table) == {"parts", "mono"} and set(table["mono"]) == set(rigs)
    held = audit._rig_quality().held_out_set(32, 3, 0, "mono")  # the table's figure is the metrics' figure of that rig
    want = metrics.evaluate_weights(metrics.learned_weights(rigs["kept"], held["bind"]),
                                    {k: v for k, v in held.items() if k != "state"}, poses=0)["part_miou"]
    assert table["mono"]["kept"] == round(want, 4)


def test_the_pooling_ceiling_is_the_best_labelling_whole_superpixels_allow():
    pooling = benchmark("superpixel_pooling")
    bind = _two_colour_bind(16, boundary=8)  # red left, blue right
    parts = torch.zeros(1, 16, 16, dtype=torch.long)
    parts[0, :, 8:] = 1
    assert pooling.pooling_ceiling(bind, parts, 5.0) == pytest.approx(1.0)  # colours bound the parts: pooling costs nothing
    parts[0, 8:, :8] = 2  # the red half holds two parts (a sleeve over two bones): one superpixel, one part can have it
    assert pooling.pooling_ceiling(bind, parts, 5.0) == pytest.approx((0.5 + 1.0 + 0.0) / 3)


def _painted(colours, labels):
    """An opaque-alpha bind image `(1, 4, S, S)` painting each label of `labels (S, S)` (-1: background) its colour of
    `colours (k, 3)`, and the one-hot weights of those labels `(1, k, S, S)`."""
    k = len(colours)
    inside = (labels >= 0).float()
    rgb = colours[labels.clamp_min(0)].permute(2, 0, 1) * inside  # (3, S, S) premultiplied
    return torch.cat([rgb, inside[None]])[None], procedure.one_hot(labels.clamp_min(0)[None], k) * inside


def test_colour_regions_join_one_hue_across_its_brightness_and_part_hues_and_gaps():
    labels = torch.full((8, 12), -1)
    labels[1:7, 0:4], labels[1:7, 4:8], labels[1:7, 9:12] = 0, 1, 2  # two parts side by side, a third apart
    colours = torch.tensor([[0.8, 0.2, 0.2], [0.2, 0.2, 0.9], [0.8, 0.2, 0.2]])  # the third the first's hue
    bind = _painted(colours, labels)[0]
    stripes = 0.6 + 0.4 * (torch.arange(12) % 2)  # a texture of brightness: one hue still
    bind = torch.cat([bind[:, :3] * stripes, bind[:, 3:]], 1)
    ids = refinement.colour_regions(bind)[0]
    assert (ids[labels < 0] == -1).all()
    assert [len(ids[labels == k].unique()) for k in range(3)] == [1, 1, 1]  # one region a part ...
    assert len(ids[labels >= 0].unique()) == 3  # ... none joined: parts 0 and 1 differ in hue, 0 and 2 do not touch
    assert int(ids[1, 0]) == 1 * 12 + 0  # a region's id is its first pixel's index


def test_the_colour_gate_reads_whether_colours_name_the_channels():
    labels = torch.full((16, 20), -1)
    for k in range(4):
        labels[4:12, 5 * k:5 * k + 5] = k  # four parts in a row, 5 px each
    own = torch.tensor([[0.8, 0.2, 0.2], [0.2, 0.7, 0.2], [0.2, 0.2, 0.9], [0.9, 0.8, 0.2]])
    bind, weights = _painted(own, labels)  # each part its own paint
    read = refinement.colour_names_parts(bind, weights)
    assert int(read["channels_per_colour"][0]) == 1 and float(read["hue_spread"][0]) < 1e-6 and bool(read["names_parts"][0])
    shade = torch.linspace(0.6, 1.0, 20)  # a brightness ramp across the character keeps its hues: still flat paint
    shaded = torch.cat([bind[:, :3] * shade, bind[:, 3:]], 1)
    assert float(refinement.hue_spread(shaded, weights)[0]) < 1e-6 and bool(refinement.colour_names_parts(shaded, weights)["names_parts"][0])
    cut = labels.clone()
    cut[4:12, 3:5] = 4  # the rig cut part 0 in two: two channels in one colour, which the events repair
    read = refinement.colour_names_parts(bind, procedure.one_hot(cut.clamp_min(0)[None], 5) * (labels >= 0))
    assert int(read["channels_per_colour"][0]) == 2 and bool(read["names_parts"][0])
    shirt = torch.tensor([[0.8, 0.2, 0.2], [0.2, 0.2, 0.9], [0.2, 0.2, 0.9], [0.2, 0.2, 0.9]])  # one garment over parts 1-3
    read = refinement.colour_names_parts(_painted(shirt, labels)[0], weights)
    assert int(read["channels_per_colour"][0]) == 3 and not bool(read["names_parts"][0])
    one = torch.full((4, 3), 0.5)  # one colour for all
    assert int(refinement.channels_per_colour(_painted(one, labels)[0], weights)[0]) == 4
    thin = labels.clone()
    thin[4, 5:9] = 0  # a sliver of channel 0 in part 1: 4 of the character's 160 pixels
    assert int(refinement.channels_per_colour(bind, procedure.one_hot(thin.clamp_min(0)[None], 4) * (labels >= 0))[0]) == 2
    assert int(refinement.channels_per_colour(bind, procedure.one_hot(thin.clamp_min(0)[None], 4) * (labels >= 0), share=0.05)[0]) == 1
    cuffs = labels.clone()  # each part of two colours: its last 40 % another hue (a cuff, a face)
    for k in range(4):
        cuffs[4:12, 5 * k + 3:5 * k + 5] = 4 + k
    two = torch.cat([own, torch.tensor([[0.2, 0.8, 0.8], [0.9, 0.9, 0.2], [0.9, 0.4, 0.9], [0.3, 0.3, 0.3]])])
    bind3 = _painted(two, cuffs)[0]
    read = refinement.colour_names_parts(bind3, weights)  # the parts' own weights: one channel, two hues
    assert float(read["hue_spread"][0]) > refinement.FLAT and not bool(read["names_parts"][0])
    assert float(refinement.hue_spread(bind3, weights, share=0.5)[0]) < 1e-6  # (the first 60 % of each part is one hue)
    g = torch.Generator().manual_seed(0)  # a photograph: every part its own colour, but the hues vary pixel to pixel
    noisy = torch.cat([(bind[:, :3] * (1 + 0.3 * torch.randn(1, 3, 16, 20, generator=g))).clamp(0, 1) * bind[:, 3:], bind[:, 3:]], 1)
    read = refinement.colour_names_parts(noisy, weights)
    assert float(read["hue_spread"][0]) > refinement.FLAT and not bool(read["names_parts"][0])
    both = refinement.colour_names_parts(torch.cat([bind, _painted(shirt, labels)[0], noisy]), weights.expand(3, -1, -1, -1))
    assert both["names_parts"].tolist() == [True, False, False]  # batched alike
    assert both["channels_per_colour"][:2].tolist() == [1, 3]


def test_the_colour_gate_passes_dataset_a_s_parts_paint_and_not_its_clothes_or_one_colour():
    for paint, passes in (("parts", True), ("clothed", False), ("mono", False)):
        s = characters.generate(6, characters.CharacterConfig(size=64, paint=paint), seed=11)  # the true parts as weights
        read = refinement.colour_names_parts(s["bind"], characters.idealised_weights(s["parts"]))
        assert read["names_parts"].tolist() == [passes] * 6, (paint, read)


def test_the_region_vote_gives_a_channel_s_stray_pixels_to_the_channel_at_home_in_their_colour():
    labels = torch.full((12, 20), -1)
    for k in range(4):
        labels[2:10, 5 * k:5 * k + 5] = k  # four parts in a row, 5 px each, each its own colour
    own = torch.tensor([[0.8, 0.2, 0.2], [0.2, 0.7, 0.2], [0.2, 0.2, 0.9], [0.9, 0.8, 0.2]])
    bind, _ = _painted(own, labels)
    rig = labels.clone()
    rig[2:10, 10:12] = 1  # channel 1's boundary reaches two columns into part 2's colour
    rig[2:10, 3:5] = 4  # and the rig cut part 0 in two (channels 0 and 4, both at home there)
    g = torch.Generator().manual_seed(0)
    soft = torch.rand(1, 5, 12, 20, generator=g) * 0.2 + 3 * procedure.one_hot(rig.clamp_min(0)[None], 5)
    soft = soft / soft.sum(1, keepdim=True)  # soft weights whose argmax is `rig`
    voted = refinement.region_vote(bind, soft)
    lab = voted.argmax(1)[0]
    inside = labels >= 0
    assert torch.equal(lab[labels == 2], torch.full_like(lab[labels == 2], 2))  # the stray columns go to channel 2
    assert torch.equal(lab[inside & (labels != 2)], rig[inside & (labels != 2)])  # the rest stays, the cut part too
    assert torch.allclose(voted.sum(1), soft.sum(1))  # a partition of unity still
    assert torch.equal(voted.sort(1).values, soft.sort(1).values)  # two channels' weights traded places: the soft values stay
    assert torch.equal(voted[:, :, ~inside], soft[:, :, ~inside])  # the background is not touched
    spill = labels.clone()
    spill[labels == 3] = 2  # channel 2 holds all of parts 2 and 3: its home is one of them, the other region has no home
    spread = procedure.one_hot(spill.clamp_min(0)[None], 5) * inside
    assert torch.equal(refinement.region_vote(bind, spread), spread)  # ... and keeps its labels
    both = refinement.region_vote(torch.cat([bind, bind]), torch.cat([soft, spread]))  # batched alike
    assert torch.equal(both[:1], voted) and torch.equal(both[1:], spread)


def test_a_voting_rig_votes_only_where_no_colour_holds_three_of_its_channels():
    labels = torch.full((12, 20), -1)
    for k in range(4):
        labels[2:10, 5 * k:5 * k + 5] = k
    own = torch.tensor([[0.8, 0.2, 0.2], [0.2, 0.7, 0.2], [0.2, 0.2, 0.9], [0.9, 0.8, 0.2]])
    shirt = torch.tensor([[0.8, 0.2, 0.2], [0.2, 0.2, 0.9], [0.2, 0.2, 0.9], [0.2, 0.2, 0.9]])  # one garment over parts 1-3
    cuffs = labels.clone()  # each part's last 40 % another hue: a part of two colours (not flat paint) still votes
    for k in range(4):
        cuffs[2:10, 5 * k + 3:5 * k + 5] = 4 + k
    two = torch.cat([own, torch.tensor([[0.2, 0.8, 0.8], [0.9, 0.9, 0.2], [0.9, 0.4, 0.9], [0.3, 0.3, 0.3]])])
    binds = torch.cat([_painted(own, labels)[0], _painted(shirt, labels)[0], _painted(two, cuffs)[0]])  # (3, 4, 12, 20)
    rig_labels = labels.clone()
    rig_labels[2:10, 10:12] = 1  # a boundary short of the colour boundary
    fixed = procedure.one_hot(rig_labels.clamp_min(0)[None], 4).expand(3, -1, -1, -1) * (labels >= 0)

    class Fixed(torch.nn.Module):  # Network A's output, fixed
        config = dataclasses.make_dataclass("C", [("segments", float, 0.0)])()

        def forward(self, bind):
            return fixed[: len(bind)]

    for vote in (True, False):
        rig = RigModel(recipes.TrainConfig(m=4, size=16, a_band=0, a_vote=vote).resolved()).eval()
        rig.net_a = Fixed()
        with torch.no_grad():
            w = rig.attachment_weights(binds)
        moved = (w.argmax(1) != fixed.argmax(1)).flatten(1).sum(1)
        assert moved[:2].tolist() == ([16, 0] if vote else [0, 0])  # the parts' paint votes its two stray columns; the shirt not
        if vote:  # parts of two hues vote too, though the colour events do not run there (not flat)
            assert refinement.votes(binds, fixed).tolist() == [True, False, True]
            assert torch.equal(w[2:], refinement.region_vote(binds[2:], fixed[2:]))
            assert not refinement.colour_names_parts(binds[2:], fixed[2:])["names_parts"][0]
        assert torch.equal(rig.net_a(binds), fixed) and torch.equal(rig.train().attachment_weights(binds), fixed)  # training reads
        rig.eval()  # Network A's own


@pytest.mark.parametrize("case", ["events", "vote only", "not named"])
def test_a_per_character_run_runs_its_colour_events_only_where_its_colours_name_the_rig_s_parts(tmp_path, monkeypatch, case):
    names_parts, events_change = case != "not named", case == "events"
    order = []
    monkeypatch.setattr(grouping, "after_training", lambda *a, **k: order.append("motion") or {"motion_kept": False})

    def colour(rig, cfg, batch_stack, first, time_left=None, say=None):  # the wiring only (the events are tested on their own)
        order.append("colour")
        if not events_change:
            return {"final_splits": [], "final_recuts": [], "final_rounds": 1}
        with torch.no_grad():
            rig.net_a.weights_out.bias[0] += 3.0
        return {"final_splits": [(1, 0)], "final_recuts": [], "final_rounds": 1}

    def gate(bind, weights):
        order.append("gate")
        assert bind.shape[0] == 1 and weights.shape[:2] == (1, cfg.m)  # one sample of the one character
        return {"channels_per_colour": torch.tensor([1 if names_parts else 4]), "hue_spread": torch.tensor([0.001]),
                "names_parts": torch.tensor([names_parts])}

    monkeypatch.setattr(refinement, "after_training", colour)
    monkeypatch.setattr(refinement, "colour_names_parts", gate)
    monkeypatch.setattr(refinement, "votes", lambda bind, weights: torch.tensor([names_parts] * len(bind)))  # the rig's vote
    monkeypatch.setattr(refinement, "FILE_B_STEPS", 3)
    data = tmp_path / "one.npz"
    characters.make_dataset_a(data, 10, characters.CharacterConfig(size=16, n=2), quiet=True, same_character=True)
    base = {k: v for k, v in SMALL.items() if k not in ("size", "n")}
    cfg = recipes.TrainConfig(data=str(data), epochs=2, test_fraction=0.2, **{**base, "events": {}, "a_vote": case != "events"})
    assert cfg.resolved().events.splits > 0 and cfg.resolved().events.motion == 1  # the recipe's on a file
    res = training.train(cfg, tmp_path / "run", quiet=True)
    assert order == ["motion", "gate"] + ["colour"] * names_parts  # the motion event first, then the gate, then the events
    last = json.loads((tmp_path / "run" / "history.jsonl").read_text().splitlines()[-1])
    assert last["colour_names_parts"] is names_parts and last["channels_per_colour"] == (1 if names_parts else 4)
    assert last["final_splits"] == ([[1, 0]] if events_change else []) and last.get("votes") == (None if case == "events" else names_parts)
    ck = torch.load(tmp_path / "run" / "checkpoints" / "last.pt", weights_only=False)
    trained = ck["model"]["net_a.weights_out.bias"][0]
    kept_bias = res["rig"].net_a.weights_out.bias[0].detach()
    b_moved = any(not torch.equal(v, ck["model"][k]) for k, v in res["rig"].state_dict().items() if k.startswith("net_b."))
    if names_parts:  # the events' Network A (or the vote's weights), and Network B refitted for its labels
        assert ck["kept"]["from"] == "events after training" and torch.allclose(kept_bias, trained + 3.0 * events_change)
        assert last["colour_b_steps"] == 3 and b_moved
    else:
        assert ck["kept"]["from"] == "last step" and torch.equal(kept_bias, trained) and not b_moved
        assert "colour_b_steps" not in last
