import copy
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from deeprig_lite import characters, metrics, networks, procedure, training

ROOT = Path(__file__).resolve().parent.parent
# final_splits and final_recuts off unless a test turns them on: they change the rig after the run, which the tests of re-seeding
# in training would count
SMALL = dict(size=16, n=2, m=4, batch_size=4, steps_per_epoch=4, test_samples=4, snapshot=False, checkpoint_every=3, final_splits=0,
             final_recuts=0, a_band=0)

RUN = """
import sys, deeprig_lite
from deeprig_lite import training
cfg = training.TrainConfig(epochs=4, seed=3, **{small})
training.train(cfg, sys.argv[1], resume=len(sys.argv) > 2, quiet=True)
"""


def _losses(run):
    return [json.loads(line) for line in (Path(run) / "steps.jsonl").read_text().splitlines()]


def test_run_directory_contents_and_history(tmp_path):
    cfg = training.TrainConfig(epochs=2, **{**SMALL, "snapshot": True})
    res = training.train(cfg, tmp_path / "run", quiet=True)
    run = tmp_path / "run"
    for f in ("config.json", "history.jsonl", "steps.jsonl", "loss.png", "checkpoints/last.pt", "snapshots/epoch_0002.png"):
        assert (run / f).exists(), f
    hist = [json.loads(x) for x in (run / "history.jsonl").read_text().splitlines()]
    assert [h["epoch"] for h in hist] == [1, 2] and hist[-1]["step"] == 8 == res["step"]
    for key in ("train_loss", "test_loss", "collapse", "channels_2pct", "seconds", "part_miou"):
        assert key in hist[-1]
    assert json.loads((run / "config.json").read_text())["recipe"] == training.DEFAULT_RECIPE
    with pytest.raises(training.TrainingError, match="already holds a run"):
        training.train(cfg, run, quiet=True)


def test_the_loss_plot_is_drawn_at_most_every_plot_every_s_and_at_the_end(tmp_path, monkeypatch):
    drawn = []
    monkeypatch.setattr(training, "plot_history", lambda history, path: drawn.append(len(history)))
    monkeypatch.setattr(training, "PLOT_EVERY_S", 1e9)
    training.train(training.TrainConfig(epochs=3, **SMALL), tmp_path / "slow", quiet=True)
    assert drawn == [1, 3]  # the first epoch, then the run's end
    drawn.clear()
    monkeypatch.setattr(training, "PLOT_EVERY_S", 0.0)
    training.train(training.TrainConfig(epochs=3, **SMALL), tmp_path / "every", quiet=True)
    assert drawn == [1, 2, 3]


def test_the_test_sets_superpixels_are_found_once_per_run(tmp_path, monkeypatch):
    from deeprig_lite import networks

    calls = []
    real = networks.bind_segments
    monkeypatch.setattr(networks, "bind_segments", lambda bind, scale=5.0: calls.append(bind.shape[0]) or real(bind, scale))
    cfg = training.TrainConfig(epochs=3, a_segments=5.0, prefetch=False, **{**SMALL, "test_samples": 3})
    res = training.train(cfg, tmp_path / "run", quiet=True)
    assert calls.count(3) == 1 and calls.count(4) == res["step"]  # the 3 test characters once; every training batch of 4


def test_killed_and_resumed_run_reproduces_the_same_losses(tmp_path):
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
    assert len(_losses(killed)) < 16, "the run finished before it was killed"
    subprocess.run([sys.executable, "-c", script, str(killed), "--resume"], check=True, env=env, cwd=ROOT)
    a, b = _losses(full), _losses(killed)
    assert [x["step"] for x in b] == list(range(1, 17))
    assert [x["loss"] for x in a] == [x["loss"] for x in b]


def test_budgets_stop_cleanly_with_a_checkpoint(tmp_path):
    res = training.train(training.TrainConfig(epochs=50, max_steps=5, **SMALL), tmp_path / "a", quiet=True)
    assert res["step"] == 5 and "max_steps" in res["stopped"]
    assert torch.load(tmp_path / "a/checkpoints/last.pt", weights_only=False)["step"] == 5
    res = training.train(training.TrainConfig(epochs=10_000, max_minutes=0.02, **SMALL), tmp_path / "b", quiet=True)
    assert "max_minutes" in res["stopped"] and 0 < res["step"] < 40_000


def test_corrupt_and_mismatched_checkpoints_are_clear_errors(tmp_path):
    run = tmp_path / "r"
    training.train(training.TrainConfig(epochs=1, **SMALL), run, quiet=True)
    with pytest.raises(training.TrainingError, match="another configuration: m=4 there, 5 now"):
        training.train(training.TrainConfig(epochs=2, **{**SMALL, "m": 5}), run, resume=True, quiet=True)
    (run / "checkpoints/last.pt").write_bytes(b"garbage")
    with pytest.raises(training.TrainingError, match="unreadable"):
        training.train(training.TrainConfig(epochs=2, **SMALL), run, resume=True, quiet=True)


def test_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
    run = tmp_path / "nan"
    real = training.Rig.forward

    def poisoned(self, stack, *a, **k):
        loss, terms, out = real(self, stack, *a, **k)
        poisoned.calls += 1
        return (loss * float("nan") if poisoned.calls == 5 else loss), terms, out

    poisoned.calls = 0
    monkeypatch.setattr(training.Rig, "forward", poisoned)
    with pytest.raises(training.TrainingError, match="non-finite loss .* at step 5; the last good checkpoint \\(step 4\\)"):
        training.train(training.TrainConfig(epochs=3, **SMALL), run, quiet=True)
    assert torch.load(run / "checkpoints/last.pt", weights_only=False)["step"] == 4  # the epoch end


def test_staggered_training_locks_network_b_and_the_mask_head(tmp_path):
    cfg = training.TrainConfig(epochs=2, lock_b_epochs=1, lock_mask_epochs=2, mask=True, **SMALL)
    torch.manual_seed(cfg.seed)
    before = training.Rig(training.TrainConfig(**{**SMALL, "mask": True, "seed": cfg.seed}).resolved())
    res = training.train(cfg, tmp_path / "s", quiet=True)
    rig = res["rig"]
    b_changed = any(not torch.equal(p, q) for p, q in zip(rig.net_b.parameters(), before.net_b.parameters()))
    assert b_changed  # unlocked in epoch 2
    for p, q in zip(rig.net_a.mask_parameters(), before.net_a.mask_parameters()):
        assert torch.equal(p, q)  # locked for both epochs
    assert any(not torch.equal(p, q) for p, q in zip(rig.net_a.weights_out.parameters(), before.net_a.weights_out.parameters()))


def test_network_b_is_frozen_during_its_locked_epochs(tmp_path):
    cfg = training.TrainConfig(epochs=1, lock_b_epochs=1, **SMALL)
    torch.manual_seed(cfg.seed)
    before = training.Rig(cfg.resolved())
    rig = training.train(cfg, tmp_path / "f", quiet=True)["rig"]
    assert all(torch.equal(p, q) for p, q in zip(rig.net_b.parameters(), before.net_b.parameters()))


def test_collapse_metric():
    alpha = torch.ones(1, 8, 8)
    one = torch.zeros(1, 4, 8, 8)
    one[:, 2] = 1
    assert training.collapse_metrics(one, alpha) == {"collapse": 1.0, "channels_2pct": 1.0}
    even = torch.full((1, 4, 8, 8), 0.25)
    r = training.collapse_metrics(even, alpha)
    assert r["collapse"] == pytest.approx(0.25) and r["channels_2pct"] == 4


def test_fixed_dataset_split_and_load_run(tmp_path):
    from deeprig_lite import characters

    data = tmp_path / "a.npz"
    characters.make_dataset_a(data, 10, characters.CharacterConfig(size=16, n=2), quiet=True)
    cfg = training.TrainConfig(data=str(data), epochs=2, test_fraction=0.2, **{k: v for k, v in SMALL.items() if k not in ("size", "n")})
    res = training.train(cfg, tmp_path / "run", quiet=True)
    assert res["step"] == 2 * 2  # 8 training samples, batch 4
    rig, c = training.load_run(tmp_path / "run")
    assert c.size == 16 and c.n == 2 and not rig.training


