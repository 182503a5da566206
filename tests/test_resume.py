"""`train --resume` for every way a run ends: a larger budget continues to the run that budget would have made, bit for
bit, in both regimes with the events after training on; a finished run resumed with its own budget keeps what its end
made; the demo run twice reuses its run."""

import json

import pytest
import torch

from deeprig_lite import characters, cli, demo, grouping, recipes, refinement, runs, training
from deeprig_lite.recipes import TrainConfig

from helpers import SMALL, losses

TIMES = ("seconds", "events_seconds", "motion_seconds")


def history(run) -> list:
    """A run's history.jsonl without its clock readings."""
    return [{k: v for k, v in json.loads(line).items() if k not in TIMES} for line in (run / "history.jsonl").read_text().splitlines()]


def assert_same_run(a, b):
    ra, rb = runs.load_run(a)[0].state_dict(), runs.load_run(b)[0].state_dict()
    assert ra.keys() == rb.keys()
    for k in ra:
        assert torch.equal(ra[k], rb[k]), k
    assert losses(a) == losses(b)
    assert history(a) == history(b)
    ca, cb = (torch.load(r / "checkpoints" / "last.pt", weights_only=False) for r in (a, b))
    assert ca["kept"]["from"] == cb["kept"]["from"] and ca["step"] == cb["step"]


def stream_config(**budget):
    # the size curriculum to half the run, re-seeding with split trials from half the run to 0.75 of it, the moving average
    # after it, and the colour events after training: every schedule that follows the run's progress
    return TrainConfig(**{**SMALL, "size": 32, "m": 6, "small_size": 16, "small_until": 0.5, "ema": 0.9,
                                  "reseed": dict(every=2, until=0.75, trial=0.5, trial_from=0.5, share=0.2),
                                  "events": dict(splits=2, recuts=2), "a_band": 2, **budget})


@pytest.fixture
def small_events(monkeypatch):
    monkeypatch.setattr(refinement, "BATCHES", 2)
    monkeypatch.setattr(refinement, "TEACH_STEPS", 5)
    monkeypatch.setattr(refinement, "ROUNDS", 2)
    for name, value in (("SAMPLES", 4), ("CHECK_SAMPLES", 2), ("TEACH_STEPS", 10), ("STEPS", 2)):
        monkeypatch.setattr(grouping, name, value)
    judge, calls = grouping.motion_fit, []

    def kept(*a, **k):  # the motion event keeps: of its two fits (the rig's labels, then the regrouped ones) the second wins
        calls.append(1)
        return judge(*a, **k) * (1.0 if len(calls) % 2 else 0.5)
    monkeypatch.setattr(grouping, "motion_fit", kept)


def test_a_stream_run_resumed_to_a_larger_step_budget_is_the_straight_run(tmp_path, small_events):
    training.train(stream_config(max_steps=12), tmp_path / "straight", quiet=True)
    training.train(stream_config(max_steps=6), tmp_path / "resumed", quiet=True)
    branches = sorted(p.name for p in (tmp_path / "resumed" / "checkpoints").glob("branch-*.pt"))
    assert branches == ["branch-0000003.pt", "branch-0000005.pt"]  # 0.5 of 6 steps at step 3, 0.75 at step 5
    res = training.train(stream_config(max_steps=12), tmp_path / "resumed", resume=True, quiet=True)
    assert res["step"] == 12 and res["stopped"] == "max_steps=12 reached"
    assert_same_run(tmp_path / "resumed", tmp_path / "straight")
    assert any("final_splits" in h for h in history(tmp_path / "straight"))  # the events ran at the end of both


def test_a_per_character_run_resumed_to_a_larger_step_budget_is_the_straight_run(tmp_path, small_events):
    data = tmp_path / "one.npz"
    characters.make_dataset_a(data, 10, characters.CharacterConfig(size=16, n=2, paint="mono"), quiet=True, same_character=True)
    base = {k: v for k, v in SMALL.items() if k not in ("size", "n")}

    def cfg(steps):  # re-seeding to half the run; after training the motion event (kept: `small_events`)
        return recipes.TrainConfig(data=str(data), max_steps=steps, test_fraction=0.2,
                                   **{**base, "reseed": dict(every=2, until=0.5, share=0.2), "a_segments": 5.0, "a_band": 2,
                                      "events": dict(splits=0, recuts=0, motion=1)})

    training.train(cfg(12), tmp_path / "straight", quiet=True)
    training.train(cfg(6), tmp_path / "resumed", quiet=True)
    training.train(cfg(12), tmp_path / "resumed", resume=True, quiet=True)
    assert_same_run(tmp_path / "resumed", tmp_path / "straight")
    assert runs.load_run(tmp_path / "straight")[0].net_a.config.segments == 0  # the motion event's rig, in both
    assert torch.load(tmp_path / "straight" / "checkpoints" / "last.pt", weights_only=False)["kept"]["from"] == "motion relabelling"


