import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from deeprig_lite import training

ROOT = Path(__file__).resolve().parent.parent
SMALL = dict(size=16, n=2, m=4, batch_size=4, steps_per_epoch=4, test_samples=4, snapshot=False, checkpoint_every=3)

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


@pytest.mark.skipif(not torch.distributed.is_available(), reason="torch.distributed not built")
def test_two_cpu_ranks_hold_identical_parameters(tmp_path):
    script = tmp_path / "ddp.py"
    script.write_text(f"""
import sys, torch, deeprig_lite
from deeprig_lite import training
cfg = training.TrainConfig(epochs=1, seed=1, **{SMALL!r})
res = training.train(cfg, sys.argv[1], quiet=True)
rank = torch.distributed.get_rank()
flat = torch.cat([p.detach().flatten() for p in res["rig"].parameters()])
torch.save(flat, sys.argv[1] + f"/params_{{rank}}.pt")
""")
    out = tmp_path / "ddp"
    env = {**os.environ, "DEEPRIG_THREADS": "1"}
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port=29533",
                        str(script), str(out)], env=env, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    p0, p1 = torch.load(out / "params_0.pt"), torch.load(out / "params_1.pt")
    assert torch.equal(p0, p1)
    assert json.loads((out / "config.json").read_text())["world_size"] == 2
