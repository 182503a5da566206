import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from deeprig_lite import characters, dataset, metrics, networks, procedure, recipes, runs, training, viz
from deeprig_lite.model import RigModel

from helpers import ROOT, SMALL, benchmark, losses

RUN = """
import sys, deeprig_lite
from deeprig_lite import recipes, training
cfg = recipes.TrainConfig(epochs=4, seed=3, **{small})
training.train(cfg, sys.argv[1], resume=len(sys.argv) > 2, quiet=True)
"""


def test_run_directory_contents_and_history(tmp_path):
    cfg = recipes.TrainConfig(epochs=2, **{**SMALL, "snapshot": True})
    res = training.train(cfg, tmp_path / "run", quiet=True)
    run = tmp_path / "run"
    for f in ("config.json", "history.jsonl", "steps.jsonl", "loss.png", "checkpoints/last.pt", "snapshots/epoch_0002.png"):
        assert (run / f).exists(), f
    hist = [json.loads(x) for x in (run / "history.jsonl").read_text().splitlines()]
    assert [h["epoch"] for h in hist] == [1, 2] and hist[-1]["step"] == 8 == res["step"]
    for key in ("train_loss", "test_loss", "collapse", "channels_2pct", "seconds", "part_miou"):
        assert key in hist[-1]
    assert json.loads((run / "config.json").read_text())["recipe"] == recipes.DEFAULT_RECIPE
    with pytest.raises(runs.TrainingError, match="already holds a run"):
        training.train(cfg, run, quiet=True)


def test_the_loss_plot_and_snapshots_are_drawn_at_most_every_plot_every_s_and_at_the_end(tmp_path, monkeypatch):
    drawn = []
    monkeypatch.setattr(viz, "plot_history", lambda history, path: drawn.append(len(history)))
    monkeypatch.setattr(training, "PLOT_EVERY_S", 1e9)
    training.train(recipes.TrainConfig(epochs=3, **{**SMALL, "snapshot": True}), tmp_path / "slow", quiet=True)
    assert drawn == [1, 3]  # the first epoch, then the run's end
    assert sorted(p.name for p in (tmp_path / "slow" / "snapshots").iterdir()) == ["epoch_0001.png", "epoch_0003.png"]
    drawn.clear()
    monkeypatch.setattr(training, "PLOT_EVERY_S", 0.0)
    training.train(recipes.TrainConfig(epochs=3, **{**SMALL, "snapshot": True}), tmp_path / "every", quiet=True)
    assert drawn == [1, 2, 3]
    assert len(list((tmp_path / "every" / "snapshots").iterdir())) == 3


def test_a_run_with_a_time_budget_evaluates_at_most_every_eval_every_s_and_trains_alike(tmp_path, monkeypatch):
    # a time budget (the benchmark, `train --minutes`) skips the evaluation of epochs ending within EVAL_EVERY_S of the last
    # one (it is ~9 % of a per-character loop); the first and the last epoch are always evaluated, and training is unchanged
    cfg = recipes.TrainConfig(epochs=4, max_minutes=60.0, **SMALL)
    monkeypatch.setattr(training, "EVAL_EVERY_S", 1e9)
    sparse = training.train(cfg, tmp_path / "sparse", quiet=True)
    monkeypatch.setattr(training, "EVAL_EVERY_S", 0.0)
    every = training.train(cfg, tmp_path / "every", quiet=True)
    assert [h["epoch"] for h in every["history"] if "train_loss" in h] == [1, 2, 3, 4]
    assert [h["epoch"] for h in sparse["history"] if "train_loss" in h] == [1, 4]
    assert sparse["step"] == every["step"] == 16
    for a, b in zip(sparse["rig"].state_dict().values(), every["rig"].state_dict().values(), strict=True):
        assert torch.equal(a, b)
    last = [h for h in sparse["history"] if "train_loss" in h][-1]  # the mean loss of all the steps since the first record
    assert last["train_loss"] == pytest.approx(np.mean([h["train_loss"] for h in every["history"] if h.get("epoch", 0) > 1]))
    assert last["test_loss"] == pytest.approx([h for h in every["history"] if "train_loss" in h][-1]["test_loss"])
    # without a time budget, every epoch is evaluated whatever EVAL_EVERY_S says
    monkeypatch.setattr(training, "EVAL_EVERY_S", 1e9)
    epochs = training.train(recipes.TrainConfig(epochs=3, **SMALL), tmp_path / "epochs", quiet=True)
    assert [h["epoch"] for h in epochs["history"] if "train_loss" in h] == [1, 2, 3]