def test_a_finished_run_resumed_with_its_own_budget_keeps_what_its_end_made(tmp_path, small_events, monkeypatch):
    first = training.train(stream_config(max_steps=6), tmp_path / "run", quiet=True)
    before = (history(tmp_path / "run"), losses(tmp_path / "run"))
    assert "train_loss" not in before[0][-1]  # the kept rig's closing record
    monkeypatch.setattr(refinement, "after_training", lambda *a, **k: pytest.fail("the events ran again"))
    again = training.train(stream_config(max_steps=6), tmp_path / "run", resume=True, quiet=True)
    assert (history(tmp_path / "run"), losses(tmp_path / "run")) == before
    assert again["step"] == 6 and again["stopped"] == first["stopped"]
    for k, v in first["rig"].state_dict().items():
        assert torch.equal(again["rig"].state_dict()[k], v), k


def test_train_resume_on_the_command_line_after_a_step_budget(tmp_path, small_events, capsys):
    args = ["train", "--stream", "--out", str(tmp_path / "run"), "--size", "16", "--m", "4", "--n", "2", "--batch-size", "4",
            "--steps-per-epoch", "2", "--quiet"]
    assert cli.main([*args, "--max-steps", "3"]) == 0
    assert cli.main([*args, "--max-steps", "6", "--resume"]) == 0
    assert "max_steps=6 reached after 6 steps" in capsys.readouterr().out.splitlines()[-1]
    assert [e["step"] for e in losses(tmp_path / "run")] == list(range(1, 7))
    assert json.loads((tmp_path / "run" / "config.json").read_text())["processes"] == 1  # the stream trains on one (auto)


def test_train_s_processes_must_split_a_step_s_samples(tmp_path, capsys):
    args = ["train", "--stream", "--out", str(tmp_path / "run"), "--size", "16", "--batch-size", "4", "--max-steps", "1", "--quiet"]
    assert cli.main([*args, "--processes", "3"]) == 2
    assert "processes must be >= 1 and divide batch_size (4), got 3" in capsys.readouterr().err


def test_train_start_on_the_command_line_says_what_is_wrong(tmp_path, capsys):
    args = ["train", "--out", str(tmp_path / "run"), "--size", "16", "--m", "4", "--n", "2", "--batch-size", "4",
            "--max-steps", "1", "--quiet"]
    assert cli.main([*args, "--stream", "--start", str(tmp_path)]) == 2
    assert "start (a run whose rig starts this one) needs a dataset file" in capsys.readouterr().err
    one = tmp_path / "one.npz"
    characters.make_dataset_a(one, 4, characters.CharacterConfig(size=16, n=2), seed=0, quiet=True, same_character=True)
    assert cli.main([*args, "--data", str(one), "--start", str(tmp_path / "nowhere"), "--processes", "1"]) == 2
    assert "start: no trained run in" in capsys.readouterr().err and not (tmp_path / "run" / "checkpoints").exists()


def test_a_time_budget_counts_the_time_already_trained(tmp_path):
    cfg = recipes.TrainConfig(max_minutes=0.05, **{**SMALL, "events": dict(splits=0, recuts=0)})
    training.train(cfg, tmp_path / "run", quiet=True)
    steps = len(losses(tmp_path / "run"))
    res = training.train(cfg, tmp_path / "run", resume=True, quiet=True)  # the same 3 s: spent
    assert len(losses(tmp_path / "run")) == steps and res["stopped"] == "max_minutes=0.05 reached"
    more = training.train(recipes.TrainConfig(**{**cfg.to_dict(), "max_minutes": 0.1}), tmp_path / "run", resume=True, quiet=True)
    assert more["step"] > steps and json.loads((tmp_path / "run" / "history.jsonl").read_text().splitlines()[-1])["seconds"] < 6.5


def test_the_demo_run_twice_reuses_its_run(tmp_path, small_events, monkeypatch):
    monkeypatch.setattr(recipes, "TrainConfig", lambda **kw: stream_config(n=4, **{k: kw[k] for k in ("max_minutes", "max_steps", "seed")}))
    out = tmp_path / "demo"
    first = demo.run_demo(out, minutes=5, max_steps=4, held_out=2, poses=1, size=32, quiet=True)
    steps = losses(out / "run")
    second = demo.run_demo(out, minutes=5, max_steps=4, held_out=2, poses=1, size=32, quiet=True)
    timeless = lambda r: {k: v for k, v in r["learned"].items() if k != "seconds_per_character"}
    assert losses(out / "run") == steps and timeless(second) == timeless(first)
    third = demo.run_demo(out, minutes=5, max_steps=8, held_out=2, poses=1, size=32, quiet=True)  # a larger budget trains on
    assert third["run"]["steps"] == 8 and losses(out / "run")[:2] == steps[:2]  # from where 0.5 of 4 steps parts from 0.5 of 8
