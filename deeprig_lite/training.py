"""Training (thesis §3.4, §3.4.2, §4.1-4.2): the loop that fits Network A and Network B to the target stacks.

One step reads as the method does (Fig. 3-13): a batch of input stacks → Network A's attachment weights of the bind
images and Network B's transforms (`model.RigModel`, Procedure A) → the Eq. 3.2 renderer's output stack → the L2 loss
(Eq. 3.3) → backward → Adam's step. Around it: staggered training (§3.4.2, frozen parts get no update), the channel
moves of `reseeding` after every step, the moving average of the weights, an evaluation on held-out data at every
epoch's end (at most every `EVAL_EVERY_S` under a time budget), checkpoints (`runs`), and at the end the events after
training (`refinement`; on one character's file the motion event of `grouping`, the rig regrouped by motion) on the rig
the run keeps.

Data: a dataset file with a seeded train/test split (the thesis: epochs over ~500 samples), or a stream of fresh
Dataset A characters (an "epoch" is `steps_per_epoch` steps) with a fixed held-out set of characters the model never
trains on. Every batch is a pure function of (seed, rank, step); the next step's batch is made on a thread while a
step trains (`prefetch`), which changes nothing but the time. Schedules (the size curriculum, re-seeding, split
trials, the moving average) follow the run's progress: the larger of steps done / step budget and time used / time
budget (budgets count the whole run, across resumes).

Resuming (`resume=True`) continues any run this trainer wrote — killed, stopped by its steps or its time, or finished
with its events after training — under the budget given now. It continues from the training state before the events
(a finished run's `last.pt` keeps it beside the rig kept), and runs the events again at the new end. A larger budget
moves the schedules' switch points (re-seeding to half the run ends later), so the state to continue from is the
latest one that the new budget would have reached alike: the last checkpoint, or the one saved just before the first
switch point the old budget passed and the new one would pass later (`runs.resume_point`; `branch-STEP.pt`). Under a
step budget a run of 6 steps resumed to 12 is the straight run of 12, bit for bit; under a time budget the clock
decides where the switches fall, so it is the same recipe, not the same bits. A finished run resumed with no more
budget keeps what its end made.

Several processes: with `processes` = N (or under `torchrun --nproc_per_node=N`) the run is DistributedDataParallel (gloo
on CPU, NCCL on GPU), each rank with its own data shard and seed and batch_size / N of a step's samples; rank 0 writes
the files. On two CPU cores two processes of one thread each take more steps a minute than one of two threads: the
small operators of a per-character step do not split well over threads (results/benchmarks.md, round 41).
"""

import copy
import json
import math
import os
import random
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from . import characters, dataset, grouping, images, metrics, networks, procedure, recipes, refinement, reseeding, runs
from .model import RigModel
from .runs import TrainingError

FINAL_EVAL_SECONDS = 10.0  # a time budget ends training this much earlier for the kept rig's closing evaluation and checkpoint
phase = torch.profiler.record_function  # names a part of the step for torch.profiler (benchmarks/profile_step.py); ~1 µs
PLOT_EVERY_S = 30.0  # loss.png is redrawn at an epoch's end at most this often (and at the run's end): a plot costs ~0.5 s
EVAL_EVERY_S = 15.0  # a run with a time budget evaluates the held-out set at an epoch's end at most this often (and at its first
# epoch and its end): per character an epoch is ~34 steps and its evaluation ~0.36 s, ~9 % of the loop (results/benchmarks.md)