def test_the_test_sets_superpixels_are_found_once_per_run(tmp_path, monkeypatch):
    calls = []
    real = networks.bind_segments
    monkeypatch.setattr(networks, "bind_segments", lambda bind, scale=5.0: calls.append(bind.shape[0]) or real(bind, scale))
    cfg = recipes.TrainConfig(epochs=3, a_segments=5.0, prefetch=False, **{**SMALL, "test_samples": 3})
    res = training.train(cfg, tmp_path / "run", quiet=True)
    assert calls.count(3) == 1 and calls.count(4) == res["step"]  # the 3 test characters once; every training batch of 4


def test_killed_and_resumed_run_reproduces_the_samelosses(tmp_path):
    script = RUN.format(small=repr(SMALL))
    env = {**os.environ, "DEEPRIG_THREADS": "1"}
    full = tmp_path / "full"
    subprocess.run([sys.executable, "-c", script, str(full)], check=True, env=env, cwd=ROOT)
    killed = tmp_path / "killed"
    p = subprocess.Popen([sys.executable, "-c", script, str(killed)], env=env, cwd=ROOT)
    deadline = time.time() + 120
    while time.time() < deadline:
        log = killed / "steps.jsonl"
        if log.exists() and len(log.read_text().splitlines()) >= 7:  # mid-epoch 2 (4 steps per epoch)
            break
        time.sleep(0.02)
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert len(losses(killed)) < 16, "the run finished before it was killed"
    subprocess.run([sys.executable, "-c", script, str(killed), "--resume"], check=True, env=env, cwd=ROOT)
    a, b = losses(full), losses(killed)
    assert [x["step"] for x in b] == list(range(1, 17))
    assert [x["loss"] for x in a] == [x["loss"] for x in b]


def test_budgets_stop_cleanly_with_a_checkpoint(tmp_path):
    res = training.train(recipes.TrainConfig(epochs=50, max_steps=5, **SMALL), tmp_path / "a", quiet=True)
    assert res["step"] == 5 and "max_steps" in res["stopped"]
    assert torch.load(tmp_path / "a/checkpoints/last.pt", weights_only=False)["step"] == 5
    res = training.train(recipes.TrainConfig(epochs=10_000, max_minutes=0.02, **SMALL), tmp_path / "b", quiet=True)
    assert "max_minutes" in res["stopped"] and 0 < res["step"] < 40_000


def test_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
    run = tmp_path / "nan"
    real = RigModel.forward

    def poisoned(self, stack, *a, **k):
        loss, terms, out = real(self, stack, *a, **k)
        poisoned.calls += 1
        return (loss * float("nan") if poisoned.calls == 5 else loss), terms, out

    poisoned.calls = 0
    monkeypatch.setattr(RigModel, "forward", poisoned)
    with pytest.raises(runs.TrainingError, match="non-finite loss .* at step 5; the last good checkpoint \\(step 4\\)"):
        training.train(recipes.TrainConfig(epochs=3, **SMALL), run, quiet=True)
    assert torch.load(run / "checkpoints/last.pt", weights_only=False)["step"] == 4  # the epoch end


def test_staggered_training_locks_network_b_and_the_mask_head(tmp_path):
    cfg = recipes.TrainConfig(epochs=2, lock_b_epochs=1, lock_mask_epochs=2, mask=True, **SMALL)
    torch.manual_seed(cfg.seed)
    before = RigModel(recipes.TrainConfig(**{**SMALL, "mask": True, "seed": cfg.seed}).resolved())
    res = training.train(cfg, tmp_path / "s", quiet=True)
    rig = res["rig"]
    b_changed = any(not torch.equal(p, q) for p, q in zip(rig.net_b.parameters(), before.net_b.parameters()))
    assert b_changed  # unlocked in epoch 2
    for p, q in zip(rig.net_a.mask_parameters(), before.net_a.mask_parameters()):
        assert torch.equal(p, q)  # locked for both epochs
    assert any(not torch.equal(p, q) for p, q in zip(rig.net_a.weights_out.parameters(), before.net_a.weights_out.parameters()))


