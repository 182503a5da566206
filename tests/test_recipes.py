import json

import pytest
import torch

from deeprig_lite import recipes
from deeprig_lite.model import RigModel
from deeprig_lite.recipes import Events, Reseeding, TrainConfig


def test_recipes_fill_only_what_was_not_given():
    assert TrainConfig(recipe="parts").resolved().reseed.every == 50
    assert TrainConfig(recipe="parts", reseed=Reseeding(every=0)).resolved().reseed.every == 0  # an explicit 0 is kept ...
    assert TrainConfig(recipe="parts", reseed=Reseeding(every=0)).resolved().reseed.teach == 10  # ... and the group's others filled
    thesis = TrainConfig(recipe="thesis").resolved()
    assert (thesis.lr, thesis.b_design, thesis.reseed.every, thesis.events.splits) == (2.2e-4, "regress", 0, 0)
    assert TrainConfig(recipe="thesis", lr=1e-3).resolved().lr == 1e-3
    # re-seeding ends at 80 % of a streamed run, at half of a run on one character's file, where it is told
    assert [TrainConfig(recipe="parts", data=d, reseed=Reseeding(until=u)).resolved().reseed.until
            for d, u in ((None, None), ("x.npz", None), ("x.npz", 0.9))] == [0.8, 0.5, 0.9]
    # on a file: the recipe's values for files, the rest of the recipe as in the stream
    on_file = TrainConfig(recipe="parts", data="x.npz").resolved()
    assert (on_file.small_size, on_file.ema, on_file.reseed.source, on_file.reseed.teach) == (0, 0.0, "blame", 0)
    assert (on_file.events.motion, on_file.events.splits, on_file.events.recuts) == (1, 3, 12)  # the motion event, then the
    # colour events (judged by the character's motion: training.train)
    assert (on_file.b_read_size, on_file.a_band, on_file.reseed.every, on_file.composite) == (32, 4, 50, "normalized")
    parts = TrainConfig(recipe="parts").resolved()
    assert (parts.events.splits, parts.events.recuts, parts.events.weak_share, parts.events.merge_ratio) == (3, 12, 0.03, 1.5)
    assert TrainConfig().resolved() == parts and recipes.DEFAULT_RECIPE == "parts"
    with pytest.raises(ValueError, match="call resolved"):
        TrainConfig().validate()
    with pytest.raises(ValueError, match="unknown recipe 'fast'"):
        TrainConfig(recipe="fast").resolved()


def test_a_config_and_its_groups_come_back_from_json():
    cfg = TrainConfig(recipe="parts", m=9, reseed=Reseeding(every=7), events=Events(recuts=0)).resolved()
    again = TrainConfig.from_dict({**json.loads(json.dumps(cfg.to_dict())), "world_size": 2})  # a run's config.json
    assert again == cfg and isinstance(again.reseed, Reseeding) and again.reseed.every == 7 and again.events.recuts == 0
    assert TrainConfig(reseed={"every": 3}).reseed == Reseeding(every=3)  # a group may be given as a dict


@pytest.mark.parametrize("change, msg", [
    (dict(composite="over"), "composite must be one of"),
    (dict(regularizer="l1"), "regularizer must be one of"),
    (dict(lr=0.0), "lr must be a positive number"),
    (dict(m=0), "m must be >= 1"),
    (dict(b_read_size=8), "b_read_size must be 0 or >= 16"),
    (dict(a_band=-1), r"a_band .* must be >= 0"),
    (dict(a_segments=-1.0), r"a_segments .* must be >= 0"),
    (dict(ema=1.0), r"ema \(a decay per step\) must be in"),
    (dict(small_size=8, small_until=0.5), "small_size must be >= 16"),
    (dict(reseed=Reseeding(teach=-1)), "reseed.teach must be >= 0"),
    (dict(reseed=Reseeding(until=1.5)), r"reseed.until must be in \(0, 1\]"),
    (dict(reseed=Reseeding(source="colour")), "reseed.source must be 'blame' or 'gain'"),
    (dict(reseed=Reseeding(trial=1.0)), r"reseed.trial must be in \[0, 1\)"),
    (dict(events=Events(splits=-1)), "events.splits and events.recuts must be >= 0"),
    (dict(events=Events(weak_share=0.6)), r"events.weak_share \(a share of the pixels\) must be in"),
    (dict(events=Events(merge_ratio=-1.0)), r"events.merge_ratio \(a ratio of two colour contrasts\) must be >= 0"),
    (dict(events=Events(motion=1)), "events.motion regroups one character's weights by its poses: it needs a dataset file"),
    (dict(data="x.npz", events=Events(motion=2)), r"events.motion \(the motion event\) must be 0 or 1"),
])
def test_bad_values_are_clear_errors(change, msg):
    with pytest.raises(ValueError, match=msg):
        TrainConfig(**change).resolved()


def test_the_parts_recipe_normalizes_overlaps_and_opaque_images_fall_back_to_the_sum():
    assert TrainConfig(recipe="parts").resolved().composite == "normalized"
    assert TrainConfig(recipe="thesis").resolved().composite == "sum"
    cfg = TrainConfig(recipe="parts").resolved()
    assert RigModel(cfg, in_channels=4).composite == "normalized"
    with pytest.warns(UserWarning, match="opaque"):
        rig = RigModel(cfg, in_channels=3)
    assert rig.composite == "sum"
    stack = torch.rand(1, 5, 3, 32, 32)
    with torch.no_grad():
        assert rig.procedure(stack).output.shape == (1, 4, 3, 32, 32)


def test_the_ladder_climbs_from_the_thesis_recipe_to_ours_one_addition_at_a_time():
    from dataclasses import asdict

    from deeprig_lite import recipes

    rungs = recipes.ladder(size=32, max_minutes=1.0, seed=3)
    assert [n for n, _ in rungs] == [n for n, _ in recipes.LADDER]
    assert rungs[0][1] == TrainConfig(recipe="thesis", size=32, max_minutes=1.0, seed=3).resolved()
    parts = asdict(TrainConfig(recipe="parts", size=32, max_minutes=1.0, seed=3).resolved())
    assert {**asdict(rungs[-1][1]), "recipe": "parts"} == parts
    for (_, before), (name, after), (_, add) in zip(rungs, rungs[1:], recipes.LADDER[1:]):  # each rung changes what it names
        a, b = asdict(before), asdict(after)
        changed = {k for k in b if a[k] != b[k]}
        assert changed == set(add), (name, changed)
