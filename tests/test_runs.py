import json

import pytest
import torch

from deeprig_lite import characters, metrics, recipes, refinement, runs, training

from helpers import SMALL


def test_corrupt_and_mismatched_checkpoints_are_clear_errors(tmp_path):
    run = tmp_path / "r"
    training.train(recipes.TrainConfig(epochs=1, **SMALL), run, quiet=True)
    with pytest.raises(runs.TrainingError, match="another configuration: m=4 there, 5 now"):
        training.train(recipes.TrainConfig(epochs=2, **{**SMALL, "m": 5}), run, resume=True, quiet=True)
    (run / "checkpoints/last.pt").write_bytes(b"garbage")
    with pytest.raises(runs.TrainingError, match="unreadable"):
        training.train(recipes.TrainConfig(epochs=2, **SMALL), run, resume=True, quiet=True)
    with pytest.raises(runs.TrainingError, match="unreadable"):
        runs.load_run(run)
    with pytest.raises(FileNotFoundError, match="not a run directory"):
        runs.load_run(tmp_path)


def test_fixed_dataset_split_and_load_run(tmp_path):
    data = tmp_path / "a.npz"
    characters.make_dataset_a(data, 10, characters.CharacterConfig(size=16, n=2), quiet=True)
    cfg = recipes.TrainConfig(data=str(data), epochs=2, test_fraction=0.2, **{k: v for k, v in SMALL.items() if k not in ("size", "n")})
    res = training.train(cfg, tmp_path / "run", quiet=True)
    assert res["step"] == 2 * 2  # 8 training samples, batch 4
    rig, c = runs.load_run(tmp_path / "run")
    assert c.size == 16 and c.n == 2 and not rig.training and c.reseed.source == "blame"  # (the recipe's on a file)


def _one_split(rig, cfg, batch_stack, first, time_left=None, say=None) -> dict:
    """A stand-in for `refinement.after_training` whose split always happens (whether a real split is kept depends on the
    draw of a tiny run): channel 3 restarts as a copy of channel 0 in Network A's output layer."""
    with torch.no_grad():
        rig.net_a.weights_out.weight[3] = rig.net_a.weights_out.weight[0] + 0.1
        rig.net_a.weights_out.bias[3] = rig.net_a.weights_out.bias[0]
    return {"final_splits": [(3, 0)], "final_recuts": [], "final_rounds": 1}


def test_a_checkpoint_names_the_one_model_a_run_keeps(tmp_path, monkeypatch):
    held = characters.generate(3, characters.CharacterConfig(size=16, n=2), seed=4)
    cases = {"last step": dict(ema=0.0), "moving average": dict(ema=0.9, reseed=dict(every=0)),
             "events after training": dict(ema=0.9, reseed=dict(every=0), events=dict(splits=3, recuts=0))}
    for want, change in cases.items():
        if want == "events after training":
            monkeypatch.setattr(refinement, "after_training", _one_split)
        res = training.train(recipes.TrainConfig(epochs=2, **{**SMALL, **change}), tmp_path / want, quiet=True)
        ck = torch.load(tmp_path / want / "checkpoints" / "last.pt", weights_only=False)
        state, source = runs.kept(ck)
        assert source == want == ck["kept"]["from"]
        if want == "last step":
            assert all(torch.equal(v, ck["model"][k]) for k, v in state.items())
        else:  # the kept rig is not the rig training left (which a resume continues)
            assert any(not torch.equal(v, ck["model"][k]) for k, v in state.items())
        loaded, _ = runs.load_run(tmp_path / want)
        torch.testing.assert_close(metrics.learned_weights(loaded, held["bind"]), metrics.learned_weights(res["rig"].eval(), held["bind"]))


def test_runs_of_older_deeprig_lite_load_their_rig_but_do_not_resume(tmp_path):
    res = training.train(recipes.TrainConfig(epochs=1, **{**SMALL, "ema": 0.5, "reseed": dict(every=0)}), tmp_path / "run", quiet=True)
    run = tmp_path / "run"
    ck = torch.load(run / "checkpoints" / "last.pt", weights_only=False)
    # the layout of the checkpoints and config.json before the groups: flat names, three models and Network A's `active`
    old = {"model": {**ck["model"], "net_a.active": torch.ones(4, dtype=torch.bool)}, "optimizer": ck["optimizer"], "step": ck["step"],
           "config": ck["config"], "history": ck["history"], "ema_model": ck["kept"]["state"], "final_model": None}
    torch.save(old, run / "checkpoints" / "last.pt")
    cfg = json.loads((run / "config.json").read_text())
    flat = {k: v for k, v in cfg.items() if k not in ("reseed", "events")}
    flat.update(reseed_every=0, reseed_share=0.01, reseed_until=0.8, reseed_source="colour", reseed_teach=0, split_trial=0.0,
                split_trial_from=0.0, split_undo="event", final_splits=0, final_recuts=0, final_weak_share=0.0, final_merge_ratio=0.0,
                a_width=16, sharpen=0.0)
    (run / "config.json").write_text(json.dumps(flat))
    rig, c = runs.load_run(run)
    assert c.reseed.every == 0 and c.events.splits == 0 and c.ema == 0.5
    for k, v in res["rig"].state_dict().items():  # the moving average, as the old checkpoint kept it
        assert torch.equal(rig.state_dict()[k], v), k
    with pytest.raises(runs.TrainingError, match="older deeprig-lite: its rig loads"):
        training.train(recipes.TrainConfig(epochs=2, **{**SMALL, "ema": 0.5, "reseed": dict(every=0)}), run, resume=True, quiet=True)
    for events, motion in ((dict(motion=4, clusters=1), 1), (dict(motion=0, clusters=1), 1), (dict(motion=4), 1), (dict(clusters=0), 0)):
        (run / "config.json").write_text(json.dumps({**cfg, "events": {**cfg["events"], **events}}))  # the motion event's retired
        assert runs.read_config(run).events.motion == motion  # stages (EM rounds, the last stage's switch): today's event
    (run / "config.json").write_text(json.dumps({**flat, "a_width": 32}))  # an option that changed the networks' shapes
    with pytest.raises(runs.TrainingError, match="a_width.*retired.*ba7c9b3"):
        runs.load_run(run)