def test_network_b_is_frozen_during_its_locked_epochs(tmp_path):
    cfg = recipes.TrainConfig(epochs=1, lock_b_epochs=1, **SMALL)
    torch.manual_seed(cfg.seed)
    before = RigModel(cfg.resolved())
    rig = training.train(cfg, tmp_path / "f", quiet=True)["rig"]
    assert all(torch.equal(p, q) for p, q in zip(rig.net_b.parameters(), before.net_b.parameters()))


def test_collapse_metric():
    alpha = torch.ones(1, 8, 8)
    one = torch.zeros(1, 4, 8, 8)
    one[:, 2] = 1
    assert metrics.collapse_metrics(one, alpha) == {"collapse": 1.0, "channels_2pct": 1.0}
    even = torch.full((1, 4, 8, 8), 0.25)
    r = metrics.collapse_metrics(even, alpha)
    assert r["collapse"] == pytest.approx(0.25) and r["channels_2pct"] == 4


def _train_on_two_ranks(tmp_path, config: str, port: int, prelude: str = "", timeout: int = 300):
    """Train `TrainConfig(<config>)` under torch.distributed.run on two CPU ranks (after `prelude`, in each rank's process);
    returns the run directory and each rank's `(flat parameters of the rig kept, last step)`."""
    script = tmp_path / "ddp.py"
    script.write_text(f"""
import os, sys, time, torch, deeprig_lite
from deeprig_lite import recipes, refinement, training
{prelude}
res = training.train(recipes.TrainConfig({config}), sys.argv[1], quiet=True)
flat = torch.cat([p.detach().flatten() for p in res["rig"].parameters()])
torch.save((flat, res["step"]), sys.argv[1] + f"/params_{{os.environ['RANK']}}.pt")
""")
    out = tmp_path / "ddp"
    env = {**os.environ, "DEEPRIG_THREADS": "1"}
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", f"--master_port={port}",
                        str(script), str(out)], env=env, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, r.stderr[-2000:]
    return out, [torch.load(out / f"params_{rank}.pt") for rank in (0, 1)]


@pytest.mark.skipif(not torch.distributed.is_available(), reason="torch.distributed not built")
@pytest.mark.parametrize("options", [{}, {"reseed": {"every": 2, "share": 0.3, "source": "gain", "teach": 2}}],
                         ids=["plain", "taught-splits"])
def test_two_cpu_ranks_hold_identical_parameters(tmp_path, options):
    port = 29533 if not options else 29536  # (xdist may run the two cases at once)
    out, ((p0, _), (p1, _)) = _train_on_two_ranks(tmp_path, f"epochs=1, seed=1, **{SMALL!r}, **{options!r}", port=port)
    if options:  # the re-seeding happened, with its teaching
        assert any("reseeded" in line for line in open(out / "steps.jsonl"))
    assert torch.equal(p0, p1)
    assert json.loads((out / "config.json").read_text())["world_size"] == 2


@pytest.mark.skipif(not torch.distributed.is_available(), reason="torch.distributed not built")
def test_the_first_rank_runs_the_final_splits_and_the_other_ranks_take_its_rig(tmp_path):
    # the final splits change rank 0's rig (and note which ranks ran them): rank 1 must not run them, and must keep rank 0's rig
    diverge = """_final_splits = refinement.final_splits
def _diverging(rig, *args, **kwargs):
    open(sys.argv[1] + f"/splits_ran_on_{os.environ['RANK']}", "w").close()
    with torch.no_grad():
        rig.net_a.weights_out.bias[0] -= 50.0
    return _final_splits(rig, *args, **kwargs)
refinement.final_splits = _diverging"""
    out, ((p0, _), (p1, _)) = _train_on_two_ranks(tmp_path, f"epochs=1, seed=1, **{dict(SMALL, events=dict(splits=2, recuts=0))!r}",
                                                  port=29535, prelude=diverge)
    assert sorted(f.name for f in out.glob("splits_ran_on_*")) == ["splits_ran_on_0"]
    assert torch.equal(p0, p1)