class Batches:
    """Training batches by step and a fixed test set, for a file or the stream."""

    def __init__(self, cfg: recipes.TrainConfig, rank: int = 0, world: int = 1):
        self.cfg, self.rank, self.world = cfg, rank, world
        if cfg.batch_size % world:
            raise ValueError(f"batch_size {cfg.batch_size} does not split over {world} processes")
        self.per_rank = cfg.batch_size // world  # a step's samples on this rank
        if cfg.data:
            arrays = dataset.load(cfg.data)
            N = arrays["bind"].shape[0]
            train, test = dataset.split_indices(N, cfg.test_fraction, seed=cfg.seed)
            self.train = train[rank::world]
            if len(self.train) < 1:
                raise ValueError(f"{cfg.data}: no training samples for rank {rank} of {world}")
            self.tensors = dataset.to_tensors(arrays)
            self.test = dataset.to_tensors(arrays, test)
            self.size, self.n = arrays["bind"].shape[1], arrays["targets"].shape[1]
            self.steps_per_epoch = max(1, math.ceil(len(self.train) / self.per_rank))
            self.has_gt = "parts" in arrays
            self.meta = arrays["meta"]
            binds = self.tensors["bind"][self.train]
            self.one_character = bool(torch.equal(binds, binds[:1].expand_as(binds)))  # the per-character regime (Dataset B)
        else:
            self.size, self.n = cfg.size, cfg.n
            self.char_cfg = characters.CharacterConfig(size=cfg.size, n=cfg.n, alpha=cfg.alpha, coupling=cfg.coupling,
                                                       distal=cfg.distal, background=cfg.background, paint=cfg.paint,
                                                       poses=cfg.poses)
            self.stream = characters.StreamingDatasetA(self.per_rank, self.char_cfg, seed=cfg.seed, rank=rank)
            # held-out characters: a seed the stream never uses
            self.test = characters.generate(cfg.test_samples, self.char_cfg, seed=10_000_019 + cfg.seed)
            self.steps_per_epoch = cfg.steps_per_epoch
            self.has_gt = True
            self.meta = {"generator": "dataset_a (streaming)", "params": self.char_cfg.to_dict()}
            self.one_character = False

    def small_side(self, progress: float) -> int:
        """The side the size curriculum trains at, at this `progress` (0: the data's own)."""
        cfg = self.cfg
        return cfg.small_size if cfg.small_size and cfg.small_size < self.size and progress < cfg.small_until else 0

    def batch(self, step: int, progress: float = 1.0, small: int | None = None) -> dict:
        """The batch of global step `step` (0-based) for this rank; `progress` (0-1) drives the size curriculum
        (or `small`, the side it gives, `small_side`)."""
        cfg = self.cfg
        small = self.small_side(progress) if small is None else small
        if cfg.data:
            epoch, k = divmod(step, self.steps_per_epoch)
            perm = np.random.default_rng([cfg.seed, self.rank, epoch]).permutation(len(self.train))
            idx = self.train[perm[k * self.per_rank:(k + 1) * self.per_rank]]
            b = {key: self.tensors[key][idx] for key in ("bind", "targets")}
            if small:
                shrink = lambda x: F.interpolate(x.flatten(0, -4), size=(small, small), mode="bilinear", antialias=True,
                                                 align_corners=False).view(*x.shape[:-2], small, small)
                b = {key: shrink(v) for key, v in b.items()}
            return b
        if small:
            c = {**self.char_cfg.to_dict(), "size": small}
            return characters.generate(self.per_rank, characters.CharacterConfig(**c), seed=self.stream.batch_seed(step))
        return self.stream.batch(step)


class Prefetch:
    """The next step's batch made on a thread while this step trains. A streamed batch is drawn and
    rendered on the CPU, and its superpixels found there too (at 64², 42 and 22 ms of a 220 ms step on two
    threads; most of it overlaps the step's convolutions: results/rig_quality.md). A batch is a
    pure function of its step and side, so what training sees is the same, made ahead or not; a batch
    made for another side than the step needs (the size curriculum switched) is made again."""

    def __init__(self, data: "Batches", segments: float = 0.0, ahead: bool = True):
        from concurrent.futures import ThreadPoolExecutor

        self.data, self.segments = data, segments
        self.pool = ThreadPoolExecutor(1, thread_name_prefix="deeprig-batch") if ahead else None
        self.pending = None  # ((step, side), future)

    def _make(self, step: int, small: int) -> dict:
        b = self.data.batch(step, small=small)
        if self.segments:
            b["segments"] = networks.bind_segments(b["bind"], self.segments)
        return b

    def get(self, step: int, progress: float) -> dict:
        """The batch of `step` at `progress`; starts making the one of `step + 1` (at the same side)."""
        key = (step, self.data.small_side(progress))
        if self.pool is None:
            return self._make(*key)
        hit = self.pending is not None and self.pending[0] == key
        b = self.pending[1].result() if hit else self._make(*key)
        self.pending = ((step + 1, key[1]), self.pool.submit(self._make, step + 1, key[1]))
        return b

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.pending = None


def stack_of(batch: dict) -> torch.Tensor:
    """`(B, n+1, C, S, S)` input stack from a batch with `bind` and `targets`."""
    return torch.cat([batch["bind"][:, None], batch["targets"]], 1)


def part_quality(weights: torch.Tensor, test: dict) -> dict:
    """The part metrics of `metrics` of the held-out characters' weights `(N, m, S, S)` (logged every epoch)."""
    r = metrics.evaluate_weights(weights.cpu(), test, poses=0)
    return {k: r[k] for k in ("part_miou", "grouped_channels", "split_parts", "disconnected_channels")}