def _train_on_two_ranks(tmp_path, config: str, port: int, prelude: str = "", timeout: int = 300):
    """Train `TrainConfig(<config>)` under torch.distributed.run on two CPU ranks (after `prelude`, in each rank's process);
    returns the run directory and each rank's `(flat parameters of the rig kept, last step)`."""
    script = tmp_path / "ddp.py"
    script.write_text(f"""
import os, sys, time, torch, deeprig_lite
from deeprig_lite import training
{prelude}
res = training.train(training.TrainConfig({config}), sys.argv[1], quiet=True)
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
@pytest.mark.parametrize("options", [{}, {"reseed_every": 2, "reseed_share": 0.3, "reseed_source": "gain", "gain_steps": 1,
                                          "gain_samples": 2, "reseed_teach": 2,
                                          "teach_keypoints": True}], ids=["plain", "taught-splits"])
def test_two_cpu_ranks_hold_identical_parameters(tmp_path, options):
    out, ((p0, _), (p1, _)) = _train_on_two_ranks(tmp_path, f"epochs=1, seed=1, **{SMALL!r}, **{options!r}", port=29533)
    if options:  # the re-seeding happened, with its teaching
        assert any("reseeded" in line for line in open(out / "steps.jsonl"))
    assert torch.equal(p0, p1)
    assert json.loads((out / "config.json").read_text())["world_size"] == 2


@pytest.mark.skipif(not torch.distributed.is_available(), reason="torch.distributed not built")
def test_two_cpu_ranks_keep_the_first_rank_s_rig_after_their_final_splits(tmp_path):
    # rank 1 changes its rig before its final splits (as splits on its own batches would): both must keep rank 0's
    diverge = """_final_splits = training.final_splits
def _diverging(rig, *args, **kwargs):
    if os.environ["RANK"] == "1":
        with torch.no_grad():
            rig.net_a.weights_out.bias[0] -= 50.0
    return _final_splits(rig, *args, **kwargs)
training.final_splits = _diverging"""
    _, ((p0, _), (p1, _)) = _train_on_two_ranks(tmp_path, f"epochs=1, seed=1, **{dict(SMALL, final_splits=2)!r}", port=29535,
                                                prelude=diverge)
    assert torch.equal(p0, p1)


@pytest.mark.skipif(not torch.distributed.is_available(), reason="torch.distributed not built")
def test_ranks_with_different_clocks_follow_one_schedule_under_a_time_budget(tmp_path):
    # rank 1's clock runs 3x fast: by its own progress it would stop re-seeding (a collective) while rank 0 still re-seeds
    fast_clock = """if os.environ["RANK"] == "1":
    real = time.perf_counter
    t0 = real()
    time.perf_counter = lambda: t0 + 3 * (real() - t0)"""
    _, ((p0, s0), (p1, s1)) = _train_on_two_ranks(
        tmp_path, f"epochs=10_000, seed=1, max_minutes=0.3, reseed_every=2, reseed_until=0.5, ema=0.9, **{SMALL!r}", port=29534,
        prelude=fast_clock, timeout=120)
    assert s0 == s1 > 10 and torch.equal(p0, p1)  # the same steps, the same averaged rig


def test_weight_entropy_is_zero_for_hard_weights_and_log_m_for_uniform_ones():
    from deeprig_lite import procedure

    fg = torch.ones(2, 1, 8, 8)
    hard = torch.nn.functional.one_hot(torch.randint(0, 5, (2, 8, 8)), 5).permute(0, 3, 1, 2).float()
    assert procedure.weight_entropy(hard, fg).item() == pytest.approx(0.0, abs=1e-6)
    assert procedure.weight_entropy(torch.full((2, 5, 8, 8), 0.2), fg).item() == pytest.approx(torch.log(torch.tensor(5.0)).item())
    fg[:, :, :4] = 0  # only the foreground counts
    half = torch.full((2, 5, 8, 8), 0.2)
    half[:, :, 4:] = hard[:, :, 4:]
    assert procedure.weight_entropy(half, fg).item() == pytest.approx(0.0, abs=1e-6)


def _rig(design):
    cfg = training.TrainConfig(**{**SMALL, "m": 5, "b_design": design}).resolved()
    return training.Rig(cfg, in_channels=4), cfg


@pytest.mark.parametrize("design", ["keypoints", "regress"])
def test_reseeding_restarts_a_dead_channel_as_a_noisy_copy_of_the_worst_fitting_one(design):
    from deeprig_lite import characters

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
    share, blame = training.channel_fit(out, stack)
    assert share.shape == blame.shape == (5,) and share.sum().item() == pytest.approx(1.0, abs=1e-5)
    assert share[3] < 1e-6 and blame[3] < 1e-6 * blame.sum()  # a dead channel is blamed for nothing
    src = int(torch.argmax(torch.where(share >= 0.01, blame, torch.zeros(5))))
    pairs = training.reseed_dead_channels(rig, opt, share, blame, min_share=0.01, seed=0)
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
    assert training.reseed_dead_channels(rig, opt, torch.full((5,), 0.2), blame) == []
    # the source by share instead of blame, and sources to avoid
    share2, blame2 = torch.tensor([0.0, 0.4, 0.3, 0.2, 0.1]), torch.tensor([0.0, 0.1, 0.2, 0.3, 0.4])
    assert training.reseed_dead_channels(rig, opt, share2, blame2) == [(0, 4)]
    assert training.reseed_dead_channels(rig, opt, share2, blame2, source="mass") == [(0, 1)]
    assert training.reseed_dead_channels(rig, opt, share2, blame2, source="mass", avoid=[1]) == [(0, 2)]
    # every live channel avoided: they are copied all the same (else nothing would ever be split again)
    assert training.reseed_dead_channels(rig, opt, share2, blame2, avoid=[1, 2, 3, 4]) == [(0, 4)]


def test_a_training_run_reseeds_dead_channels_and_logs_it(tmp_path):
    cfg = training.TrainConfig(epochs=6, reseed_every=4, reseed_share=0.1, **{**SMALL, "m": 8})
    training.train(cfg, tmp_path / "run", quiet=True)
    events = [e for e in _losses(tmp_path / "run") if "reseeded" in e]
    assert events and all(len(pair) == 2 for e in events for pair in e["reseeded"])


def test_a_training_run_teaches_the_split_from_the_weights_the_channel_was_judged_dead_on(tmp_path, monkeypatch):
    from deeprig_lite import procedure

    seen, split = [], training.split_targets

    def spy(weights, fg, pairs, **kw):
        if any(new >= weights.shape[1] for new, _ in pairs):  # split_gains' candidate cuts (the far half as channel m)
            return split(weights, fg, pairs, **kw)
        won = (procedure.hard_weights(weights) * fg).sum((2, 3))  # (B, m) pixels won, as channel_fit judges them
        seen.append([(float((won[:, new] / won.sum(1)).mean()), int(won[:, src].sum())) for new, src in pairs])
        return split(weights, fg, pairs)

    monkeypatch.setattr(training, "split_targets", spy)
    cfg = training.TrainConfig(epochs=6, reseed_every=4, reseed_share=0.02, reseed_won=True, reseed_teach=3, **{**SMALL, "m": 8})
    training.train(cfg, tmp_path / "run", quiet=True)
    assert seen and all(pairs for pairs in seen)
    # the weights from before the copy: the new channel still wins (almost) nothing, the source its whole region
    assert all(share < 0.02 and src_pixels > 0 for pairs in seen for share, src_pixels in pairs), seen


def test_a_held_split_cuts_the_pair_s_whole_region_again():
    fg = torch.zeros(1, 1, 16, 16)
    fg[0, 0, 2:14, 6:10] = 1  # a vertical bar: the character (the far half is the one away from its centre)
    fg[0, 0, 2:4, 2:14] = 1  # ... with a crossbar at the top, so that the bar's lower half is the far one
    whole = torch.full((1, 3, 16, 16), 0.1)
    whole[0, 0][fg[0, 0] > 0] = 1.0  # channel 0 wins the whole character
    target, mask = training.split_targets(whole, fg, [(2, 0)])
    assert (target[mask] == 2).any() and (target[mask] == 0).any()
    drifted = whole.clone()
    drifted[0, 2, 8:14] = 2.0  # the copy (2) has taken some rows, another order than the cut's: the pair is cut again as one region
    drifted[0, 2, 2:4] = 2.0
    held, held_mask = training.split_targets(drifted, fg, [(2, 0)], union=True)
    assert torch.equal(held_mask, mask) and torch.equal(held[mask], target[mask])
    plain, _ = training.split_targets(drifted, fg, [(2, 0)])  # without union only the source's (now smaller) region is cut
    assert not torch.equal(plain[mask], target[mask])


def test_a_cut_gives_the_far_side_the_fraction_asked_for():
    fg = torch.zeros(1, 1, 16, 16)
    fg[0, 0, 2:14, 6:10] = 1  # a vertical bar with a crossbar at the top: the bar's lower end is the far one
    fg[0, 0, 2:4, 2:14] = 1
    whole = torch.full((1, 3, 16, 16), 0.1)
    whole[0, 0][fg[0, 0] > 0] = 1.0
    half, mask = training.split_targets(whole, fg, [(2, 0)])
    assert torch.equal(training.split_targets(whole, fg, [(2, 0)], cuts={2: None})[0], half)  # None: the centroid's cut
    region = int(mask.sum())
    for f in (0.2, 0.4):
        cut, cut_mask = training.split_targets(whole, fg, [(2, 0)], cuts={2: f})
        far = cut[mask] == 2
        assert torch.equal(cut_mask, mask) and abs(int(far.sum()) - f * region) <= 4, (int(far.sum()), f * region)  # a row is 4 pixels
        assert ((cut == 2) <= (half == 2)).all()  # the far end of the centroid's far half
        assert (cut[0, 13, 6:10] == 2).all() and (cut[0, 2:4] != 2).all()  # the bar's foot goes, the crossbar stays
    assert training.split_targets(whole, fg, [(2, 0)], cuts={1: 0.2})[0].equal(half)  # a cut for another channel changes nothing


def test_a_training_run_holds_its_splits_for_reseed_hold_steps(tmp_path, monkeypatch):
    unions, split = [], training.split_targets

    def spy(weights, fg, pairs, union=False, **kw):
        if union:
            unions.append(list(pairs))
        return split(weights, fg, pairs, union=union, **kw)

    monkeypatch.setattr(training, "split_targets", spy)
    cfg = training.TrainConfig(epochs=6, reseed_every=8, reseed_share=0.3, reseed_won=True, reseed_teach=2, reseed_hold=5,
                               reseed_hold_every=2, reseed_source="blame", **{**SMALL, "m": 8})
    training.train(cfg, tmp_path / "run", quiet=True)
    log = _losses(tmp_path / "run")
    events = {r["step"]: [tuple(p) for p in r["reseeded"]] for r in log if "reseeded" in r}
    held = {r["step"]: [tuple(p) for p in r["held"]] for r in log if "held" in r}
    assert events and held and len(unions) == len(held)
    for step, pairs in held.items():  # every held pair was made by the last event, at most 5 steps before, on every other step
        made = max(e for e in events if e < step)
        assert step - made < 5 and step % 2 == 0 and set(pairs) <= set(events[made])
    assert all(any(s in held for s in (e + 2, e + 4)) for e in events if e + 4 <= log[-1]["step"])
    with pytest.raises(ValueError, match="needs reseed_teach"):
        training.TrainConfig(reseed_hold=10, reseed_teach=0).resolved()


def test_a_training_run_reseeds_the_weakest_channel_when_none_is_dead(tmp_path):
    for weakest, expect in ((0.0, False), (10.0, True)):  # no channel counts as dead (share < 0): only the merge move acts
        cfg = training.TrainConfig(epochs=6, reseed_every=4, reseed_share=0.0, reseed_weakest=weakest, **{**SMALL, "m": 8})
        training.train(cfg, tmp_path / f"run{weakest}", quiet=True)
        events = [e for e in _losses(tmp_path / f"run{weakest}") if "reseeded" in e]
        assert bool(events) == expect, events


def test_a_merge_move_on_trial_is_undone_when_the_probe_loss_rises(tmp_path, monkeypatch):
    # a merge move that wrecks Network B (large noise on every parameter) is judged 3 steps later and undone: the run then holds
    # exactly the state of a run stopped at the move; a harmless move on trial is kept
    real = training.reseed_dead_channels

    def wrecking(rig, *args, **kwargs):
        pairs = real(rig, *args, **kwargs)
        with torch.no_grad():
            for p in rig.net_b.parameters():
                p.add_(torch.randn(p.shape, generator=torch.Generator().manual_seed(0)))
        return pairs

    base = dict(epochs=10, reseed_every=8, reseed_share=0.0, reseed_weakest=10.0, ema=0.0, **{**SMALL, "m": 8})  # the raw rigs compared
    training.train(training.TrainConfig(max_steps=8, **{**base, "reseed_every": 0}), tmp_path / "stopped", quiet=True)
    training.train(training.TrainConfig(max_steps=11, reseed_trial=3, **base), tmp_path / "kept", quiet=True)
    monkeypatch.setattr(training, "reseed_dead_channels", wrecking)
    training.train(training.TrainConfig(max_steps=11, reseed_trial=3, **base), tmp_path / "undone", quiet=True)
    kept, undone = ([e["merge_trial"] for e in _losses(tmp_path / name) if "merge_trial" in e] for name in ("kept", "undone"))
    assert len(kept) == len(undone) == 1 and kept[0]["kept"] and kept[0]["after"] < kept[0]["before"]
    assert not undone[0]["kept"] and undone[0]["after"] > undone[0]["before"]
    stopped, after = (training.load_run(tmp_path / name)[0].state_dict() for name in ("stopped", "undone"))
    for k in stopped:
        torch.testing.assert_close(after[k], stopped[k], rtol=0, atol=0, msg=k)


@pytest.mark.parametrize("design", ["keypoints", "regress"])
def test_keep_channels_cuts_the_rig_down_without_changing_what_the_kept_channels_do(design):
    torch.manual_seed(0)
    cfg = training.TrainConfig(**{**SMALL, "m": 6}, b_design=design).resolved()
    rig = training.Rig(cfg)
    rig.net_a.active[[1, 4]] = False  # switched off, as pruning leaves them
    stack = torch.rand(2, 3, 4, 16, 16)
    opt = torch.optim.Adam(rig.parameters(), lr=1e-3)
    rig(stack)[0].backward()
    opt.step()
    with torch.no_grad():
        before = rig.procedure(stack)
    keep = [0, 2, 3, 5]
    old_moment = opt.state[rig.net_a.weights_out.weight]["exp_avg"][keep].clone()
    training.keep_channels(rig, opt, keep)
    with torch.no_grad():
        after = rig.procedure(stack)
    assert rig.net_a.config.m == rig.net_b.config.m == 4 and after.weights.shape[1] == 4
    torch.testing.assert_close(after.weights, before.weights[:, keep])
    torch.testing.assert_close(after.tinv, before.tinv[:, :, keep])
    torch.testing.assert_close(opt.state[rig.net_a.weights_out.weight]["exp_avg"], old_moment)
    opt.zero_grad()
    rig(stack)[0].backward()  # the optimiser goes on with the kept rows' moments
    opt.step()
    assert all(p.grad is not None for p in rig.parameters())


def test_a_run_with_extra_channels_prunes_the_cheapest_and_ends_with_m(tmp_path):
    cfg = training.TrainConfig(epochs=8, reseed_every=2, reseed_share=0.0, extra_channels=3, prune_start=0.25, prune_until=0.5,
                               **{**SMALL, "m": 5})
    r = training.train(cfg, tmp_path / "run", quiet=True)
    pruned = [j for e in _losses(tmp_path / "run") if "pruned" in e for j in e["pruned"]]
    assert len(pruned) == 3 and len(set(pruned)) == 3  # three distinct channels of eight switched off
    rig, _ = training.load_run(tmp_path / "run")
    assert r["rig"].net_a.config.m == rig.net_a.config.m == 5 and rig.net_a.active.all()
    stack = torch.rand(2, 3, 4, 16, 16)
    with torch.no_grad():
        assert rig.procedure(stack).tinv.shape == (2, 2, 5, 2, 3)
    with pytest.raises(ValueError, match="extra_channels must be >= 0"):
        training.TrainConfig(extra_channels=2, prune_start=0.6, prune_until=0.5).resolved()


def test_channels_that_move_alike_are_found_redundant():
    from deeprig_lite import characters, procedure, transforms

    torch.manual_seed(0)
    d = characters.generate(4, characters.CharacterConfig(size=32, n=2), seed=1)
    stack = torch.cat([d["bind"][:, None], d["targets"]], 1)
    w = torch.softmax(3 * torch.randn(4, 5, 32, 32), 1)
    tinv = transforms.to_pixel(transforms.rigid(0.5 * torch.randn(4, 2, 5), 0.2 * torch.randn(4, 2, 5), 0.2 * torch.randn(4, 2, 5)), 32, 32)
    assert training.redundant_channels(procedure.ProcedureOutput(stack[:, 1:], w, tinv), stack, tol=0.5) == []
    tinv[:, :, 2] = tinv[:, :, 4]  # channel 2 moves exactly like channel 4
    w[:, 2] *= 0.5  # and holds less
    w = w / w.sum(1, keepdim=True)
    assert training.redundant_channels(procedure.ProcedureOutput(stack[:, 1:], w, tinv), stack, tol=0.5) == [2]


def test_recipes_fill_only_what_was_not_given():
    assert training.TrainConfig(recipe="parts").resolved().reseed_every == 50
    assert training.TrainConfig(recipe="parts", reseed_every=0).resolved().reseed_every == 0  # an explicit 0 is kept
    thesis = training.TrainConfig(recipe="thesis").resolved()
    assert (thesis.lr, thesis.b_design, thesis.reseed_every) == (2.2e-4, "regress", 0)
    assert training.TrainConfig(recipe="thesis", lr=1e-3).resolved().lr == 1e-3
    # re-seeding ends at 80 % of a streamed run, at half of a run on one character's file, where it is told
    assert [training.TrainConfig(recipe="parts", data=d, reseed_until=u).resolved().reseed_until
            for d, u in ((None, None), ("x.npz", None), ("x.npz", 0.9))] == [0.8, 0.5, 0.9]
    with pytest.raises(ValueError, match="call resolved"):
        training.TrainConfig().validate()


def test_size_curriculum_trains_small_first_and_tests_at_full_size(tmp_path):
    from deeprig_lite import characters

    assert training.TrainConfig(recipe="parts").resolved().small_size == 32  # the recipe's curriculum: for the stream ...
    assert training.TrainConfig(recipe="parts", data="x.npz").resolved().small_size == 0  # ... not for a dataset file
    assert training.TrainConfig(recipe="parts", data="x.npz", small_size=16, small_until=0.5).resolved().small_size == 16
    assert training.TrainConfig(recipe="parts", data="x.npz").resolved().b_read_size == 32  # the rest of the recipe holds for files

    cfg = training.TrainConfig(**{**SMALL, "size": 32, "small_size": 16, "small_until": 0.5}).resolved()
    data = training._Data(cfg)
    assert data.batch(0, progress=0.2)["bind"].shape[-1] == 16 and data.batch(0, progress=0.6)["bind"].shape[-1] == 32
    assert data.test["bind"].shape[-1] == 32
    same = training._Data(training.TrainConfig(**{**SMALL, "size": 16, "small_size": 32, "small_until": 0.5}).resolved())
    assert same.batch(0, progress=0.2)["bind"].shape[-1] == 16  # images no larger than small_size train as they are
    f = tmp_path / "a.npz"
    characters.make_dataset_a(f, 10, characters.CharacterConfig(size=32, n=2), seed=0, quiet=True)
    data = training._Data(training.TrainConfig(**{**SMALL, "data": str(f), "small_size": 16, "small_until": 0.5}).resolved())
    small, full = data.batch(0, progress=0.2), data.batch(0, progress=0.6)
    assert small["targets"].shape[-3:] == (4, 16, 16) and full["targets"].shape[-3:] == (4, 32, 32)
    # the shrunk images are the full ones, anti-aliased: their mean colour agrees
    torch.testing.assert_close(small["bind"].mean((2, 3)), full["bind"].mean((2, 3)), atol=0.02, rtol=0)
    with pytest.raises(ValueError, match="small_size must be >= 16"):
        training.TrainConfig(**{**SMALL, "small_size": 8, "small_until": 0.5}).resolved()


def test_distal_widens_the_streamed_hands_and_feet_poses_in_both_sizes_of_the_curriculum():
    rel = lambda T: torch.atan2(T[..., 1, 0], T[..., 0, 0])  # (B, n, P) world angles
    cfg = dict(SMALL, size=32, small_size=16, small_until=0.5)
    one, two = training._Data(training.TrainConfig(**cfg).resolved()), training._Data(training.TrainConfig(**cfg, distal=2.0).resolved())
    for progress in (0.2, 0.6):  # the 16² batches of the curriculum, then the 32² ones
        a, b = rel(one.batch(3, progress)["target_transforms"]), rel(two.batch(3, progress)["target_transforms"])
        foot = lambda w: torch.atan2(torch.sin(w[..., 14] - w[..., 13]), torch.cos(w[..., 14] - w[..., 13]))  # the foot against its shin
        wrapped = foot(a) * 2
        torch.testing.assert_close(foot(b), torch.atan2(wrapped.sin(), wrapped.cos()), atol=1e-4, rtol=0)
        torch.testing.assert_close(b[..., 12], a[..., 12], atol=1e-5, rtol=0)  # the thigh as before
    assert two.test["target_transforms"].shape == one.test["target_transforms"].shape and two.char_cfg.distal == 2.0


def test_batches_made_ahead_on_a_thread_are_the_batches_made_on_demand(tmp_path):
    from deeprig_lite import networks

    cfg = training.TrainConfig(**{**SMALL, "size": 32, "small_size": 16, "small_until": 0.5}).resolved()
    data = training._Data(cfg)
    fetch = training._Prefetch(data, segments=5.0)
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
        res = training.train(training.TrainConfig(max_steps=10, reseed_every=4, prefetch=ahead, **{**SMALL, "size": 32, "small_size": 16,
                                                                                                     "small_until": 0.5}),
                             tmp_path / str(ahead), quiet=True)
        runs[ahead] = (res["rig"].state_dict(), [r["loss"] for r in _losses(tmp_path / str(ahead))])
    assert runs[True][1] == runs[False][1]
    for k, v in runs[True][0].items():
        assert torch.equal(v, runs[False][0][k]), k


def test_a_step_past_the_time_budget_does_not_switch_on_what_1_means_never(tmp_path, monkeypatch):
    from deeprig_lite import procedure

    seen, loss = [], procedure.training_loss

    def spy(net_a, *args, **kw):
        seen.append((kw["hard"], net_a.pool_in_training))
        return loss(net_a, *args, **kw)

    monkeypatch.setattr(procedure, "training_loss", spy)
    # a budget the first step already runs past (its progress by time is far above 1), as the last step of a
    # run does when the last epoch's evaluation took the run past its budget (a benchmark run lost 0.15 of part mIoU to it)
    training.train(training.TrainConfig(max_minutes=1e-9, a_segments=5.0, a_segments_from=1.0, **SMALL), tmp_path / "never", quiet=True)
    assert seen == [(False, False)]
    seen.clear()
    training.train(training.TrainConfig(max_minutes=1e-9, a_segments=5.0, a_segments_from=0.5, hard_from=0.5, **SMALL), tmp_path / "late",
                   quiet=True)
    assert seen == [(True, True)]


def test_the_usage_floor_acts_from_usage_from_on_and_bad_values_are_refused(tmp_path, monkeypatch):
    from deeprig_lite import procedure

    seen, loss = [], procedure.training_loss

    def spy(*args, **kw):
        seen.append((kw["usage"], kw["usage_floor"]))
        return loss(*args, **kw)

    monkeypatch.setattr(procedure, "training_loss", spy)
    training.train(training.TrainConfig(epochs=2, usage=0.5, usage_floor=0.02, usage_from=0.5, **SMALL), tmp_path / "run", quiet=True)
    assert seen == [(0.0, 0.02)] * 4 + [(0.5, 0.02)] * 4  # 8 steps: the floor from step 4 (progress 4/8) on
    for bad in (dict(usage=-1.0), dict(usage_floor=1.0), dict(usage_from=1.5)):
        with pytest.raises(ValueError, match="usage"):
            training.TrainConfig(**bad, **SMALL).resolved()


def test_the_rig_kept_is_the_moving_average_of_the_weights_from_the_end_of_re_seeding(tmp_path, monkeypatch):
    from deeprig_lite import procedure

    raw, loss = [], procedure.training_loss

    def spy(net_a, net_b, *args, **kw):  # the raw parameters as each step starts: where the step before left them
        raw.append({**{f"net_a.{k}": v.clone() for k, v in net_a.state_dict().items()}, **{f"net_b.{k}": v.clone() for k, v in net_b.state_dict().items()}})
        return loss(net_a, net_b, *args, **kw)

    monkeypatch.setattr(procedure, "training_loss", spy)
    base = dict(reseed_every=2, reseed_until=0.5, ema=0.6, **{**SMALL, "steps_per_epoch": 1})
    res = training.train(training.TrainConfig(epochs=10, **base), tmp_path / "run", quiet=True)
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
    loaded, _ = training.load_run(tmp_path / "run")
    for n, v in loaded.state_dict().items():
        assert torch.equal(v, res["rig"].state_dict()[n]), n
    # resumed for two more steps: the average goes on from the one saved
    raw.clear()
    again = training.train(training.TrainConfig(epochs=12, **base), tmp_path / "run", resume=True, quiet=True)
    raw[0:0] = [None] * 10  # the spy's records: raw[10] and raw[11], the parameters after steps 10 and 11
    raw.append(torch.load(tmp_path / "run" / "checkpoints" / "last.pt", weights_only=False)["model"])
    want = average(11, 12, want)
    for n in names:
        torch.testing.assert_close(again["rig"].state_dict()[n], want[n])
    assert training.TrainConfig(recipe="parts").resolved().ema == 0.98 and training.TrainConfig(recipe="parts", data="x.npz").resolved().ema == 0
    with pytest.raises(ValueError, match="ema"):
        training.TrainConfig(ema=1.0).resolved()


def test_learning_rate_falls_over_the_last_30_percent_or_from_lr_fall_from_when_asked(tmp_path):
    res = training.train(training.TrainConfig(epochs=6, lr=1e-3, lr_final=0.1, **SMALL), tmp_path / "run", quiet=True)
    lrs = [h["lr"] for h in res["history"]]
    assert lrs[0] == pytest.approx(1e-3)  # constant for the first 70 % of the steps
    assert lrs[-1] < 0.3e-3 and lrs == sorted(lrs, reverse=True)
    assert lrs[3] == pytest.approx(1e-3)  # epoch 4 ends at 15/24 of the steps: before 70 %
    early = training.train(training.TrainConfig(epochs=6, lr=1e-3, lr_final=0.1, lr_fall_from=0.5, **SMALL), tmp_path / "early", quiet=True)
    lrs = [h["lr"] for h in early["history"]]
    assert lrs[2] == pytest.approx(1e-3) and lrs[3] == pytest.approx(1e-3 * (1 - 0.9 * (15 / 24 - 0.5) / 0.5))  # falling from 50 %
    with pytest.raises(ValueError, match="lr_final"):
        training.TrainConfig(lr_final=0.0, **SMALL).resolved()
    with pytest.raises(ValueError, match="lr_fall_from"):
        training.TrainConfig(lr_fall_from=1.0, **SMALL).resolved()


def test_hard_rendering_uses_argmax_weights_with_the_soft_gradient():
    from deeprig_lite import networks, procedure, skinning

    torch.manual_seed(0)
    net_a, net_b = networks.NetworkA(m=3), networks.make_network_b(m=3, n=2, design="keypoints", seed=0)
    stack = torch.rand(2, 3, 4, 32, 32)
    soft = procedure.procedure_a(net_a, net_b, stack)
    hard = procedure.procedure_a(net_a, net_b, stack, hard=True)
    torch.testing.assert_close(hard.weights, soft.weights)  # the returned weights stay soft
    onehot = torch.nn.functional.one_hot(soft.weights.argmax(1), 3).permute(0, 3, 1, 2).float()
    ref = skinning.render_eq32(stack[:, 0], onehot, hard.tinv)
    torch.testing.assert_close(hard.output, ref)
    assert (hard.output - soft.output).abs().max() > 1e-3
    procedure.l2(hard.output, stack[:, 1:]).backward()
    g = net_a.weights_out.weight.grad
    assert g is not None and g.abs().sum() > 0  # the gradient reaches Network A through the soft weights


def test_gumbel_sampled_rendering_breaks_shared_pixels_apart():
    from deeprig_lite import networks, procedure, skinning

    g = torch.Generator().manual_seed(0)
    half = torch.zeros(1, 3, 64, 64)
    half[:, :2] = 0.5  # every pixel shared by channels 0 and 1
    draws = torch.stack([procedure.gumbel_sample(half, 0.5, g) for _ in range(50)])  # (50, 1, 3, 64, 64)
    torch.testing.assert_close(draws.sum(2), torch.ones(50, 1, 64, 64))  # each sample is a partition of unity
    assert draws[:, :, 2].max() < 1e-6  # a channel with no weight is never drawn
    assert abs(float(draws[:, :, 0].mean()) - 0.5) < 0.02  # on average the shares are kept ...
    assert float((draws[:, :, 0] - 0.5).abs().mean()) > 0.3  # ... but a single draw mostly picks one of the two
    onehot = torch.nn.functional.one_hot(torch.randint(0, 3, (1, 64, 64), generator=g), 3).permute(0, 3, 1, 2).float()
    torch.testing.assert_close(procedure.gumbel_sample(onehot, 0.5, g), onehot)  # owned pixels stay with their channel
    # in Procedure A: the rendered output changes with the draw, the returned weights do not
    torch.manual_seed(0)
    net_a, net_b = networks.NetworkA(m=3), networks.make_network_b(m=3, n=2, design="keypoints", seed=0)
    stack = torch.rand(2, 3, 4, 32, 32)
    soft = procedure.procedure_a(net_a, net_b, stack)
    a = procedure.procedure_a(net_a, net_b, stack, sample=0.5, generator=torch.Generator().manual_seed(1))
    b = procedure.procedure_a(net_a, net_b, stack, sample=0.5, generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close(a.weights, soft.weights)
    assert (a.output - b.output).abs().max() > 1e-3
    ref = skinning.render_eq32(stack[:, 0], procedure.gumbel_sample(soft.weights, 0.5, torch.Generator().manual_seed(1)), a.tinv)
    torch.testing.assert_close(a.output, ref)
    procedure.l2(a.output, stack[:, 1:]).backward()
    assert net_a.weights_out.weight.grad.abs().sum() > 0  # the draw is differentiable in the weights
    with pytest.raises(ValueError, match="sample"):
        training.TrainConfig(sample=-1.0, **SMALL).resolved()


def test_removal_cost_is_zero_for_a_channel_that_moves_like_its_neighbour():
    from deeprig_lite import characters, procedure, skinning, transforms

    torch.manual_seed(0)
    d = characters.generate(2, characters.CharacterConfig(size=32, n=2), seed=3)
    stack = torch.cat([d["bind"][:, None], d["targets"]], 1)
    w = torch.softmax(10 * torch.randn(2, 5, 32, 32), 1)  # nearly one-hot
    tinv = transforms.to_pixel(transforms.rigid(0.5 * torch.randn(2, 2, 5), 0.2 * torch.randn(2, 2, 5), 0.2 * torch.randn(2, 2, 5)), 32, 32)
    tinv[:, :, 2] = tinv[:, :, 4]  # channel 2 moves exactly like channel 4 ...
    w[:, 0] += w[:, 2]  # ... and shares channel 4's pixels, half and half
    w[:, 2] = w[:, 4] / 2
    w[:, 4] = w[:, 2]
    for comp in skinning.COMPOSITES:
        out = procedure.ProcedureOutput(skinning.render_eq32(stack[:, 0], w, tinv, composite=comp), w, tinv)
        fitted = torch.cat([stack[:, :1], out.output], 1)  # targets these weights and moves fit exactly
        costs = training.removal_costs(out, fitted, comp)
        assert costs.shape == (5,)
        # either copy can go: the other takes its pixels and moves them the same way
        assert costs[[2, 4]].abs().max() < 0.02 * costs[[0, 1, 3]].min(), costs
        assert costs[[0, 1, 3]].min() > 1e-4  # the others move differently: taking them away costs


def test_channel_fit_counts_won_pixels_when_asked():
    from deeprig_lite import procedure, transforms

    stack = torch.rand(2, 3, 4, 16, 16)
    stack[:, :, 3] = 1.0
    logits = torch.zeros(2, 4, 16, 16)
    logits[:, 0] = 0.1  # channel 0 wins every pixel by a hair; all four hold about the same mass
    w = torch.softmax(logits, 1)
    out = procedure.ProcedureOutput(stack[:, 1:], w, transforms.identity(2, 2, 4))
    soft, _ = training.channel_fit(out, stack)
    won, _ = training.channel_fit(out, stack, won=True)
    assert soft.min() > 0.2
    torch.testing.assert_close(won, torch.tensor([1.0, 0.0, 0.0, 0.0]))


def _before_a_split(net, bind, labels, inside, steps=60):
    """The state a re-seeding meets: Network A trained to `labels` (channels 0 and 1), channel 2 made a copy of channel 1."""
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    for _ in range(steps):
        ce = torch.nn.functional.cross_entropy(net.weight_logits(net.logits(bind), bind), labels, reduction="none")[inside]
        opt.zero_grad()
        ce.mean().backward()
        opt.step()
    for param in (net.weights_out.weight, net.weights_out.bias):  # the re-seeding's own copy, without its noise
        training._copy_rows(param, None, [2], [1], 0.0, None)


def test_a_reseeded_copy_is_taught_the_far_half_of_its_sources_region():
    from deeprig_lite import networks

    S = 32
    fg = torch.zeros(1, 1, S, S)
    fg[0, 0, 8:24, 4:12] = 1  # the body: a block on the left
    fg[0, 0, 14:18, 12:30] = 1  # an arm reaching right from it
    w = torch.zeros(1, 3, S, S)
    w[0, 0] = 1
    w[0, 0, 14:18, 12:30] = 0
    w[0, 1, 14:18, 12:30] = 1  # channel 1 holds the arm, channel 2 is dead
    target, where = training.split_targets(w, fg, [(2, 1)])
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
    after = training.teach_split(net, bind, target, where, [2], steps=300)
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
        net.active[5] = False  # a switched-off channel keeps -inf
        lab = net(bind).argmax(1)
    target = torch.where(torch.rand(lab.shape, generator=torch.Generator().manual_seed(1)) < 0.5, lab, 2)  # (4, S, S)
    mask = bind[:, 3] > 0.5
    ref, before = copy.deepcopy(net), net.weights_out.weight.detach().clone()
    with torch.no_grad():
        feats = ref.features(bind)

    def ce():  # the cross-entropy the layer's output goes through, every step
        return torch.nn.functional.cross_entropy(ref.weight_logits(ref.output_logits(feats, bind.shape[-2:])[:, :6], bind), target,
                                                 reduction="none")[mask].mean()

    want = training._train_rows(ref.weights_out, [2, 4], ce, 20, 1e-2)
    got = training.teach_split(net, bind, target, mask, [2, 4], steps=20)
    assert abs(got - want) < 1e-4 * want
    torch.testing.assert_close(net.weights_out.weight, ref.weights_out.weight, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(net.weights_out.bias, ref.weights_out.bias, rtol=1e-4, atol=1e-5)
    moved = (net.weights_out.weight - before).flatten(1).abs().amax(1) > 0  # (6,) only the taught rows
    assert moved.tolist() == [False, False, True, False, True, False]
    assert training.teach_split(net, bind, target, torch.zeros_like(mask), [2]) == 0.0  # nothing to teach: nothing changes
    torch.testing.assert_close(net.weights_out.bias, ref.weights_out.bias, rtol=1e-4, atol=1e-5)


def test_the_events_judge_by_network_as_weights_alone():
    d = characters.generate(4, characters.CharacterConfig(size=32, n=2), seed=6)
    stacks = training.stack_of(d)
    torch.manual_seed(0)
    rig = training.Rig(training.TrainConfig(**{**SMALL, "size": 32, "m": 6}).resolved()).eval()
    weights, share = training._won_shares(rig, stacks)
    with torch.no_grad():
        out = rig.procedure(stacks)
    torch.testing.assert_close(weights, out.weights)
    torch.testing.assert_close(share, training.channel_fit(out, stacks, won=True)[0])
    torch.testing.assert_close(share.sum(), torch.tensor(1.0))


def test_teaching_a_split_moves_whole_superpixels_when_network_a_pools():
    from deeprig_lite import characters, networks

    d = characters.generate(1, characters.CharacterConfig(size=64, n=1), seed=5)
    bind, parts = d["bind"], d["parts"][0]
    arm = (parts >= 3) & (parts <= 5)  # the left arm: upper arm, forearm, hand
    w = torch.stack([((parts >= 0) & ~arm).float(), arm.float(), torch.zeros_like(arm, dtype=torch.float)])[None]
    fg = (parts >= 0).float()[None, None]
    target, where = training.split_targets(w, fg, [(2, 1)])
    torch.manual_seed(0)
    net = networks.NetworkA(m=3, segments=5.0)
    _before_a_split(net, bind, w.argmax(1), fg[:, 0] > 0)
    training.teach_split(net, bind, target, where, [2], steps=300)
    with torch.no_grad():
        wt = net(bind)
    torch.testing.assert_close(networks.segment_mean(wt, net.segments(bind)), wt, atol=1e-4, rtol=0)  # one value per superpixel
    lab = wt.argmax(1)[0]
    assert (lab[(target[0] == 2) & where[0]] == 2).float().mean() > 0.9  # the hand end of the arm went to the new channel
    assert (lab[(target[0] == 1) & where[0]] == 2).float().mean() < 0.3  # the shoulder end stayed with the source
    assert (lab[(parts >= 0) & ~arm] == 0).all()  # and the body with its channel


def test_a_reseeded_copys_keypoint_is_taught_to_the_centre_of_its_half():
    from deeprig_lite import characters, networks, transforms

    S = 32
    d = characters.generate(4, characters.CharacterConfig(size=S, n=1), seed=3)
    names = d["part_names"]
    hand = names.index("l_hand")
    target = d["parts"].clone()  # (4, S, S) the copy (channel 3) is to take the left hand ...
    where = target == hand
    target[where] = 3
    torch.manual_seed(0)
    net = networks.KeypointNetworkB(networks.NetworkBConfig(m=4, n=1, design="keypoints"))
    before = {k: v.clone() for k, v in net.state_dict().items()}
    with torch.no_grad():
        kp0 = net.keypoints(d["bind"])[0]  # (4, 4, 2)
    xy = transforms.pixel_grid(S, S)
    centre = torch.einsum("bhw,hwc->bc", where.float(), xy) / where.sum((1, 2))[:, None]
    centre = (2 * centre + 1) / S - 1  # (4, 2) normalised: where the hand is in each bind image
    err = training.teach_keypoints(net, d["bind"], target, where, [3], steps=300, lr=3e-2)
    with torch.no_grad():
        kp = net.keypoints(d["bind"])[0]
    # towards the hand (an untrained network's features place it only roughly: 0.86 -> 0.56 normalised units)
    assert (kp[:, 3] - centre).norm(dim=-1).mean() < 0.75 * (kp0[:, 3] - centre).norm(dim=-1).mean()
    assert err == pytest.approx(float((kp[:, 3] - centre).square().sum(-1).mean()), rel=0.5)
    torch.testing.assert_close(kp[:, :3], kp0[:, :3])  # the other joints' keypoints do not move ...
    changed = [k for k, v in net.state_dict().items() if not torch.equal(v, before[k])]
    assert changed == ["out.weight", "out.bias"], changed  # ... only the output layer's row of the copy's heatmap learned
    rows = torch.ones(net.out.weight.shape[0], dtype=torch.bool)
    rows[3] = False
    assert torch.equal(net.out.weight[rows], before["out.weight"][rows]) and torch.equal(net.out.bias[rows], before["out.bias"][rows])


def test_split_gains_pick_the_channel_that_holds_two_parts_moving_apart():
    from deeprig_lite import characters, procedure, skinning, transforms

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
    out = procedure.ProcedureOutput(None, w, tinv, None, None)
    gain = training.split_gains(out, stack, steps=5, lr=0.01, samples=4, composite="normalized", size=0)
    assert gain.shape == (15,) and int(gain.argmax()) == shin, gain
    assert gain[shin] > 0.1 and (gain[torch.arange(15) != shin] < 0.3 * gain[shin]).all(), gain  # a shared chest gains nothing
    # cuts: the centroid's gains first; the shin + foot channel gains more when its far side is cut smaller (the foot alone)
    cut = training.split_gains(out, stack, steps=5, lr=0.01, samples=4, composite="normalized", size=0, cuts=(None, 0.2))
    assert cut.shape == (2, 15) and torch.equal(cut[0], gain) and cut[1, shin] > 1.5 * gain[shin], cut[:, shin]
    # pooled to a smaller side and on fewer samples: the same shapes, finite
    assert torch.isfinite(training.split_gains(out, stack, steps=2, samples=2, composite="normalized", size=16)).all()
    # only the free joints are refined
    free = torch.zeros(4, 15, dtype=torch.bool)
    free[:, shin] = True
    moved = procedure.refine_transforms(d["bind"], w, tinv, targets, 3, 0.01, "normalized", free=free)
    assert torch.equal(moved[:, :, ~free[0]], tinv[:, :, ~free[0]]) and not torch.equal(moved[:, :, shin], tinv[:, :, shin])


def test_a_training_run_splits_by_gain(tmp_path, monkeypatch):
    gains, calls = [], []  # the gains computed, and per re-seeding call (the scores it ranked sources by, the gains just computed)
    split_gains, reseed = training.split_gains, training.reseed_dead_channels

    def spy_gains(*args, **kwargs):
        gains.append(split_gains(*args, **kwargs))
        return gains[-1]

    def spy_reseed(rig, opt, share, blame, *args, **kwargs):
        def score():  # what the re-seeding ranks the sources by, when it asks for it
            value = blame() if callable(blame) else blame
            calls.append((value.clone(), gains[-1] if gains and len(gains) > sum(g is not None for _, g in calls) else None))
            return value
        return reseed(rig, opt, share, score, *args, **kwargs)

    monkeypatch.setattr(training, "split_gains", spy_gains)
    monkeypatch.setattr(training, "reseed_dead_channels", spy_reseed)
    cfg = training.TrainConfig(epochs=6, reseed_every=4, reseed_share=0.1, reseed_source="gain", gain_steps=2, gain_samples=2,
                               **{**SMALL, "m": 8})
    training.train(cfg, tmp_path / "run", quiet=True)
    events = [e for e in _losses(tmp_path / "run") if "reseeded" in e]
    assert gains and len(gains) == len(events)  # the gains are computed when a split is due, and only then ...
    # ... and the sources are ranked by them (one row: the centroid's cut, the only one tried without gain_cuts)
    assert all(g.shape == (1, 8) and torch.equal(blame, g[0]) for blame, g in calls if g is not None)


def test_a_training_run_makes_each_split_at_its_best_cut(tmp_path, monkeypatch):
    gains, taught = [], []  # the gains of each cut per event, and the cuts each taught split was made with
    split_gains, split = training.split_gains, training.split_targets

    def spy_gains(*args, **kwargs):
        gains.append(split_gains(*args, **kwargs))
        return gains[-1]

    def spy_split(weights, fg, pairs, union=False, cuts=None):
        if not any(new >= weights.shape[1] for new, _ in pairs):  # (not one of split_gains' candidates)
            taught.append((list(pairs), dict(cuts or {})))
        return split(weights, fg, pairs, union=union, cuts=cuts)

    monkeypatch.setattr(training, "split_gains", spy_gains)
    monkeypatch.setattr(training, "split_targets", spy_split)
    cfg = training.TrainConfig(epochs=6, reseed_every=4, reseed_share=0.1, reseed_source="gain", gain_steps=2, gain_samples=2,
                               gain_cuts=(0.2, 0.35), reseed_teach=2, **{**SMALL, "m": 8})
    training.train(cfg, tmp_path / "run", quiet=True)
    assert gains and len(gains) == len(taught) and all(g.shape == (3, 8) for g in gains)
    options = (None, 0.2, 0.35)
    made = [cuts[d] for g, (pairs, cuts) in zip(gains, taught) for d, k in pairs]
    assert made == [options[int(g[:, k].argmax())] for g, (pairs, _) in zip(gains, taught) for _, k in pairs]
    assert any(c is not None for c in made), made  # (a check that can fail: some split was not at the centroid)


def test_colour_cuts_find_the_channel_that_holds_two_parts_and_cut_it_at_their_boundary():
    from deeprig_lite import characters

    d = characters.generate(6, characters.CharacterConfig(size=64), seed=5)
    names = d["part_names"]
    w = characters.idealised_weights(d["parts"])  # (6, 15, S, S) the true parts ...
    shin, foot, hand, arm, chest = (names.index(k) for k in ("r_shin", "r_foot", "l_hand", "l_forearm", "chest"))
    w[:, shin] += w[:, foot]  # ... with the foot in the shin's channel
    w[:, foot] = 0
    w[:, arm] += w[:, hand]  # ... and the hand in the forearm's
    w[:, hand] = 0
    contrast, at = training.colour_cuts(d["bind"], w)
    assert contrast.shape == (15,) and at.shape == (6, 15)
    assert set(torch.argsort(contrast, descending=True)[:2].tolist()) == {shin, arm}, contrast  # the two fused channels first
    assert contrast[foot] == 0 and contrast[hand] == 0  # channels with no region have no cut
    # the cut each sample asks for gives the copy (almost) the foot: split_targets with the per-sample fractions
    target, mask = training.split_targets(w, d["bind"][:, 3:4], [(foot, shin)], cuts={foot: at[:, shin]})
    copy, true_foot = target == foot, d["parts"] == foot
    iou = (copy & true_foot).sum((1, 2)) / (copy | true_foot).sum((1, 2))
    assert (iou > 0.6).all(), iou
    half, _ = training.split_targets(w, d["bind"][:, 3:4], [(foot, shin)])  # the centroid's cut gives it much of the shin too
    iou_half = ((half == foot) & true_foot).sum((1, 2)) / ((half == foot) | true_foot).sum((1, 2))
    assert iou.mean() > iou_half.mean() + 0.2, (iou, iou_half)
    # a one-colour region scores nothing whatever the cut: two channels that share a one-colour character
    flat = torch.zeros(1, 4, 16, 16)
    flat[0, :, 2:14, 6:10] = torch.tensor([0.8, 0.2, 0.2, 1.0])[:, None, None]
    two = torch.zeros(1, 2, 16, 16)
    two[0, 0, 2:14] = 1.0
    assert float(training.colour_cuts(flat, two)[0][0]) < 1e-10
    flat[0, :3, 10:14, 6:10] = torch.tensor([0.1, 0.1, 0.9])[:, None, None]  # its far end another colour: a high score, cut there
    c, f = training.colour_cuts(flat, two)
    assert float(c[0]) > 0.1 and abs(float(f[0, 0]) - 16 / 48) < 0.06, (c, f)


def test_a_training_run_splits_by_colour_at_each_sample_s_best_cut(tmp_path, monkeypatch):
    scores, ranked, taught = [], [], []  # the colour contrasts and cuts computed, what the re-seeding ranked by, the cuts taught
    colour_cuts, split, reseed = training.colour_cuts, training.split_targets, training.reseed_dead_channels

    def spy_cuts(*args, **kwargs):
        scores.append(colour_cuts(*args, **kwargs))
        return scores[-1]

    def spy_reseed(rig, opt, share, blame, *args, **kwargs):
        def score():
            ranked.append(blame() if callable(blame) else blame)
            return ranked[-1]
        return reseed(rig, opt, share, score, *args, **kwargs)

    def spy_split(weights, fg, pairs, union=False, cuts=None):
        taught.append((list(pairs), dict(cuts or {}), weights.shape[0]))
        return split(weights, fg, pairs, union=union, cuts=cuts)

    monkeypatch.setattr(training, "colour_cuts", spy_cuts)
    monkeypatch.setattr(training, "reseed_dead_channels", spy_reseed)
    monkeypatch.setattr(training, "split_targets", spy_split)
    cfg = training.TrainConfig(epochs=6, reseed_every=4, reseed_share=0.1, reseed_source="colour", reseed_teach=2, **{**SMALL, "m": 8})
    training.train(cfg, tmp_path / "run", quiet=True)
    events = [e for e in _losses(tmp_path / "run") if "reseeded" in e]
    assert scores and len(scores) == len(ranked) == len(events) == len(taught)  # computed when a split is due, and only then
    for (contrast, at), value, (pairs, cuts, B) in zip(scores, ranked, taught):
        assert torch.equal(value, contrast) and at.shape == (B, 8)  # the sources ranked by the contrast ...
        assert all(torch.equal(cuts[d], at[:, k]) for d, k in pairs)  # ... each split at its samples' own cuts of the source
    assert any(float(contrast.max()) > 0 for contrast, _ in scores)


def _kill(rig, j):
    """Channel j of Network A wins no pixel: its output row's bias far below the others'."""
    with torch.no_grad():
        rig.net_a.weights_out.bias[j] = -50.0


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


def test_final_splits_give_a_dead_channel_the_far_side_of_the_most_two_coloured_channel():
    from deeprig_lite import characters

    d = characters.generate(8, characters.CharacterConfig(size=32, n=2), seed=11)
    stacks = training.stack_of(d)
    names = d["part_names"]
    shin, foot = names.index("l_shin"), names.index("l_foot")
    rig = training.Rig(training.TrainConfig(**{**SMALL, "size": 32, "m": 15}).resolved())
    owner = torch.arange(15)  # channel j holds part j, the shin's channel the foot too, and the foot's channel nothing
    owner[foot] = shin
    rig.net_a = _PartsNetworkA(d["parts"], owner)
    a_before = {k: v.clone() for k, v in rig.net_a.state_dict().items()}
    b_last, rows = training._joint_rows(rig.net_b, [foot])
    made = training.final_splits(rig, stacks, events=3, min_share=0.01, teach_steps=10, seed=1)
    assert made == [(foot, shin)], made  # the dead channel split the two-coloured shin + foot ...
    with torch.no_grad():
        lab = rig.procedure(stacks).weights.argmax(1)
    copy, true_foot = lab == foot, d["parts"] == foot
    iou = (copy & true_foot).sum((1, 2)) / (copy | true_foot).sum((1, 2))
    assert iou.mean() > 0.7, iou  # ... at the colour boundary: the copy is (nearly) the foot
    assert training.final_splits(rig, stacks, events=3) == []  # nothing dead now: nothing made
    keep = torch.ones(15, dtype=torch.bool)
    keep[foot] = False
    assert torch.equal(rig.net_a.weights_out.weight[keep], a_before["weights_out.weight"][keep])  # only the copy's row learned
    _, rows_src = training._joint_rows(rig.net_b, [shin])
    torch.testing.assert_close(b_last.bias[rows], b_last.bias[rows_src])  # Network B moves the copy as its source


def test_final_splits_teach_the_copy_on_the_whole_character_or_on_its_sources_pixels(monkeypatch):
    d = characters.generate(8, characters.CharacterConfig(size=32, n=2), seed=11)
    stacks = training.stack_of(d)
    names = d["part_names"]
    shin, foot = names.index("l_shin"), names.index("l_foot")
    inside = procedure.bind_foreground(stacks)[:, 0] > 0.5  # (8, S, S)
    seen, teach = [], training.teach_split
    monkeypatch.setattr(training, "teach_split", lambda net_a, bind, target, mask, *a: (seen.append((mask, target)), teach(net_a, bind, target,
                                                                                                                             mask, *a))[1])
    results = {}
    for teach_on in ("character", "source"):
        rig = training.Rig(training.TrainConfig(**{**SMALL, "size": 32, "m": 15}).resolved())
        owner = torch.arange(15)
        owner[foot] = shin
        rig.net_a = _PartsNetworkA(d["parts"], owner)
        with torch.no_grad():
            lab = rig.net_a(stacks[:, 0]).argmax(1)  # (8, S, S) the labels before
        source = inside & (lab == shin)  # the shin channel's pixels: shin and foot
        assert source.sum() > (inside & (d["parts"] == shin)).sum()
        seen.clear()
        results[teach_on] = training.final_splits(rig, stacks, events=1, teach_steps=10, seed=1, teach_on=teach_on)
        (mask, target), = seen
        assert torch.equal(mask, inside if teach_on == "character" else source), teach_on
        assert torch.equal(target[inside & ~source], lab[inside & ~source])  # outside the source: the labels as they were
        assert set(target[source].unique().tolist()) == {shin, foot}  # the source's pixels: its two sides
    assert results["character"] == results["source"] == [(foot, shin)]
    with pytest.raises(ValueError, match="teach_on"):
        training.final_splits(rig, stacks, events=1, teach_on="everywhere")


def _foot_channel_on_the_chest(rows: int):
    """Eight 32² characters, their stacks, and a rig whose shin channel holds the foot too while the foot's channel shares the chest
    with the chest's channel on the image's upper `rows` (`_PartsNetworkA`): `(d, stacks, shin, foot, chest, rig)`."""
    from deeprig_lite import characters

    d = characters.generate(8, characters.CharacterConfig(size=32, n=2), seed=11)
    names = d["part_names"]
    shin, foot, chest = names.index("l_shin"), names.index("l_foot"), names.index("chest")
    rig = training.Rig(training.TrainConfig(**{**SMALL, "size": 32, "m": 15}).resolved())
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
    share, _ = training.channel_fit(out, stacks, won=True)
    assert (share >= 0.01).all() and share[foot] < share[chest]  # no channel dead: without merges nothing is made
    assert training.final_splits(copy.deepcopy(rig), stacks, events=3) == []
    made = training.final_splits(rig, stacks, events=3, merge_ratio=3.0)
    assert made and made[0] == (foot, shin), made  # the smaller chest channel is freed and splits the shin + foot
    with torch.no_grad():
        lab = rig.procedure(stacks).weights.argmax(1)
    true_foot, true_chest = d["parts"] == foot, d["parts"] == chest
    assert ((lab == foot) & true_foot).sum() / true_foot.sum() > 0.6  # the freed channel is the foot now ...
    assert ((lab == chest) & true_chest).sum() / true_chest.sum() > 0.9  # ... and the chest is one channel's again


def test_final_splits_with_a_weak_share_re_seed_a_weak_channel_only_where_the_labels_get_more_of_one_colour():
    d, stacks, shin, foot, chest, rig = _foot_channel_on_the_chest(rows=10)  # the foot's channel: a strip of the chest
    with torch.no_grad():
        share = training.channel_fit(rig.procedure(stacks), stacks, won=True)[0]
    assert 0.01 <= share[foot] < 0.05 and share.min() >= 0.01, share  # weak, not dead: the default leaves it
    assert training.final_splits(copy.deepcopy(rig), stacks, events=3) == []
    made = training.final_splits(rig, stacks, events=3, dead_share=0.05)
    assert made == [(foot, shin)], made  # the weak channel splits the two-coloured shin + foot, once
    with torch.no_grad():
        lab = rig.procedure(stacks).weights.argmax(1)
    true_foot, true_chest = d["parts"] == foot, d["parts"] == chest
    assert ((lab == foot) & true_foot).sum() / ((lab == foot) | true_foot).sum() > 0.6  # the copy is the foot now ...
    assert ((lab == chest) & true_chest).sum() / true_chest.sum() > 0.9  # ... and the chest is one channel's again
    # a rig whose every part has a channel: re-seeding its small hands and feet would fuse them into their neighbours
    whole = training.Rig(training.TrainConfig(**{**SMALL, "size": 32, "m": 15}).resolved())
    whole.net_a = _PartsNetworkA(d["parts"], torch.arange(15))
    before = copy.deepcopy(whole.state_dict())
    assert training.final_splits(whole, stacks, events=3, dead_share=0.05) == []
    assert training.final_splits(whole, stacks, events=3, dead_share=0.05, merge_ratio=1.5) == []  # nor is a part freed (the recipe's)
    assert all(torch.equal(v, whole.state_dict()[k]) for k, v in before.items())


def test_final_recuts_move_a_boundary_that_fell_inside_a_part_to_the_parts_colour_boundary():
    from deeprig_lite import characters

    d = characters.generate(8, characters.CharacterConfig(size=64, n=2), seed=11)
    stacks = training.stack_of(d)
    names = d["part_names"]
    shin, foot = names.index("l_shin"), names.index("l_foot")
    true = torch.nn.functional.one_hot(d["parts"] + 1, 16).permute(0, 3, 1, 2)[:, 1:].float()  # (8, 15, S, S) the true parts
    sel, along = training._principal_axis(true, procedure.bind_foreground(stacks), shin)
    lower = (sel & (along > 0)).float()[:, None]  # (8, 1, S, S) the shin's far half, a 17th feature ...
    rig = training.Rig(training.TrainConfig(**{**SMALL, "size": 64, "m": 15}).resolved())
    rig.net_a = _PartsNetworkA(d["parts"], torch.arange(15), extra=lower)
    with torch.no_grad():
        rig.net_a.weights_out.weight[foot, 16, 0, 0] = 2.0  # ... where the foot's channel wins: the boundary is inside the shin
    a_before = {k: v.clone() for k, v in rig.net_a.state_dict().items()}

    def ious():
        with torch.no_grad():
            lab = rig.procedure(stacks).weights.argmax(1)
        return [float(((lab == p) & (d["parts"] == p)).sum() / ((lab == p) | (d["parts"] == p)).sum()) for p in (shin, foot)]

    assert max(ious()) < 0.75
    made = training.final_recuts(rig, stacks, events=4, teach_steps=30)
    assert (shin, foot) in made, made  # the pair was re-cut ...
    assert min(ious()) > 0.9, ious()  # ... at the colour boundary between the shin and the foot
    moved = sorted({c for pair in made for c in pair})
    keep = torch.ones(15, dtype=torch.bool)
    keep[moved] = False
    assert torch.equal(rig.net_a.weights_out.weight[keep], a_before["weights_out.weight"][keep])  # only the pairs' rows learned
    rig.net_a.load_state_dict(a_before)  # a re-cut the output layer cannot draw is undone: one step leaves it short of min_gain
    before = {k: v.clone() for k, v in rig.state_dict().items()}
    assert training.final_recuts(rig, stacks, events=1, teach_steps=1, min_gain=0.5) == []
    assert all(torch.equal(v, before[k]) for k, v in rig.state_dict().items())


def test_a_final_split_that_takes_its_source_s_whole_region_is_undone(tmp_path):
    rig = training.train(training.TrainConfig(epochs=2, **{**SMALL, "size": 32, "m": 6}), tmp_path / "run", quiet=True)["rig"]
    from deeprig_lite import characters

    stacks = training.stack_of(characters.generate(8, characters.CharacterConfig(size=32, n=2), seed=11))
    rig.eval()
    with torch.no_grad():
        share, _ = training.channel_fit(rig.procedure(stacks), stacks, won=True)
    assert (share < 0.01).any()  # (a short run leaves dead channels) ...
    before = {k: v.clone() for k, v in rig.state_dict().items()}
    made = training.final_splits(rig, stacks, events=3, teach_steps=10)
    with torch.no_grad():
        share_after, _ = training.channel_fit(rig.procedure(stacks), stacks, won=True)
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

    monkeypatch.setattr(training, "final_splits", spy_splits)
    monkeypatch.setattr(training, "final_recuts", spy_recuts)
    cfg = training.TrainConfig(epochs=2, reseed_teach=7, **{**SMALL, "m": 6, "final_splits": 2, "final_recuts": 5, "final_weak_share": 0.04,
                                                                   "final_merge_ratio": 2.5})
    res = training.train(cfg, tmp_path / "run", quiet=True)
    shape = torch.Size([training.FINAL_SPLIT_BATCHES * SMALL["batch_size"], 3, 4, 16, 16])
    # the splits, the re-cuts, and the splits again (for a channel the re-cuts left dead), the splits with the weak share and the
    # merge ratio; a round that changed the rig is followed by another (FINAL_ROUNDS) on fresh batches
    teach = training.FINAL_SPLIT_TEACH  # (not reseed_teach's 7)
    one_round = [(shape, 2, cfg.reseed_share, teach, 0.04, 2.5), (shape, 5, cfg.reseed_share), (shape, 2, cfg.reseed_share, teach, 0.04, 2.5)]
    rounds = training.FINAL_ROUNDS
    assert rounds >= 2 and [c[:6] for c in calls] == one_round * rounds
    assert seen[0] == seen[1] != seen[2] == seen[3]  # the second round's characters are new
    last, before = res["history"][-1], res["history"][-2]
    assert [list(p) for p in last["final_splits"]] == [[3, 0]] * 2 * rounds and [list(p) for p in last["final_recuts"]] == [[1, 2]] * rounds
    assert last["step"] == before["step"] and "test_loss" in last and "final_splits" not in before and last["final_rounds"] == rounds
    assert json.loads((tmp_path / "run" / "history.jsonl").read_text().splitlines()[-1])["final_splits"] == [[3, 0]] * 2 * rounds
    kept = training.load_run(tmp_path / "run")[0].state_dict()  # the split rig is what the run keeps ...
    for k, v in res["rig"].state_dict().items():
        assert torch.equal(kept[k], v), k
    ck = torch.load(tmp_path / "run" / "checkpoints" / "last.pt", weights_only=False)
    trained = (ck.get("ema_model") or ck["model"])["net_a.weights_out.bias"][3]  # ... and the rig training ended with is kept too
    assert abs(float(kept["net_a.weights_out.bias"][3]) - float(trained) - 2.0 * rounds) < 1e-5
    calls.clear()  # a round that changes nothing is the last (and re-cuts that change nothing call no second splits)
    changes = False
    res = training.train(cfg, tmp_path / "still", quiet=True)
    assert [c[:6] for c in calls] == one_round[:2] and "final_splits" not in res["history"][-1]
    calls.clear()  # a budget with no room left for a round as long as the first: one round
    changes = True
    monkeypatch.setattr(training, "final_recuts", lambda *a, **k: (time.sleep(1.0), spy_recuts(*a, **k))[1])
    res = training.train(dataclasses.replace(cfg, epochs=1_000_000, max_minutes=0.05), tmp_path / "budget", quiet=True)
    assert res["history"][-1]["final_rounds"] == 1 and [c[:6] for c in calls] == one_round
    calls.clear()  # off: no call, no record
    parts, on_file = training.TrainConfig(recipe="parts").resolved(), training.TrainConfig(recipe="parts", data="x.npz").resolved()
    assert (parts.final_splits, parts.final_recuts, parts.final_weak_share, parts.final_merge_ratio) == (3, 12, 0.03, 1.5)  # the
    assert (on_file.final_splits, on_file.final_recuts, on_file.final_weak_share, on_file.final_merge_ratio) == (0, 0, 0.0, 0.0)
    # recipe's, in the stream, not on a file
    res = training.train(training.TrainConfig(epochs=1, **{**SMALL, "m": 6}), tmp_path / "off", quiet=True)
    assert calls == [] and all("final_splits" not in h and "final_recuts" not in h for h in res["history"])


def test_a_time_budget_keeps_room_for_the_events_after_training():
    want = training.FINAL_EVAL_SECONDS + training.FINAL_SPLIT_SECONDS + training.FINAL_RECUT_SECONDS
    want += training.FINAL_ROUND_SECONDS * (training.FINAL_ROUNDS - 1)
    assert training.event_reserve(training.TrainConfig(max_minutes=60.0).resolved()) == want  # 10 + 10 + 20 + 15 per further round
    assert training.event_reserve(training.TrainConfig(max_minutes=10.0).resolved()) == min(want, 90.0) == 90.0  # at most 15 %
    assert training.event_reserve(training.TrainConfig(max_minutes=1.0).resolved()) == 9.0
    assert training.event_reserve(training.TrainConfig(max_minutes=60.0, final_recuts=0).resolved()) == want - training.FINAL_RECUT_SECONDS
    assert training.event_reserve(training.TrainConfig(max_minutes=10.0, recipe="thesis").resolved()) == 10.0  # no events: the closing
    assert training.event_reserve(training.TrainConfig(max_minutes=10.0, data="x.npz").resolved()) == 10.0  # evaluation's 10 s
    assert training.event_reserve(training.TrainConfig().resolved()) == 0.0  # no budget


@pytest.mark.parametrize("field, value, msg", [
    ("composite", "over", "composite must be one of"),
    ("gain_cuts", (0.3, 1.0), "gain_cuts must be fractions"),
    ("gain_steps", 0, "gain_steps and gain_samples must be >= 1"),
    ("gain_size", -1, "gain_size >= 0"),
    ("hard_from", 0.0, "hard_from and reseed_until"),
    ("reseed_until", 1.5, "hard_from and reseed_until"),
    ("edge_sigma", 0.0, "edge_sigma > 0"),
    ("reseed_teach", -1, "reseed_teach must be >= 0"),
    ("reseed_trial", -1, "reseed_trial must be >= 0"),
    ("reseed_source", "area", "reseed_source must be"),
    ("final_splits", -1, "final_splits .* must be >= 0"),
    ("final_recuts", -1, "final_recuts .* must be >= 0"),
    ("final_weak_share", 0.6, r"final_weak_share \(a share of the pixels\) must be in"),
    ("final_merge_ratio", -1.0, r"final_merge_ratio \(a ratio of two colour contrasts\) must be >= 0"),
    ("a_lr", 0.0, "a_lr must be a positive number"),
    ("b_read_size", 8, "b_read_size must be 0 or >= 16"),
    ("b_pivot", -0.1, "b_pivot must be >= 0"),
    ("refine_b", "both", "refine_b must be"),
    ("refine_lr", 0.0, "refine_lr > 0"),
    ("grow_from", 20, "grow_from must be in"),
])
def test_part_discovery_options_are_checked(field, value, msg):
    with pytest.raises(ValueError, match=msg):
        training.TrainConfig(**{field: value}).resolved()


def test_the_parts_recipe_normalizes_overlaps_and_opaque_images_fall_back_to_the_sum():
    assert training.TrainConfig(recipe="parts").resolved().composite == "normalized"
    assert training.TrainConfig(recipe="thesis").resolved().composite == "sum"
    cfg = training.TrainConfig(recipe="parts").resolved()
    assert training.Rig(cfg, in_channels=4).composite == "normalized"
    with pytest.warns(UserWarning, match="opaque"):
        rig = training.Rig(cfg, in_channels=3)
    assert rig.composite == "sum"
    stack = torch.rand(1, 5, 3, 32, 32)
    with torch.no_grad():
        assert rig.procedure(stack).output.shape == (1, 4, 3, 32, 32)


def test_refinement_through_the_renderer_recovers_perturbed_transforms():
    from deeprig_lite import characters, procedure, skinning, transforms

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


def test_refined_training_step_distills_network_b_towards_the_refined_transforms():
    from deeprig_lite import characters

    d = characters.generate(2, characters.CharacterConfig(size=32, n=2), seed=6)
    stack = torch.cat([d["bind"][:, None], d["targets"]], 1)
    torch.manual_seed(0)
    rig = training.Rig(training.TrainConfig(n=2).resolved())
    with torch.no_grad():
        plain = procedure_out = rig.procedure(stack)
    _, _, out = rig(stack, refine=5)
    assert out.tinv_net is not None and plain.tinv_net is None
    torch.testing.assert_close(out.tinv_net, procedure_out.tinv)  # Network B's own transforms are kept
    assert (out.tinv - out.tinv_net).abs().max() > 1e-3
    l0, _, _ = rig(stack, refine=5)
    l1, _, _ = rig(stack, refine=5, distill=1.0)
    assert l1.item() > l0.item()  # the pull adds to the loss ...
    rig.zero_grad()
    l1.backward()
    assert rig.net_b.out.weight.grad.abs().sum() > 0  # ... and reaches Network B
    with pytest.raises(ValueError, match="refine and distill"):
        training.TrainConfig(refine=-1).resolved()


def test_growing_starts_with_few_channels_and_switches_the_rest_on_as_splits(tmp_path):
    from deeprig_lite import characters, networks

    net = networks.NetworkA(m=4)
    net.active[2:] = False
    bind = characters.generate(2, characters.CharacterConfig(size=16), seed=0)["bind"]
    w = net(bind)
    assert (w[:, 2:] == 0).all()
    torch.testing.assert_close(w.sum(1), torch.ones(2, 16, 16))  # the channels in use still sum to one
    old = {k: v for k, v in net.state_dict().items() if k != "active"}
    fresh = networks.NetworkA(m=4)
    fresh.load_state_dict(old)  # runs saved before the switch existed load with every channel on
    assert fresh.active.all()

    cfg = training.TrainConfig(epochs=6, reseed_every=2, grow_from=1, grow_until=0.5, reseed_share=0.0, **{**SMALL, "m": 5})
    training.train(cfg, tmp_path / "run", quiet=True)  # 24 steps: channels join at steps 2, 4, ... until step 12
    events = [e for e in _losses(tmp_path / "run") if "reseeded" in e]
    joined = [pair[0] for e in events for pair in e["reseeded"]]
    assert sorted(joined) == [1, 2, 3, 4] and max(e["step"] for e in events) <= 12, events
    assert all(src < new for new, src in (p for e in events for p in e["reseeded"]))  # each a split of a channel in use
    rig, _ = training.load_run(tmp_path / "run")
    assert rig.net_a.active.all()
    with pytest.raises(ValueError, match="grow_from must be in"):
        training.TrainConfig(grow_from=20).resolved()


def test_keypoint_pivot_tie_is_zero_on_the_channels_centres_and_pulls_network_b_only():
    from deeprig_lite import networks, procedure

    S = 16
    bind = torch.zeros(1, 4, S, S)
    bind[:, :, 2:6, 2:6] = 1  # channel 0's block: centre at pixel 3.5 -> normalised (2 * 3.5 + 1) / 16 - 1 = -0.5
    bind[:, :, 10:14, 8:16] = 1  # channel 1's block: centre x 11.5 -> 0.5, y 11.5 -> 0.5
    w = torch.zeros(1, 2, S, S)
    w[0, 0, :8] = 1
    w[0, 1, 8:] = 1

    class Fixed:  # a stand-in for the keypoint design with keypoints where we put them
        def __init__(self, kp):
            self.kp = kp

        def keypoints(self, images):
            return self.kp, torch.zeros(1, 2), None

    on = torch.tensor([[[-0.5, -0.5], [0.5, 0.5]]])
    assert procedure.keypoint_pivot_tie(Fixed(on), bind, w).item() < 1e-10
    off = on + torch.tensor([0.2, 0.0])
    # shares 1/3 and 2/3 (16 and 32 pixels), each keypoint 0.2 off: 0.04
    torch.testing.assert_close(procedure.keypoint_pivot_tie(Fixed(off), bind, w), torch.tensor(0.04))
    net_b = networks.make_network_b(m=2, n=1, design="keypoints", seed=0)
    ww = w.clone().requires_grad_(True)
    procedure.keypoint_pivot_tie(net_b, bind, ww).backward()
    assert ww.grad is None and net_b.out.weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="keypoint design"):
        procedure.keypoint_pivot_tie(networks.make_network_b(m=2, n=1), bind, w)


def test_forward_warp_error_is_zero_when_nothing_moves_and_prefers_the_true_parts():
    from deeprig_lite import characters, procedure, transforms

    S = 32
    d = characters.generate(4, characters.CharacterConfig(size=S, n=2), seed=7)
    w = characters.idealised_weights(d["parts"])  # (4, 15, S, S)
    truth = transforms.invert(d["target_transforms"])  # (4, 2, 15, 2, 3)
    still = d["bind"][:, None].expand(-1, 2, -1, -1, -1)
    assert procedure.forward_warp_error(d["bind"], w, transforms.identity(4, 2, 15), still).item() < 1e-10
    err = lambda ww, t, size=0: procedure.forward_warp_error(d["bind"], ww, t, d["targets"], size).item()
    names = d["part_names"]
    hand, arm = names.index("l_hand"), names.index("l_forearm")
    grouped = w.clone()
    grouped[:, arm] += grouped[:, hand]
    grouped[:, hand] = 0  # the hand carried by the forearm's transform
    assert err(w, truth) < err(grouped, truth) < err(w, transforms.identity(4, 2, 15))
    assert err(w, truth) < 0.2 * err(w, truth[:, :, torch.roll(torch.arange(15), 1)])  # each part needs its own transform
    assert err(w, truth, 16) < err(w, transforms.identity(4, 2, 15), 16)  # pooled, the same order
    # competitive: at the hand's pixels the gradient favours the hand's channel over the forearm's
    ww = w.clone().requires_grad_(True)
    procedure.forward_warp_error(d["bind"], ww, truth, d["targets"]).backward()
    at_hand = w[:, hand] > 0
    assert ww.grad[:, hand][at_hand].mean() < ww.grad[:, arm][at_hand].mean()
    tt = truth.clone().requires_grad_(True)
    procedure.forward_warp_error(d["bind"], w, tt, d["targets"]).backward()
    assert tt.grad.abs().sum() > 0  # and it reaches the transforms (Network B)
    with pytest.raises(ValueError, match="forward_fit must be >= 0"):
        training.TrainConfig(forward_fit=-1).resolved()


def test_articulation_error_is_zero_for_parts_turning_about_shared_joints_and_reads_adjacency_off_the_argmax():
    from deeprig_lite import characters, procedure, transforms

    S = 32
    d = characters.generate(4, characters.CharacterConfig(size=S, n=3), seed=5)
    fg = (d["parts"] >= 0).float()[:, None]  # (4, 1, S, S)
    onehot = torch.nn.functional.one_hot(d["parts"].clamp_min(0), 15).permute(0, 3, 1, 2).float()
    adj = procedure.channel_adjacency(onehot, fg)  # (4, 15, 15)
    names = d["part_names"]
    parents = d["parents"].tolist()
    tree = {frozenset((j, p)) for j, p in enumerate(parents) if p >= 0}
    touching = {frozenset((i, j)) for i, j in (adj[0] > 0).nonzero().tolist()}
    assert touching == tree  # the T-pose's boundaries are the skeleton's bones
    torch.testing.assert_close(adj.sum((1, 2)), torch.ones(4))
    assert torch.equal(adj, adj.transpose(1, 2)) and adj.diagonal(dim1=1, dim2=2).abs().max() == 0
    truth = transforms.invert(d["target_transforms"])  # (4, 3, 15, 2, 3)
    err = lambda t: procedure.articulation_error(t, adj, S).item()
    # the true parts turn about their joints: no error beyond the ridge's bias
    g = torch.Generator().manual_seed(0)
    noisy = truth.clone()
    noisy[..., 2] += torch.randn(noisy[..., 2].shape, generator=g)  # 1 px of independent shift per part and target
    assert err(truth) < 0.02 * err(noisy)
    # a hand that slides off its forearm (not a turn about the wrist) is an error; the same slide for the whole character is not
    hand, arm = names.index("l_hand"), names.index("l_forearm")
    wrist = torch.zeros(4, 15, 15)
    wrist[:, hand, arm] = wrist[:, arm, hand] = 0.5  # only the wrist
    slid = truth.clone()
    slid[:, :, hand, 0, 2] += torch.tensor([1.5, -1.5, 0.75])  # the hand slides (pixels) differently in each target
    pair = lambda t: procedure.articulation_error(t, wrist, S).item()
    assert pair(slid) > 30 * pair(truth)
    assert err(slid) > err(truth) + 0.02 * pair(slid)
    moved = truth.clone()
    moved[..., 0, 2] += 1.5  # the bind frame shifted (tinv maps target -> bind): the joints move with it
    assert abs(err(moved) - err(truth)) < 1e-6
    tt = noisy.clone().requires_grad_(True)
    procedure.articulation_error(tt, adj, S).backward()
    assert tt.grad.abs().sum() > 0  # it trains Network B
    with pytest.raises(ValueError, match="articulate must be a number >= 0"):
        training.TrainConfig(articulate=-1).resolved()


def test_a_norm_puts_group_norm_into_network_a_only_when_asked():
    def norms(cfg):
        return sum(isinstance(mod, torch.nn.GroupNorm) for mod in training.Rig(cfg.resolved()).net_a.modules())

    assert norms(training.TrainConfig(size=32, a_norm=False)) == 0
    assert norms(training.TrainConfig(size=32, a_norm=True)) >= 6  # one after each convolution


def test_superpixel_pooling_can_start_late_and_the_trained_rig_always_pools(tmp_path):
    from deeprig_lite import characters, networks

    cfg = training.TrainConfig(epochs=1, max_steps=3, a_segments=5.0, a_segments_from=1.0, **{**SMALL, "size": 32})
    r = training.train(cfg, tmp_path / "run", quiet=True)
    net_a = r["rig"].net_a
    assert net_a.pool_in_training is False  # the run never reached the fraction: trained per pixel
    bind = characters.generate(2, characters.CharacterConfig(size=32, n=1), seed=9)["bind"]
    seg = networks.bind_segments(bind, 5.0)
    net_a.eval()
    with torch.no_grad():
        pooled = net_a(bind)
    torch.testing.assert_close(networks.segment_mean(pooled, seg), pooled)  # in use: one value per superpixel
    net_a.train()
    with torch.no_grad():
        per_pixel = net_a(bind)
    assert (networks.segment_mean(per_pixel, seg) - per_pixel).abs().max() > 1e-4  # in training, before the fraction: per pixel
    rig, saved = training.load_run(tmp_path / "run")
    assert saved.a_segments == 5.0
    with torch.no_grad():
        torch.testing.assert_close(rig.net_a(bind), pooled)
    with pytest.raises(ValueError, match="a_segments_from in"):
        training.TrainConfig(a_segments=5.0, a_segments_from=1.5).resolved()


def test_a_split_on_trial_is_undone_when_its_copy_dies_and_its_source_is_then_avoided(tmp_path, monkeypatch):
    # a split whose copy is made to hold no pixels (its output bias far below the others) is judged 3 steps later and undone: the
    # run then holds exactly the state of a run stopped at the split, and the next split copies another channel
    real = training.reseed_dead_channels

    def killing(rig, *args, **kwargs):
        pairs = real(rig, *args, **kwargs)
        with torch.no_grad():
            for d, _ in pairs:
                rig.net_a.weights_out.bias[d] = -1e4
        return pairs

    base = dict(epochs=10, reseed_every=8, reseed_share=0.1, reseed_won=True, reseed_source="blame", ema=0.0, a_segments=0.0,
                split_trial_from=0.0, **{**SMALL, "m": 8})
    training.train(training.TrainConfig(max_steps=8, **{**base, "reseed_every": 0}), tmp_path / "stopped", quiet=True)
    training.train(training.TrainConfig(max_steps=20, split_trial=0.375, **base), tmp_path / "judged", quiet=True)  # 3 of 8
    monkeypatch.setattr(training, "reseed_dead_channels", killing)
    training.train(training.TrainConfig(max_steps=11, split_trial=0.375, **base), tmp_path / "undone", quiet=True)
    training.train(training.TrainConfig(max_steps=20, split_trial=0.375, **base), tmp_path / "avoided", quiet=True)
    training.train(training.TrainConfig(max_steps=20, split_trial=0.375, **{**base, "split_trial_from": 0.5}), tmp_path / "late", quiet=True)
    late = [e for e in _losses(tmp_path / "late") if "reseeded" in e or "split_trial" in e]
    assert [e["step"] for e in late if "reseeded" in e] == [8, 16]  # the event at progress 7/20 is not judged, the one at 15/20 is
    assert [e["step"] for e in late if "split_trial" in e] == [19]
    judged = [e["split_trial"] for e in _losses(tmp_path / "judged") if "split_trial" in e]
    assert judged and all(t["kept"] == (min(min(s) for s in t["shares"]) >= 0.1) for t in judged)  # the rule, as logged
    undone = [e for e in _losses(tmp_path / "undone") if "split_trial" in e]
    assert len(undone) == 1 and undone[0]["step"] == 11 and not undone[0]["split_trial"]["kept"]
    assert all(s[0] == 0 for s in undone[0]["split_trial"]["shares"])  # the copies held nothing
    stopped, after = (training.load_run(tmp_path / name)[0].state_dict() for name in ("stopped", "undone"))
    for k in stopped:
        torch.testing.assert_close(after[k], stopped[k], rtol=0, atol=0, msg=k)
    events = [e["reseeded"] for e in _losses(tmp_path / "avoided") if "reseeded" in e]
    assert len(events) == 2 and not {k for _, k in events[0]} & {k for _, k in events[1]}  # the failed sources are not copied again
    with pytest.raises(ValueError, match="split_trial must be in"):
        training.TrainConfig(split_trial=1.0).resolved()
    with pytest.raises(ValueError, match="0 with merge trials"):
        training.TrainConfig(split_trial=0.5, reseed_trial=10).resolved()
    assert training.TrainConfig(reseed_trial=10).resolved().split_trial == 0  # the recipe's trials give way to merge trials
    assert training.TrainConfig().resolved().split_trial == 0.5 and training.TrainConfig(recipe="thesis").resolved().split_trial == 0



def test_restore_channels_puts_back_only_the_channels_rows_and_their_adam_moments():
    import copy

    cfg = training.TrainConfig(**{**SMALL, "m": 6}).resolved()
    rig = training.Rig(cfg)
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
    training.restore_channels(rig, opt, state, [1, 4])
    now = dict(rig.named_parameters())
    last, rows = training._joint_rows(rig.net_b, [1, 4])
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


def test_split_undo_pairs_undoes_only_the_failed_split_of_an_event(tmp_path, monkeypatch):
    # an event with two splits, the first copy made to hold nothing and every other channel judged alive. Judged 3 steps later, only
    # the first pair's rows go back (to a run stopped before the event), the second split and the rest of the networks keep their
    # training; split_undo="event" puts everything back
    real, real_fit, killed = training.reseed_dead_channels, training.channel_fit, []

    def two_splits_one_killed(rig, opt, share, *args, **kwargs):
        forced = share.clone()
        forced[torch.argsort(share)[:2]] = -1.0  # the two emptiest channels are dead: two splits
        pairs = real(rig, opt, forced, *args, **kwargs)
        with torch.no_grad():
            rig.net_a.weights_out.bias[pairs[0][0]] = -1e4
        killed[:] = [pairs[0][0]]
        return pairs

    def fit(*args, **kwargs):  # every channel holds pixels but the killed copy
        share, blame = real_fit(*args, **kwargs)
        share = share.clamp_min(0.05)
        share[killed] = 0.0
        return share, blame

    base = dict(epochs=10, reseed_every=8, reseed_share=0.01, reseed_won=True, reseed_source="blame", ema=0.0, a_segments=0.0,
                split_trial=0.375, split_trial_from=0.0, **{**SMALL, "m": 8})
    training.train(training.TrainConfig(max_steps=8, **{**base, "reseed_every": 0}), tmp_path / "stopped", quiet=True)
    monkeypatch.setattr(training, "reseed_dead_channels", two_splits_one_killed)
    monkeypatch.setattr(training, "channel_fit", fit)
    for undo in ("pairs", "event"):
        training.train(training.TrainConfig(max_steps=11, split_undo=undo, **base), tmp_path / undo, quiet=True)
    trial = [e["split_trial"] for e in _losses(tmp_path / "pairs") if "split_trial" in e]
    assert len(trial) == 1 and len(trial[0]["pairs"]) == 2 and not trial[0]["kept"]
    (d1, k1), (d2, k2) = trial[0]["pairs"]
    assert trial[0]["shares"][0][0] == 0 and min(trial[0]["shares"][1]) >= 0.05 and trial[0]["undone"] == [[d1, k1]], trial
    stopped = training.load_run(tmp_path / "stopped")[0]
    rig = training.load_run(tmp_path / "pairs")[0]
    last, rows = training._joint_rows(rig.net_b, [d1, k1])
    last_s, _ = training._joint_rows(stopped.net_b, [d1, k1])
    _, rows2 = training._joint_rows(rig.net_b, [d2])
    for p, q, r, r2 in ((rig.net_a.weights_out.weight, stopped.net_a.weights_out.weight, [d1, k1], [d2]),
                        (last.weight, last_s.weight, rows, rows2)):
        assert torch.equal(p[r], q[r]) and not torch.equal(p[r2], q[r2])  # the failed pair is back, the living split is not
    trained = dict(rig.named_parameters())  # the networks' other layers kept their three steps of training
    assert any(not torch.equal(p, trained[n]) for n, p in stopped.named_parameters() if ".out." not in n and "weights_out" not in n)
    whole = [e["split_trial"] for e in _losses(tmp_path / "event") if "split_trial" in e]  # the default: the whole event goes back
    assert whole[0]["undone"] is None and training.load_run(tmp_path / "event")[0].state_dict().keys() == stopped.state_dict().keys()
    for k, v in training.load_run(tmp_path / "event")[0].state_dict().items():
        torch.testing.assert_close(v, stopped.state_dict()[k], rtol=0, atol=0, msg=k)
    with pytest.raises(ValueError, match="split_undo must be"):
        training.TrainConfig(split_undo="channels").resolved()
    assert training.TrainConfig().resolved().split_undo == "pairs" and training.TrainConfig(recipe="thesis").resolved().split_undo == "event"


def test_a_split_on_trial_survives_a_resume(tmp_path):
    # the checkpoint at step 10 holds the trial of step 8's split (judged at 11): resumed, the run ends where an unbroken one does
    # (no schedule follows the run's progress here: no average, re-seeding to the end, a constant learning rate)
    base = dict(epochs=10, reseed_every=8, reseed_share=0.1, reseed_won=True, reseed_source="blame", ema=0.0, a_segments=0.0,
                split_trial=0.375, split_trial_from=0.0, reseed_until=1.0, **{**SMALL, "m": 8, "checkpoint_every": 5})
    training.train(training.TrainConfig(max_steps=20, **base), tmp_path / "whole", quiet=True)
    training.train(training.TrainConfig(max_steps=10, **base), tmp_path / "broken", quiet=True)
    ck = torch.load(tmp_path / "broken" / "checkpoints" / "last.pt", weights_only=False)
    assert ck["step"] == 10 and ck["split_trial"]["until"] == 11
    training.train(training.TrainConfig(max_steps=20, **base), tmp_path / "broken", resume=True, quiet=True)
    trials = [[e["step"] for e in _losses(tmp_path / name) if "split_trial" in e] for name in ("whole", "broken")]
    assert trials[0] == trials[1] and 11 in trials[0]
    whole, broken = (torch.load(tmp_path / name / "checkpoints" / "last.pt", weights_only=False)["model"] for name in ("whole", "broken"))
    for k in whole:
        torch.testing.assert_close(broken[k], whole[k], rtol=0, atol=0, msg=k)


def test_the_rig_quality_benchmark_reports_its_figures_and_the_threads_it_ran_with(tmp_path, capsys):
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "rig_quality.py"
    spec = importlib.util.spec_from_file_location("rig_quality", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    threads = torch.get_num_threads()
    try:
        bench.main(["--regimes", "streaming", "--minutes", "0.01", "--size", "32", "--held-out", "2", "--out", str(tmp_path),
                    "--set", "threads=1", "small_size=0"])
    finally:
        torch.set_num_threads(threads)  # (the run set one thread for this process)
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["threads"] == 1 and res["set"] == {"threads": 1, "small_size": 0}
    assert 0 <= res["streaming_part_miou"] <= 1 and res["streaming_steps"] >= 1 and (tmp_path / "streaming" / "history.jsonl").exists()
    with pytest.raises(SystemExit, match="--set takes FIELD=VALUE"):
        bench.parse_overrides(["no_such_field=1"])


def test_the_band_re_cut_is_the_kept_rig_s_only_and_leaves_training_and_its_events_as_they_were(tmp_path, monkeypatch):
    seen = []
    real_splits = training.final_splits

    def spy(rig, *args, **kwargs):  # the events after training see Network A's own weights
        seen.append(rig.net_a.band_in_use)
        return real_splits(rig, *args, **kwargs)

    monkeypatch.setattr(training, "final_splits", spy)
    base = {**SMALL, "m": 6, "final_splits": 2, "ema": 0.9, "reseed_until": 0.5}
    runs = {band: training.train(training.TrainConfig(epochs=2, seed=1, **{**base, "a_band": band}), tmp_path / f"band_{band}", quiet=True)
            for band in (0, 3)}
    assert seen and not any(seen)
    off, on = runs[0]["rig"], runs[3]["rig"]
    for k, v in off.state_dict().items():  # the same training, the same events: the same parameters
        torch.testing.assert_close(on.state_dict()[k], v, rtol=0, atol=0, msg=k)
    assert on.net_a.band_in_use and on.net_a.config.band == 3 and off.net_a.config.band == 0
    held = characters.generate(3, characters.CharacterConfig(size=16, n=2), seed=99)
    own = metrics.learned_weights(off, held["bind"])
    recut = metrics.learned_weights(on, held["bind"])
    torch.testing.assert_close(recut, networks.band_recut(held["bind"], own, 3, networks.BAND_PASSES))
    assert not torch.equal(recut.argmax(1), own.argmax(1))  # (it moved pixels here: 3 of 146)
    loaded = training.load_run(tmp_path / "band_3")[0]  # a saved run comes back with its band
    torch.testing.assert_close(metrics.learned_weights(loaded, held["bind"]), recut)
    last = runs[3]["history"][-1]  # the last record is the kept rig's, with the band
    assert last["band"] == 3 and last["step"] == runs[3]["history"][-2]["step"] and "band" not in runs[0]["history"][-1]
    with pytest.raises(ValueError, match="a_band .* must be >= 0"):
        training.TrainConfig(a_band=-1).resolved()
    resolved = [training.TrainConfig(recipe=r, data=d).resolved().a_band for r, d in (("parts", None), ("parts", "x.npz"), ("thesis", None))]
    assert resolved == [4, 4, 0]  # the recipe's, in the stream and on a file (round 22: 0.907 -> 0.971 there)