@pytest.mark.skipif(not torch.distributed.is_available(), reason="torch.distributed not built")
def test_ranks_with_different_clocks_follow_one_schedule_under_a_time_budget(tmp_path):
    # rank 1's clock runs 3x fast: by its own progress it would stop re-seeding (a collective) while rank 0 still re-seeds
    fast_clock = """if os.environ["RANK"] == "1":
    real = time.perf_counter
    t0 = real()
    time.perf_counter = lambda: t0 + 3 * (real() - t0)"""
    _, ((p0, s0), (p1, s1)) = _train_on_two_ranks(
        tmp_path, f"epochs=10_000, seed=1, max_minutes=0.3, reseed=dict(every=2, until=0.5), ema=0.9, **{SMALL!r}", port=29534,
        prelude=fast_clock, timeout=120)
    assert s0 == s1 > 10 and torch.equal(p0, p1)  # the same steps, the same averaged rig


@pytest.mark.skipif(not torch.distributed.is_available(), reason="torch.distributed not built")
def test_processes_started_by_train_are_torchrun_s_ranks_and_return_the_kept_rig(tmp_path):
    # `processes=2` starts the two ranks itself: the same parameters as torchrun's two ranks with the same config
    config = dict(epochs=1, seed=1, **SMALL)
    _, ((p0, s0), _) = _train_on_two_ranks(tmp_path, f"**{config!r}", port=29537)
    r = training.train(recipes.TrainConfig(**config, processes=2, threads=1), tmp_path / "spawned", quiet=True)
    flat = torch.cat([p.detach().flatten() for p in r["rig"].parameters()])
    assert r["step"] == s0 == 4 and torch.equal(flat, p0)
    saved = json.loads((tmp_path / "spawned" / "config.json").read_text())
    assert saved["world_size"] == 2 and saved["processes"] == 2
    assert [h["step"] for h in r["history"]] == [4] and r["stopped"] == "done"
    assert not r["rig"].training  # the kept rig, read back from the run's checkpoint, as `runs.load_run` gives it


def test_a_step_s_samples_are_split_between_the_processes():
    cfg = recipes.TrainConfig(**SMALL).resolved()
    one, half = training.Batches(cfg), training.Batches(cfg, rank=1, world=2)
    assert one.batch(0)["bind"].shape[0] == 4 and half.batch(0)["bind"].shape[0] == 2
    assert not torch.equal(half.batch(0)["bind"], training.Batches(cfg, rank=0, world=2).batch(0)["bind"])  # each its own draw
    with pytest.raises(ValueError, match="batch_size 4 does not split over 3 processes"):
        training.Batches(cfg, rank=0, world=3)
    with pytest.raises(ValueError, match="processes must be >= 1 and divide batch_size"):
        recipes.TrainConfig(**SMALL, processes=3).resolved()


@pytest.mark.skipif(not torch.distributed.is_available(), reason="torch.distributed not built")
def test_a_process_that_fails_stops_the_others_and_is_named(tmp_path):
    # a file of 2 samples, 1 held out: rank 1 has no training sample and fails; rank 0 would wait for it for ever
    f = tmp_path / "two.npz"
    characters.make_dataset_a(f, 2, characters.CharacterConfig(size=16, n=2), seed=0, quiet=True)
    t0 = time.perf_counter()
    with pytest.raises(runs.TrainingError, match="training process 1 of 2 failed"):
        training.train(recipes.TrainConfig(**{**SMALL, "data": str(f), "test_fraction": 0.5}, processes=2, threads=1),
                       tmp_path / "run", quiet=True)
    assert time.perf_counter() - t0 < 120


def test_auto_processes_are_two_for_one_character_s_file_on_two_cores_where_nobody_chose_the_threads(tmp_path, monkeypatch):
    from deeprig_lite import config

    one, many = tmp_path / "one.npz", tmp_path / "many.npz"
    characters.make_dataset_a(one, 6, characters.CharacterConfig(size=16, n=2), seed=0, quiet=True, same_character=True)
    characters.make_dataset_a(many, 6, characters.CharacterConfig(size=16, n=2), seed=0, quiet=True)
    monkeypatch.delenv("DEEPRIG_THREADS", raising=False)
    monkeypatch.setattr(config, "available_cores", lambda: 2)
    auto = lambda **kw: training.auto_processes(recipes.TrainConfig(**{**SMALL, "processes": None, **kw}).resolved())  # noqa: E731
    assert auto(data=str(one)) == 2
    assert auto(data=str(many)) == 1 and auto() == 1  # several characters, the stream: one process
    assert auto(data=str(one), threads=1) == 1 and auto(data=str(one), batch_size=3) == 1
    monkeypatch.setenv("DEEPRIG_THREADS", "1")
    assert auto(data=str(one)) == 1
    monkeypatch.delenv("DEEPRIG_THREADS")
    monkeypatch.setattr(config, "available_cores", lambda: 1)
    assert auto(data=str(one)) == 1