def event_reserve(cfg: recipes.TrainConfig, one_character: bool = True) -> float:
    """Seconds a time budget (`max_minutes`, of a resolved config) keeps free for what follows training: the kept rig's closing
    evaluation and checkpoint (FINAL_EVAL_SECONDS) and the colour events after training where they run
    (`refinement.seconds_needed`), at most 15 % of the budget; with the motion event (`events.motion`) its `grouping.SECONDS`
    more, at most 15 % of the budget again. `one_character`: whether a file (`cfg.data`) holds one character's poses; on a
    file of several characters neither event runs."""
    if cfg.max_minutes is None:
        return 0.0
    motion = min(grouping.SECONDS, 9.0 * cfg.max_minutes) if cfg.events.motion and cfg.data and one_character else 0.0
    return closing_reserve(cfg, one_character) + motion


def closing_reserve(cfg: recipes.TrainConfig, one_character: bool = True) -> float:
    """The part of `event_reserve` (a time budget's, of a resolved config) for the closing evaluation and the colour events:
    what the motion event leaves them."""
    colour = refinement.seconds_needed(cfg) if one_character or not cfg.data else 0.0
    return min(FINAL_EVAL_SECONDS + colour, 9.0 * cfg.max_minutes)


def dist_info() -> tuple:
    """`(rank, world size)` of this process (torchrun's environment; `(0, 1)` alone)."""
    return int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))


def auto_processes(cfg: recipes.TrainConfig) -> int:
    """The processes a run with `processes=None` trains on: 2 for a file of one character's poses (the per-character
    regime) on a CPU of at least 2 cores, where nobody chose the threads (`threads`, `DEEPRIG_THREADS`); else 1. Measured on
    the 2-core machine: per character two processes of one thread took 1.21-1.48x the steps of one of two threads;
    the stream gains nothing (results/benchmarks.md, round 41)."""
    from . import config as runtime

    chosen = cfg.threads or os.environ.get("DEEPRIG_THREADS", "").strip()
    if chosen or not cfg.data or cfg.batch_size % 2 or runtime.available_cores() < 2 or runtime.device(cfg.device).type != "cpu":
        return 1
    return 2 if Batches(cfg).one_character else 1