def test_a_run_on_one_character_starts_from_another_run_s_rig_and_keeps_its_network_a_through_training(tmp_path):
    # `start` (a stream's rig before one character): Network A is the start rig's, frozen through training (no re-seeding),
    # while Network B trains from the start rig's
    stream = training.train(recipes.TrainConfig(epochs=2, **SMALL), tmp_path / "stream", quiet=True)["rig"]
    one = tmp_path / "one.npz"
    characters.make_dataset_a(one, 8, characters.CharacterConfig(size=16, n=2), seed=1, quiet=True, same_character=True)
    cfg = recipes.TrainConfig(**{**SMALL, "data": str(one), "start": str(tmp_path / "stream"), "epochs": 3})
    assert cfg.resolved().reseed.every == 0 and recipes.TrainConfig(**{**SMALL, "data": str(one)}).resolved().reseed.every > 0
    assert recipes.TrainConfig(data=str(one)).resolved().events.recuts > 0
    rig = training.train(cfg, tmp_path / "run", quiet=True)["rig"]
    trained, _ = runs.load_run(tmp_path / "run", trained=True)
    for got in (rig, trained):
        for (name, a), b in zip(got.net_a.state_dict().items(), stream.net_a.state_dict().values()):
            assert torch.equal(a, b), name
    moved = [name for (name, a), b in zip(trained.net_b.state_dict().items(), stream.net_b.state_dict().values()) if not torch.equal(a, b)]
    assert moved, "Network B did not train"
    scratch = training.train(recipes.TrainConfig(**{**SMALL, "data": str(one), "epochs": 1}), tmp_path / "scratch", quiet=True)["rig"]
    assert not all(torch.equal(a, b) for a, b in zip(scratch.net_a.state_dict().values(), stream.net_a.state_dict().values()))
    # (the same seed without a start: not the start rig)
    assert json.loads((tmp_path / "run" / "config.json").read_text())["start"] == str(tmp_path / "stream")
    with pytest.raises(runs.TrainingError, match="no trained run"):
        training.train(recipes.TrainConfig(**{**SMALL, "data": str(one), "start": str(tmp_path)}), tmp_path / "a", quiet=True)
    with pytest.raises(runs.TrainingError, match="has m = 4 channels; this run has m = 5"):
        training.train(recipes.TrainConfig(**{**SMALL, "data": str(one), "m": 5, "start": str(tmp_path / "stream")}),
                       tmp_path / "b", quiet=True)
    with pytest.raises(ValueError, match="needs a dataset file"):
        recipes.TrainConfig(**{**SMALL, "start": str(tmp_path / "stream")}).resolved()
    with pytest.raises(ValueError, match="re-seeding"):
        recipes.TrainConfig(**{**SMALL, "data": str(one), "start": "s", "reseed": recipes.Reseeding(every=50)}).resolved()
    started = recipes.TrainConfig(data=str(one), start="s").resolved()  # no event after training changes its Network A
    assert (started.events.splits, started.events.recuts, started.events.motion) == (0, 0, 0)
    assert started.a_gate == recipes.TrainConfig().resolved().a_gate > 0 == recipes.TrainConfig(data=str(one)).resolved().a_gate


def test_size_curriculum_trains_small_first_and_tests_at_full_size(tmp_path):
    assert recipes.TrainConfig(recipe="parts").resolved().small_size == 32  # the recipe's curriculum: for the stream ...
    assert recipes.TrainConfig(recipe="parts", data="x.npz").resolved().small_size == 0  # ... not for a dataset file
    assert recipes.TrainConfig(recipe="parts", data="x.npz", small_size=16, small_until=0.5).resolved().small_size == 16
    assert recipes.TrainConfig(recipe="parts", data="x.npz").resolved().b_read_size == 32  # the rest of the recipe holds for files

    cfg = recipes.TrainConfig(**{**SMALL, "size": 32, "small_size": 16, "small_until": 0.5}).resolved()
    data = training.Batches(cfg)
    assert data.batch(0, progress=0.2)["bind"].shape[-1] == 16 and data.batch(0, progress=0.6)["bind"].shape[-1] == 32
    assert data.test["bind"].shape[-1] == 32
    same = training.Batches(recipes.TrainConfig(**{**SMALL, "size": 16, "small_size": 32, "small_until": 0.5}).resolved())
    assert same.batch(0, progress=0.2)["bind"].shape[-1] == 16  # images no larger than small_size train as they are
    f = tmp_path / "a.npz"
    characters.make_dataset_a(f, 10, characters.CharacterConfig(size=32, n=2), seed=0, quiet=True)
    data = training.Batches(recipes.TrainConfig(**{**SMALL, "data": str(f), "small_size": 16, "small_until": 0.5}).resolved())
    small, full = data.batch(0, progress=0.2), data.batch(0, progress=0.6)
    assert small["targets"].shape[-3:] == (4, 16, 16) and full["targets"].shape[-3:] == (4, 32, 32)
    # the shrunk images are the full ones, anti-aliased: their mean colour agrees
    torch.testing.assert_close(small["bind"].mean((2, 3)), full["bind"].mean((2, 3)), atol=0.02, rtol=0)
    with pytest.raises(ValueError, match="small_size must be >= 16"):
        recipes.TrainConfig(**{**SMALL, "small_size": 8, "small_until": 0.5}).resolved()


def test_distal_widens_the_streamed_hands_and_feet_poses_in_both_sizes_of_the_curriculum():
    rel = lambda T: torch.atan2(T[..., 1, 0], T[..., 0, 0])  # (B, n, P) world angles
    cfg = dict(SMALL, size=32, small_size=16, small_until=0.5)
    one, two = training.Batches(recipes.TrainConfig(**cfg).resolved()), training.Batches(recipes.TrainConfig(**cfg, distal=2.0).resolved())
    for progress in (0.2, 0.6):  # the 16² batches of the curriculum, then the 32² ones
        a, b = rel(one.batch(3, progress)["target_transforms"]), rel(two.batch(3, progress)["target_transforms"])
        foot = lambda w: torch.atan2(torch.sin(w[..., 14] - w[..., 13]), torch.cos(w[..., 14] - w[..., 13]))  # the foot against its shin
        wrapped = foot(a) * 2
        torch.testing.assert_close(foot(b), torch.atan2(wrapped.sin(), wrapped.cos()), atol=1e-4, rtol=0)
        torch.testing.assert_close(b[..., 12], a[..., 12], atol=1e-5, rtol=0)  # the thigh as before
    assert two.test["target_transforms"].shape == one.test["target_transforms"].shape and two.char_cfg.distal == 2.0


def test_batches_made_ahead_on_a_thread_are_the_batches_made_on_demand(tmp_path):
    cfg = recipes.TrainConfig(**{**SMALL, "size": 32, "small_size": 16, "small_until": 0.5}).resolved()
    data = training.Batches(cfg)
    fetch = training.Prefetch(data, segments=5.0)
    try:
        for step, progress in [(0, 0.1), (1, 0.2), (2, 0.6), (3, 0.7), (5, 0.8)]:  # the side switches at step 2; step 4 is skipped
            b = fetch.get(step, progress)
            want = data.batch(step, progress)
            assert b["bind"].shape[-1] == (16 if progress < 0.5 else 32)
            for k in ("bind", "targets", "parts"):
                assert torch.equal(b[k], want[k]), (step, k)
            assert torch.equal(b["segments"], networks.bind_segments(want["bind"], 5.0))
    finally:
        fetch.close()
    # a whole run: the same parameters and losses, with the batches made ahead or on the main thread
    runs = {}
    for ahead in (True, False):
        res = training.train(recipes.TrainConfig(max_steps=10, reseed=dict(every=4), prefetch=ahead, **{**SMALL, "size": 32, "small_size": 16,
                                                                                                     "small_until": 0.5}),
                             tmp_path / str(ahead), quiet=True)
        runs[ahead] = (res["rig"].state_dict(), [r["loss"] for r in losses(tmp_path / str(ahead))])
    assert runs[True][1] == runs[False][1]
    for k, v in runs[True][0].items():
        assert torch.equal(v, runs[False][0][k]), k