def _free_port() -> int:
    """A TCP port on localhost that nothing listens on now (for the processes' rendezvous)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rank(rank: int, world: int, port: int, cfg: recipes.TrainConfig, out_dir, resume: bool, quiet: bool, evaluate_fn) -> None:
    """One of `train_processes`' processes: torchrun's environment for rank `rank`, then the run."""
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank), LOCAL_WORLD_SIZE=str(world),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    train(cfg, out_dir, resume=resume, quiet=quiet, evaluate_fn=evaluate_fn)


def train_processes(cfg: recipes.TrainConfig, out_dir, resume: bool = False, quiet: bool = False, evaluate_fn=None) -> dict:
    """`train` on `cfg.processes` processes of this machine (started here, DistributedDataParallel), each with its share of
    the cores unless `cfg.threads` says otherwise; returns what `train` returns, read back from the run's last checkpoint.
    A process that fails stops the others, and the error names it (its traceback is on stderr)."""
    import multiprocessing

    from . import config as runtime

    cfg = cfg.resolved()
    world = cfg.processes
    cfg = replace(cfg, threads=cfg.threads or max(1, runtime.available_cores() // world))
    ctx = multiprocessing.get_context("spawn")
    port = _free_port()
    procs = [ctx.Process(target=_rank, args=(r, world, port, cfg, str(out_dir), resume, quiet, evaluate_fn)) for r in range(world)]
    for p in procs:
        p.start()
    first = None  # the first process seen to fail (the others may fail after it, waiting for it)
    try:
        while first is None and any(p.is_alive() for p in procs):
            first = next((r for r, p in enumerate(procs) if p.exitcode not in (None, 0)), None)
            time.sleep(0.2)
    finally:
        for p in procs:  # one process failed (or this one was interrupted): the others would wait for it for ever
            if p.is_alive():
                p.terminate()
            p.join()
    first = first if first is not None else next((r for r, p in enumerate(procs) if p.exitcode != 0), None)
    if first is not None:
        raise TrainingError(f"training process {first} of {world} failed (exit code {procs[first].exitcode}; its error is "
                            f"above); the last good checkpoint is kept in {Path(out_dir) / 'checkpoints'}")
    ck = runs.load_checkpoint(Path(out_dir) / "checkpoints" / "last.pt")
    rig, _ = runs.load_run(out_dir)
    return {"history": ck["history"] + list(ck.get("after", [])), "run_dir": str(out_dir), "step": ck["step"],
            "stopped": ck.get("stopped", "done"), "rig": rig}


def train(cfg: recipes.TrainConfig, out_dir, resume: bool = False, quiet: bool = False, evaluate_fn=None) -> dict:
    """Train a rig; returns `{"history": [...], "run_dir": path, "step": last step, "stopped": why, "rig": the rig kept}`.

    `evaluate_fn(weights, test_batch) -> dict` adds metrics of the held-out weights `(N, m, S, S)` to every evaluated epoch's
    record (default `part_quality` when the data has ground truth)."""
    from tqdm.auto import tqdm

    from . import config as runtime
    from . import viz

    cfg = cfg.resolved()
    rank, world = dist_info()
    if cfg.processes is None:
        cfg = replace(cfg, processes=auto_processes(cfg) if world == 1 else 1)
    if cfg.start and world == 1 and not (resume and (Path(out_dir) / "checkpoints" / "last.pt").exists()):
        runs.check_start(cfg.start, cfg.m)  # (its errors here, not in each process)
    if cfg.processes > 1 and world == 1:
        return train_processes(cfg, out_dir, resume=resume, quiet=quiet, evaluate_fn=evaluate_fn)
    evaluate_fn = evaluate_fn or part_quality
    distributed = world > 1
    if cfg.threads:
        runtime.setup_torch(cfg.threads)
    device = runtime.device(cfg.device)
    if distributed:
        import torch.distributed as dist

        if not dist.is_initialized():
            dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
        if device.type == "cuda":
            device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
            torch.cuda.set_device(device)
    out_dir = Path(out_dir)
    is_main = rank == 0
    data = Batches(cfg, rank, world)
    cfg.size, cfg.n = data.size, data.n
    ckpt_path = out_dir / "checkpoints" / "last.pt"
    if is_main:
        (out_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
        (out_dir / "snapshots").mkdir(exist_ok=True)
        if not resume and ckpt_path.exists():
            raise TrainingError(f"{out_dir} already holds a run; use --resume to continue it or another --out")

    spe = data.steps_per_epoch
    total = cfg.epochs * spe if cfg.max_steps is None else min(cfg.epochs * spe, cfg.max_steps)
    points = cfg.schedule_points()

    def progress_at(k: int, seconds: float) -> float:
        """How far the run is at step `k` (0-based) begun after `seconds` of training, by steps or by the time budget,
        whichever is further (the schedules use it)."""
        progress = k / total
        return max(progress, seconds / (60 * cfg.max_minutes)) if cfg.max_minutes is not None else progress

    # the model and the optimiser (§3.4: Adam), or the state a checkpoint left them in: under a new budget the latest
    # state the new budget's schedules would have reached alike (runs.resume_point), else from the start
    torch.manual_seed(cfg.seed)
    in_ch = data.test["bind"].shape[1]
    ck, newest = runs.resume_point(ckpt_path.parent, cfg, total, progress_at, points) if resume and ckpt_path.exists() \
        else (None, 0)
    if resume and ckpt_path.exists() and is_main:
        runs.drop_branches_after(ckpt_path.parent, ck["step"] if ck else 0)
        if not quiet and (ck is None or ck["step"] < newest):
            print(f"resuming from step {ck['step'] if ck else 0}: the new budget's schedules part from the old one's there", flush=True)
    rig = RigModel(cfg, in_channels=in_ch).to(device)
    if device.type == "cpu":  # oneDNN's convolutions run faster with channels-last weights (a 32² step 94-99 ms vs 106-117 ms)
        rig = rig.to(memory_format=torch.channels_last)
    if cfg.start:  # a rig to start from (a stream's): its Network A stays as it is until the events after training
        if ck is None:
            runs.load_start(rig, cfg.start)
        rig.net_a.requires_grad_(False)
    opt = torch.optim.Adam(rig.parameters(), lr=cfg.lr)
    step, history, epoch_losses, seconds_before, last_seconds = 0, [], [], 0.0, 0.0
    crossed = {}  # schedule point -> (the step whose progress first reached it, the seconds before that step and at it)
    if ck is not None:
        rig.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        torch.set_rng_state(ck["rng"]["torch"])
        np.random.set_state(ck["rng"]["numpy"])
        random.setstate(ck["rng"]["python"])
        step, history = ck["step"], ck["history"]
        epoch_losses = list(ck.get("epoch_losses", []))
        seconds_before = ck.get("seconds", history[-1]["seconds"] if history else 0.0)
        last_seconds, crossed = ck.get("seconds_last", 0.0), dict(ck.get("crossed", {}))
    model = nn.parallel.DistributedDataParallel(rig, device_ids=[device.index] if device.type == "cuda" else None) \
        if distributed else rig
    reseeder = reseeding.Reseeder(cfg, rig, opt, (ck or {}).get("reseeding"), world)
    # the moving average of the parameters (ema), from the end of re-seeding on: None until it starts (by parameter name,
    # so that the rig's state dict with these in place is the averaged rig's)
    ema = {k: v.clone() for k, v in ck["average"].items()} if ck and ck.get("average") else None
    final_model = None  # the rig kept after the events after training, where they changed it
    final_from = "events after training"  # what made it (the motion event's rig needs grouping.KEPT_SETTINGS)
    after = []  # history records of the rig kept, after training

    if is_main:
        # how the training data frames its characters: a picture's character is framed the same way (images.frame)
        framing = images.framing_of(data.test["bind"]) if in_ch == 4 else None
        (out_dir / "config.json").write_text(json.dumps({**asdict(cfg), "world_size": world, "framing": framing}, indent=2,
                                                        default=str))
        steps_log = out_dir / "steps.jsonl"
        if steps_log.exists():  # drop steps after the checkpoint we resume from
            kept_lines = [ln for ln in steps_log.read_text().splitlines() if ln and json.loads(ln)["step"] <= step]
            steps_log.write_text("".join(k + "\n" for k in kept_lines))
        elif step:
            steps_log.touch()

    test_stack = stack_of(data.test).to(device)
    test_segments = None  # the test set's superpixels (Network A's pooling), found at the first evaluation

    def averaged():
        """The rig to evaluate and keep: the moving average of the parameters once it has started, else the rig."""
        if ema is None:
            return rig
        avg = copy.deepcopy(rig)
        avg.load_state_dict({**rig.state_dict(), **ema})
        return avg

    def training_state(step_now) -> dict:
        """What a resume continues from: the networks, Adam, the RNGs, the re-seeding and the average after `step_now`
        steps, the history so far, the seconds trained, and the progress of the last step (under this budget)."""
        return {"model": rig.state_dict(), "optimizer": opt.state_dict(),
                "rng": {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()},
                "step": step_now, "history": history, "reseeding": reseeder.state_dict(), "average": ema,
                "epoch_losses": list(epoch_losses), "seconds": seconds_before + time.perf_counter() - t_start,
                "seconds_last": last_seconds, "crossed": dict(crossed)}

    def save(step_now, path=ckpt_path, state=None, **end):
        """A checkpoint: the training state (`state`, else now's) and the rig kept; `end`: what a finished run adds."""
        if not is_main:
            return
        state = state or training_state(step_now)
        kept = (final_model, final_from) if final_model is not None else \
            ({**state["model"], **ema}, "moving average") if ema is not None else (state["model"], "last step")
        runs.atomic_save({**state, "config": asdict(cfg), "in_channels": in_ch, "finished": False, **end,
                          "kept": {"state": kept[0], "from": kept[1],
                                   **({"settings": dict(grouping.KEPT_SETTINGS)} if kept[1] == "motion relabelling" else {})}},
                         path)

    def evaluated(final, band: bool = False):
        """The held-out figures of the rig `final` (in eval mode; `band`: with the band's re-cut): test loss, collapse
        metrics, part metrics where the data has ground truth; and its output on the test stack."""
        nonlocal test_segments
        if final.net_a.config.segments > 0:  # the test set's superpixels, found once (the stream's batches evict them)
            if test_segments is None:
                test_segments = final.net_a.segments(test_stack[:, 0])
            else:
                final.net_a.use_segments(test_stack[:, 0], test_segments)
        with torch.no_grad():
            out = final.procedure(test_stack, band=band)
            alpha = test_stack[:, 0, 3] if in_ch == 4 and cfg.background == "none" else (
                out.mask[:, 0] if out.mask is not None else torch.ones_like(test_stack[:, 0, 0]))
            rec = {"test_loss": float(procedure.l2(out.output, test_stack[:, 1:])), **metrics.collapse_metrics(out.weights, alpha)}
            if data.has_gt:
                rec.update(evaluate_fn(out.weights, data.test))
        return rec, out

    def write_history():
        with open(out_dir / "history.jsonl", "w") as f:
            f.writelines(json.dumps(h) + "\n" for h in history + after)

    def locked_parameters(epoch):
        """Staggered training (§3.4.2): what is frozen in this epoch."""
        lock_b, lock_mask = epoch < cfg.lock_b_epochs, epoch < cfg.lock_mask_epochs
        return [*(rig.net_b.parameters() if lock_b else []), *(rig.net_a.mask_parameters() if lock_mask else [])]

    def any_rank(flag: bool) -> bool:
        """Whether `flag` holds on any rank (every rank gets the same answer)."""
        shared = torch.tensor([float(flag)], device=device)
        dist.all_reduce(shared, op=dist.ReduceOp.MAX)
        return bool(shared.item())

    def run_progress(seconds):
        """`progress_at` this step, begun after `seconds` of training (the ranks agree on it)."""
        progress = progress_at(step, seconds)
        if cfg.max_minutes is not None:
            if distributed:  # the ranks' clocks differ: all follow the furthest, or one re-seeds (a collective) while another does not
                shared = torch.tensor([progress], dtype=torch.float64, device=device)
                dist.all_reduce(shared, op=dist.ReduceOp.MAX)
                progress = float(shared)
        return progress

    t_start = time.perf_counter()
    reserve = event_reserve(cfg, data.one_character)
    # a time budget far below the epoch budget: count steps without a misleading total, show the time left
    time_bound = cfg.max_minutes is not None and cfg.max_steps is None and total > 100_000
    bar = tqdm(total=None if time_bound else total, initial=step, desc="train", unit="step",
               disable=quiet or not is_main, dynamic_ncols=True)
    stopped, last_good, last_plot, last_eval, trained = "done", step, -math.inf, -math.inf, False
    no_time = cfg.max_minutes is not None and seconds_before >= 60 * cfg.max_minutes - reserve  # a resumed run with none left
    if no_time:
        stopped = f"max_minutes={cfg.max_minutes} reached"
    # the next batch is made on a thread (the stream's superpixels too: one character's file needs them once, NetworkA keeps them)
    fetch = Prefetch(data, 0.0 if cfg.data else cfg.a_segments, ahead=cfg.prefetch)
    while step < total and not no_time:
        epoch = step // spe
        locked = locked_parameters(epoch)
        seconds = seconds_before + time.perf_counter() - t_start
        progress = run_progress(seconds)
        switching = [p for p in points if p not in crossed and p <= progress]
        if switching:  # a schedule switches at this step: a resume under a larger budget may continue from before it
            save(step, path=ckpt_path.with_name(f"branch-{step:07d}.pt"))
            crossed.update({p: (step, last_seconds, seconds) for p in switching})
        # data → Network A, Network B, the renderer (Procedure A) → L2 → backward → Adam
        with phase("batch"):
            batch = fetch.get(step, progress)
            stack = stack_of(batch).to(device)  # (B, n+1, C, S, S)
        if "segments" in batch:
            rig.net_a.use_segments(stack[:, 0], batch["segments"])
        model.train()
        g = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step)
        with phase("forward"):
            loss, terms, train_out = model(stack, regularizer=cfg.regularizer, generator=g)
        if not torch.isfinite(loss):
            bar.close()
            fetch.close()
            raise TrainingError(f"non-finite loss ({loss.item()}) at step {step + 1}; the last good checkpoint "
                                f"(step {last_good}) is kept in {ckpt_path}")
        opt.zero_grad(set_to_none=True)
        with phase("backward"):
            loss.backward()
        for p in locked:  # staggered training (§3.4.2): frozen parts get no update
            p.grad = None
        with phase("adam"):
            opt.step()
        step, trained, last_seconds = step + 1, True, seconds
        # the channel moves: dead channels re-seeded as splits, splits on trial judged (reseeding)
        with phase("reseeding"):
            terms.update(reseeder.after_step(step, progress, train_out, stack))
        if cfg.ema and reseeder.done(progress):  # the average starts when re-seeding has ended
            with torch.no_grad(), phase("average"):
                if ema is None:
                    ema = {name: p.detach().clone() for name, p in rig.named_parameters()}
                else:
                    for name, p in rig.named_parameters():
                        ema[name].lerp_(p.detach(), 1 - cfg.ema)
        # logging, evaluation, checkpoints, budgets
        epoch_losses.append(terms["recon"])
        if is_main:
            with open(out_dir / "steps.jsonl", "a") as f:
                f.write(json.dumps({"step": step, "loss": float(loss.detach()), **terms}) + "\n")
        bar.update(1)
        elapsed = time.perf_counter() - t_start
        post = {"loss": f"{terms['recon']:.4f}", "epoch": epoch + 1}
        if cfg.max_minutes is not None:
            post["left"] = time.strftime("%M:%S", time.gmtime(max(0.0, 60 * cfg.max_minutes - elapsed)))
        bar.set_postfix(post)
        out_of_time = cfg.max_minutes is not None and seconds_before + elapsed > 60 * cfg.max_minutes - reserve
        if distributed and cfg.max_minutes is not None:  # every rank stops at the same step
            out_of_time = any_rank(out_of_time)
        end_of_epoch = step % spe == 0 or step == total or out_of_time
        evaluate = end_of_epoch and (cfg.max_minutes is None or not history or out_of_time or step >= total
                                     or time.perf_counter() - last_eval >= EVAL_EVERY_S)
        if distributed and end_of_epoch and cfg.max_minutes is not None:  # the ranks' clocks differ: all evaluate where one is due
            evaluate = any_rank(evaluate)
        if evaluate:
            last_eval = time.perf_counter()
            with phase("epoch end"):
                rec, out = evaluated(averaged().eval())  # what the run would keep if it stopped now
                history.append({"epoch": epoch + 1, "step": step, "train_loss": float(np.mean(epoch_losses)), **rec,
                                "seconds": round(seconds_before + elapsed, 2), "lr": opt.param_groups[-1]["lr"]})
                epoch_losses = []
                if is_main:
                    write_history()
                    # the figures, at most every PLOT_EVERY_S and at the run's end (a snapshot costs ~0.5 s: 6 % of a
                    # stream run drawn at every epoch's end, benchmarks/profile_step.py)
                    if time.perf_counter() - last_plot >= PLOT_EVERY_S or out_of_time or step >= total:
                        viz.plot_history(history, out_dir / "loss.png")
                        if cfg.snapshot:
                            viz.save_snapshot(test_stack.cpu(), procedure.ProcedureOutput(out.output.cpu(), out.weights.cpu(),
                                                                                          out.tinv.cpu()),
                                              out_dir / "snapshots" / f"epoch_{epoch + 1:04d}.png", f"epoch {epoch + 1}, step {step}")
                        last_plot = time.perf_counter()
        if end_of_epoch or step % cfg.checkpoint_every == 0:
            with phase("checkpoint"):
                save(step)
            last_good = step
        if out_of_time:
            stopped = f"max_minutes={cfg.max_minutes} reached"
            break
    bar.close()
    fetch.close()
    if step >= total and cfg.max_steps is not None and total == cfg.max_steps:
        stopped = f"max_steps={cfg.max_steps} reached"

    end_state = copy.deepcopy(training_state(step))  # what a resume continues from: the state before the events
    rig.net_a.requires_grad_(True)  # (the events teach it)
    # the events after training on the rig kept, on batches the run has not drawn (the stream's next ones)
    kept, events = averaged(), {}
    if ck is not None and ck.get("finished") and not trained:  # resumed with no more to train: keep what its end made
        if ck["kept"].get("settings"):
            grouping.use_kept_settings(kept)
        kept.load_state_dict(ck["kept"]["state"])
        if ck["kept"]["from"] in ("motion relabelling", "events after training"):
            final_model, final_from = ck["kept"]["state"], ck["kept"]["from"]
        after, stopped = list(ck.get("after", [])), ck.get("stopped", stopped)
        if not quiet and is_main:
            print(f"{out_dir}: the run already reached this budget ({stopped}); a larger --max-steps or --max-minutes trains on",
                  flush=True)
        save(step, state=end_state, finished=True, after=after, stopped=stopped)
        if is_main:
            write_history()
        return {"history": history + after, "run_dir": str(out_dir), "step": step, "stopped": stopped, "rig": kept}
    say = None if quiet or not is_main else (lambda text: print(text, flush=True))  # the events' progress (~10-30 s, no bar)

    def first_ranks(result):
        """Every rank takes the first rank's kept rig (its tensors) and its event's `result` (a dict)."""
        with torch.no_grad():
            for tensor in kept.state_dict().values():
                dist.broadcast(tensor, 0)
        box = [result]
        dist.broadcast_object_list(box, 0)
        return box[0]

    time_left = None if cfg.max_minutes is None else \
        (lambda: 60 * cfg.max_minutes - (seconds_before + time.perf_counter() - t_start))  # seconds of the budget left
    # a distributed run's events run on the first rank alone, on whole steps' samples as one process draws them, with the
    # cores the other ranks of this machine leave idle while they wait for its rig (first_ranks)
    lead = not distributed or rank == 0
    events_data = data if not distributed else Batches(cfg) if lead else None
    if distributed and lead and int(os.environ.get("LOCAL_WORLD_SIZE", world)) == world:
        runtime.setup_torch(min(runtime.available_cores(), torch.get_num_threads() * world))
    events_batch = lambda k: stack_of(events_data.batch(k)).to(device)  # noqa: E731
    one = data.one_character  # a file of one character's poses: its motion regroups the rig
    colour = bool(cfg.events.splits or cfg.events.recuts) and (not cfg.data or one)  # (not run on a file of several characters)
    colour_seconds = closing_reserve(cfg) if colour and one and cfg.max_minutes else FINAL_EVAL_SECONDS  # what the motion
    # event leaves them
    if cfg.events.motion and one:
        moved = grouping.after_training(kept, events_batch, total, say=say,
                                        time_left=None if time_left is None else (lambda: time_left() - colour_seconds)) \
            if lead else None
        if distributed:  # all keep the first rank's rig
            moved = first_ranks(moved)
        if distributed and moved["motion_kept"]:
            grouping.use_kept_settings(kept)
        events.update(moved)
        if moved["motion_kept"]:
            final_model, final_from = kept.state_dict(), "motion relabelling"
    if colour:  # the colour events: on the stream as they are, on one character where its bind image shows that its colours
        # name the rig's parts
        t_colour = time.perf_counter()
        if lead:
            gate = {}
            if one:  # (batches the motion event did not read: it reads from `total` up to ~400 batches on)
                bind = events_batch(total + 1_000)[:1, 0]  # (1, C, S, S)
                read = refinement.colour_names_parts(bind, grouping.rig_weights(kept.eval(), bind))
                gate = {"channels_per_colour": int(read["channels_per_colour"][0]), "hue_spread": round(float(read["hue_spread"][0]), 5),
                        "colour_names_parts": bool(read["names_parts"][0])}
            colour_events = refinement.after_training(kept, cfg, events_batch, total + 1_000 * one, time_left, say) \
                if gate.get("colour_names_parts", True) else {"final_splits": [], "final_recuts": [], "final_rounds": 0}
            colour_events.update(gate)
            if one and kept.vote:  # whether the kept rig votes its weights by colour region (`refinement.votes`)
                colour_events["votes"] = bool(refinement.votes(bind, grouping.rig_weights(kept.eval(), bind))[0])
            if one and (colour_events["final_splits"] or colour_events["final_recuts"] or colour_events.get("votes")):
                # Network B refitted for the new labels (the events change Network A only, and the vote the weights the rig
                # gives)
                _, colour_events["colour_b_steps"] = grouping.refit_network_b(
                    kept.eval(), events_batch, total + 2_000, refinement.FILE_B_STEPS,
                    time_left=None if time_left is None else (lambda: time_left() - FINAL_EVAL_SECONDS))
        else:
            colour_events = None
        if distributed:  # all keep the first rank's rig
            colour_events = first_ranks(colour_events)
            colour_events.update({k: [tuple(p) for p in colour_events[k]] for k in ("final_splits", "final_recuts")})
        changed = bool(colour_events["final_splits"] or colour_events["final_recuts"] or colour_events.get("colour_b_steps"))
        if say is not None:
            say("  the colour events: not run, the bind image's colours do not name the rig's parts (channels in one colour "
                f"{colour_events['channels_per_colour']}, hue spread {colour_events['hue_spread']:.4f})"
                if not colour_events.get("colour_names_parts", True) else
                f"  splits (copy, source) {colour_events['final_splits'] or 'none'}, re-cuts {colour_events['final_recuts'] or 'none'}; "
                f"{time.perf_counter() - t_colour:.0f} s")
        if changed:
            final_model = kept.state_dict()
        colour_events["events_seconds"] = round(time.perf_counter() - t_colour, 2)
        events.update(colour_events)
    if final_model is not None or cfg.a_band or events:  # the figures of the rig kept and the events' log, where they are not the
        # last ones evaluated
        rec, _ = evaluated(kept.eval(), band=True)
        after.append({"epoch": history[-1]["epoch"] if history else 0, "step": step, **rec, **events,
                      **({"band": cfg.a_band} if cfg.a_band else {}), "seconds": round(seconds_before + time.perf_counter() - t_start, 2)})
        if is_main:
            write_history()
    save(step, state=end_state, finished=True, after=after, stopped=stopped)
    if distributed:
        dist.barrier()
    return {"history": history + after, "run_dir": str(out_dir), "step": step, "stopped": stopped, "rig": kept}