def test_the_rig_kept_is_the_moving_average_of_the_weights_from_the_end_of_re_seeding(tmp_path, monkeypatch):
    raw, loss = [], procedure.training_loss

    def spy(net_a, net_b, *args, **kw):  # the raw parameters as each step starts: where the step before left them
        raw.append({**{f"net_a.{k}": v.clone() for k, v in net_a.state_dict().items()}, **{f"net_b.{k}": v.clone() for k, v in net_b.state_dict().items()}})
        return loss(net_a, net_b, *args, **kw)

    monkeypatch.setattr(procedure, "training_loss", spy)
    base = dict(reseed=dict(every=2, until=0.5), ema=0.6, **{**SMALL, "steps_per_epoch": 1})
    res = training.train(recipes.TrainConfig(epochs=10, **base), tmp_path / "run", quiet=True)
    ck = torch.load(tmp_path / "run" / "checkpoints" / "last.pt", weights_only=False)
    raw.append(ck["model"])  # raw[k]: the parameters after step k
    assert len(raw) == 11
    names = [n for n, _ in res["rig"].named_parameters()]

    def average(first, last, start):
        want = {n: start[n] for n in names}
        for k in range(first, last + 1):
            want = {n: 0.6 * want[n] + 0.4 * raw[k][n] for n in names}
        return want

    # re-seeding ends at half the run: the average starts from the parameters after step 6 (which began at progress 0.5)
    # and takes 0.4 of every later step's
    want = average(7, 10, raw[6])
    for n in names:
        torch.testing.assert_close(res["rig"].state_dict()[n], want[n])
    assert not torch.equal(res["rig"].state_dict()[names[0]], raw[10][names[0]])  # ... which is not the raw rig, kept for resuming
    loaded, _ = runs.load_run(tmp_path / "run")
    for n, v in loaded.state_dict().items():
        assert torch.equal(v, res["rig"].state_dict()[n]), n
    # resumed to 12 steps: re-seeding now ends at step 6, so the run goes on from the state before step 5 (where the
    # 10-step budget ended it, `branch-0000005.pt`) and is the straight 12-step run, its average included
    assert sorted(p.name for p in (tmp_path / "run" / "checkpoints").iterdir()) == ["branch-0000005.pt", "last.pt"]
    monkeypatch.setattr(procedure, "training_loss", loss)
    again = training.train(recipes.TrainConfig(epochs=12, **base), tmp_path / "run", resume=True, quiet=True)
    straight = training.train(recipes.TrainConfig(epochs=12, **base), tmp_path / "straight", quiet=True)
    for n, v in straight["rig"].state_dict().items():
        assert torch.equal(again["rig"].state_dict()[n], v), n
    assert losses(tmp_path / "run") == losses(tmp_path / "straight")
    assert recipes.TrainConfig(recipe="parts").resolved().ema == 0.98 and recipes.TrainConfig(recipe="parts", data="x.npz").resolved().ema == 0
    with pytest.raises(ValueError, match="ema"):
        recipes.TrainConfig(ema=1.0).resolved()


def test_the_rig_quality_benchmark_reports_its_figures_and_the_threads_it_ran_with(tmp_path, capsys):
    bench = benchmark("rig_quality")
    threads = torch.get_num_threads()
    try:
        bench.main(["--regimes", "streaming", "character", "--minutes", "0.01", "--size", "32", "--held-out", "2", "--samples", "12",
                    "--characters", "2", "--paints", "parts", "clothed", "--character-paints", "parts", "mono", "--out", str(tmp_path),
                    "--set", "threads=1", "small_size=0", "--character-start", "stream"])
    finally:
        torch.set_num_threads(threads)  # (the run set one thread for this process)
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["threads"] == 1 and res["set"] == {"threads": 1, "small_size": 0}
    assert res["character_start"] == str(tmp_path / "streaming")  # each character starts from the stream's rig
    assert 0 <= res["character_start_part_miou"] <= 1 and json.loads((tmp_path / "character_0_mono" / "config.json").read_text())["start"]
    assert res["streaming_steps"] >= 1 and (tmp_path / "streaming" / "history.jsonl").exists()
    for key in ("streaming", "clothed_streaming"):  # one model, judged on the held-out characters in both paints
        assert res[f"{key}_rig_psnr_gap"] == pytest.approx(res[f"{key}_ideal_psnr"] - res[f"{key}_rig_psnr"], abs=0.011)
    assert "mono_streaming_part_miou" not in res
    for key in ("character", "mono_character"):  # two characters in each paint: their mean and the worst of them
        mious = res[f"{key}_part_mious"]
        assert len(mious) == 2 and res[f"{key}_part_miou"] == pytest.approx(sum(mious) / 2, abs=1e-4)
        assert res[f"{key}_part_miou_worst"] == min(mious) and len(res[f"{key}_steps"]) == 2
    assert (tmp_path / "character_1_mono.npz").exists() and "clothed_character_part_miou" not in res
    frac = recipes.TrainConfig().test_fraction  # each character's motion ceiling, from its own file: their mean is reported
    ceilings = [bench.motion_ceiling(tmp_path / f"character_{c}_mono.npz", frac, 0)[1] for c in (0, 1)]
    assert res["mono_character_motion_ceiling_part_miou"] == pytest.approx(sum(ceilings) / 2, abs=1e-4)
    assert bench.parse_overrides(["reseed.every=0", "composite=sum"]) == {"reseed": {"every": 0}, "composite": "sum"}
    with pytest.raises(SystemExit, match="needs the streaming regime"):
        bench.main(["--regimes", "character", "--character-start", "stream", "--out", str(tmp_path / "x")])
    with pytest.raises(SystemExit, match="--set takes FIELD=VALUE"):
        bench.parse_overrides(["no_such_field=1"])


def test_the_motion_ceiling_labels_a_character_by_its_true_motion(tmp_path):
    # the per-character reference for part mIoU: each bind pixel to the part whose true motion carries it to its colour.
    # On a one-colour character (colour cannot tell the parts) it must label each part's interior (one erosion) as that
    # part, and score well above a labelling by position alone (measured: 0.83 / 0.82 at 64² with 18 poses, 0.77-0.84 on
    # six characters with 270; the interior agreement 0.99 / 0.95)
    from scipy.ndimage import binary_erosion

    bench = benchmark("rig_quality")
    data = tmp_path / "mono.npz"
    characters.make_dataset_a(data, 20, characters.CharacterConfig(size=64, paint="mono"), quiet=True, same_character=True, seed=3)
    labels, miou = bench.motion_ceiling(data, 0.1, 0)
    parts = dataset.load(data)["parts"][0]
    assert labels.shape == parts.shape
    inner = np.zeros(parts.shape, bool)
    for p in range(characters.P):
        inner |= binary_erosion(parts == p, iterations=1)
    assert inner.sum() > 100 and (labels.numpy() == parts)[inner].mean() > 0.9
    assert miou > 0.7
    # the same bind image labelled by each pixel's nearest true joint scores far lower: the figure is the motion's
    joints = torch.as_tensor(dataset.load(data)["joints"][0])  # (P, 2) pivots, (x, y)
    yy, xx = torch.meshgrid(torch.arange(64) + 0.5, torch.arange(64) + 0.5, indexing="ij")
    nearest = ((torch.stack([xx, yy], -1)[:, :, None] - joints).norm(dim=-1)).argmin(-1)  # (S, S)
    hard = torch.nn.functional.one_hot(nearest, characters.P).permute(2, 0, 1).float()
    assert metrics.part_metrics(hard, torch.as_tensor(parts), P=characters.P)["part_miou"] < miou - 0.2


def test_training_learns_a_tiny_fixed_problem(tmp_path):
    # one 32² character's poses, 300 steps of the parts recipe for files: the reconstruction loss falls several-fold and the
    # channels come to isolate parts (measured: loss 0.046 -> 0.012, part mIoU 0.02 -> 0.28 with m = 8 of 15 parts)
    data = tmp_path / "one.npz"
    characters.make_dataset_a(data, 40, characters.CharacterConfig(size=32, n=4), quiet=True, same_character=True, seed=5)
    res = training.train(recipes.TrainConfig(data=str(data), m=8, max_steps=300, epochs=10_000, snapshot=False, test_fraction=0.2,
                                             events=dict(motion=0)), tmp_path / "run", quiet=True)
    steps = [e["loss"] for e in losses(tmp_path / "run")]
    epochs = [r for r in res["history"] if "train_loss" in r]
    assert sum(steps[-10:]) / 10 < steps[0] / 2.5
    assert epochs[-1]["test_loss"] < epochs[0]["test_loss"] / 2
    assert epochs[-1]["part_miou"] > max(0.15, 5 * epochs[0]["part_miou"])
