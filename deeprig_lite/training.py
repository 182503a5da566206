"""Training (thesis §3.4, §3.4.2, §4.1-4.2): recipes, the resumable trainer, staggered training, the
collapse metric, and loading a trained run.

A run directory holds `config.json` (the full configuration), `history.jsonl` (one JSON object per
epoch: `epoch`, `step`, `train_loss`, `test_loss`, `collapse`, `channels_2pct`, `seconds`, and part
metrics when the data has ground truth), `steps.jsonl` (the loss of every step), `loss.png`
(Fig. 4-2/4-4: train blue, test orange), `snapshots/` (per-epoch renders, Fig. 4-1) and
`checkpoints/last.pt` (model, optimiser, scheduler, RNG states, step; written atomically).

Data: a dataset file with a seeded train/test split (the thesis: epochs over ~500 samples), or a
stream of fresh Dataset A characters (an "epoch" is `steps_per_epoch` steps) with a fixed held-out
set of characters the model never trains on. Every batch is a pure function of (seed, rank, step),
so a run killed at any point and resumed from its last checkpoint reproduces the same losses.

Several processes: under `torchrun --nproc_per_node=N` the same entry point runs
DistributedDataParallel (gloo on CPU, NCCL on GPU), each rank with its own data shard and seed;
rank 0 writes the files.
"""

import json
import math
import os
import random
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from . import characters, dataset, networks, procedure

RECIPES = {
    # the thesis's methodology (§3.4): Adam, lr 2.2e-4, batch 8, L2, random initial transforms,
    # Network B regressing the transforms from the whole stack
    "thesis": dict(lr=2.2e-4, batch_size=8, regularizer="none", init="random", coarse_to_fine=0.0, alpha_warmup=0,
                   b_design="regress"),
    # the best we measured (results/rig_quality.md): Network B finds a keypoint and an orientation per
    # joint in every image with one shared network (networks.KeypointNetworkB), Adam at 1e-3
    "parts": dict(lr=1e-3, batch_size=8, regularizer="none", init="random", coarse_to_fine=0.0, alpha_warmup=0,
                  b_design="keypoints"),
}


DEFAULT_RECIPE = "parts"  # what `deeprig-lite train` and `deeprig-lite demo` use unless told


@dataclass
class TrainConfig:
    """Everything a run needs; saved as `config.json`."""

    recipe: str = DEFAULT_RECIPE  # a key of RECIPES: sets the fields below it names
    data: str | None = None  # dataset .npz; None streams fresh Dataset A characters
    size: int = 64  # image side S (streaming; a file sets its own)
    n: int = 4  # target poses (streaming; a file sets its own)
    m: int = 15  # weight channels
    alpha: float = 35.0  # streaming pose range (degrees)
    coupling: float = 0.0  # streaming coupling
    background: str = "none"  # streaming background (masking experiments)
    lr: float = 2.2e-4  # Adam learning rate
    batch_size: int = 8  # samples per step
    epochs: int = 500  # epochs (fixed data) or epochs of steps_per_epoch steps (streaming)
    steps_per_epoch: int = 50  # streaming: steps per "epoch"
    test_fraction: float = 0.1  # fixed data: held-out share
    test_samples: int = 32  # streaming: held-out characters
    max_steps: int | None = None  # stop after this many steps (a clean stop with a checkpoint)
    max_minutes: float | None = None  # stop after this wall time
    seed: int = 0  # everything random derives from it
    regularizer: str = "none"  # procedure.REGULARIZERS
    reg_weight: float = 1.0
    init: str = "random"  # Network B's initial transforms: random (thesis) / identity
    transform: str = "rigid"  # Network B output: rigid / affine
    b_design: str = "regress"  # Network B: "regress" (thesis) or "keypoints" (networks.KeypointNetworkB)
    fraction: float = 0.75  # Network A weights-texture size
    activation: str = "softmax"  # Network A: softmax / sigmoid (thesis text)
    mask: bool = False  # Network A mask head (§3.3.2)
    lock_b_epochs: int = 0  # staggered training: Network B frozen for the first h epochs
    lock_mask_epochs: int = 0  # staggered training: the mask head frozen for the first k epochs
    coarse_to_fine: float = 0.0  # blur sigma (pixels) of the loss at step 0, annealed to 0 (0 = off)
    usage: float = 0.0  # weight of the channel-usage floor (procedure.training_loss)
    alpha_warmup: int = 0  # streaming: steps over which the pose range grows from 0 to alpha
    checkpoint_every: int = 25  # steps between checkpoints (and at every epoch end)
    snapshot: bool = True  # per-epoch snapshot images
    device: str | None = None  # None: CUDA when present
    threads: int | None = None  # None: the config module's policy
    extra: dict = field(default_factory=dict)  # free-form notes (e.g. the command line)

    def resolved(self) -> "TrainConfig":
        """A copy with the recipe's settings applied (explicit fields are overridden by the recipe
        only where they still hold the dataclass default)."""
        if self.recipe not in RECIPES:
            raise ValueError(f"unknown recipe {self.recipe!r}; choose from {sorted(RECIPES)}")
        cfg = TrainConfig(**asdict(self))
        defaults = TrainConfig()
        for k, v in RECIPES[self.recipe].items():
            if getattr(cfg, k) == getattr(defaults, k):
                setattr(cfg, k, v)
        cfg.validate()
        return cfg

    def validate(self):
        if self.m < 1:
            raise ValueError(f"m must be >= 1, got {self.m}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if self.epochs < 1 or self.steps_per_epoch < 1:
            raise ValueError("epochs and steps_per_epoch must be >= 1")
        if self.regularizer not in procedure.REGULARIZERS:
            raise ValueError(f"regularizer must be one of {procedure.REGULARIZERS}, got {self.regularizer!r}")
        if self.lr <= 0 or not math.isfinite(self.lr):
            raise ValueError(f"lr must be a positive number, got {self.lr}")
        return self


class TrainingError(RuntimeError):
    """A run that cannot go on (non-finite loss, bad checkpoint): the message says why and where."""


# --------------------------------------------------------------------------------------------------
# the model: both networks in one module, so DistributedDataParallel sees one forward


class Rig(nn.Module):
    """Network A + Network B; `forward(stack)` is one training iteration's loss (Fig. 3-13)."""

    def __init__(self, cfg: TrainConfig, in_channels: int = 4):
        super().__init__()
        self.net_a = networks.NetworkA(m=cfg.m, in_channels=in_channels, fraction=cfg.fraction,
                                       activation=cfg.activation, mask=cfg.mask)
        self.net_b = networks.make_network_b(m=cfg.m, n=cfg.n, in_channels=in_channels, transform=cfg.transform,
                                             init=cfg.init, design=cfg.b_design, seed=cfg.seed)

    def forward(self, stack, regularizer="none", reg_weight=1.0, blur=0.0, generator=None, usage=0.0):
        loss, terms, out = procedure.training_loss(self.net_a, self.net_b, stack, regularizer, reg_weight,
                                                   generator=generator, blur=blur, usage=usage)
        return loss, terms, out


# --------------------------------------------------------------------------------------------------
# metrics logged every epoch


def collapse_metrics(weights: torch.Tensor, alpha: torch.Tensor) -> dict:
    """The collapse metric of §3.4.2 / Fig. 3-15: the largest channel's share of the foreground
    weight mass (1.0 = one channel holds the whole character) and the number of channels holding
    at least 2 % of it. weights `(B, m, S, S)`, alpha `(B, S, S)` (foreground where > 0.5)."""
    fg = (alpha > 0.5).to(weights.dtype)[:, None]
    mass = (weights * fg).sum((2, 3))  # (B, m)
    share = mass / mass.sum(1, keepdim=True).clamp_min(1e-9)
    return {"collapse": float(share.amax(1).mean()), "channels_2pct": float((share >= 0.02).sum(1).float().mean())}


# --------------------------------------------------------------------------------------------------
# data


class _Data:
    """Training batches by step and a fixed test set, for a file or the stream."""

    def __init__(self, cfg: TrainConfig, rank: int = 0, world: int = 1):
        self.cfg, self.rank, self.world = cfg, rank, world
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
            self.steps_per_epoch = max(1, math.ceil(len(self.train) / cfg.batch_size))
            self.has_gt = "parts" in arrays
            self.meta = arrays["meta"]
        else:
            self.size, self.n = cfg.size, cfg.n
            self.char_cfg = characters.CharacterConfig(size=cfg.size, n=cfg.n, alpha=cfg.alpha, coupling=cfg.coupling,
                                                       background=cfg.background)
            self.stream = dataset.StreamingDatasetA(cfg.batch_size, self.char_cfg, seed=cfg.seed, rank=rank)
            # held-out characters: a seed the stream never uses
            self.test = characters.generate(cfg.test_samples, self.char_cfg, seed=10_000_019 + cfg.seed)
            self.steps_per_epoch = cfg.steps_per_epoch
            self.has_gt = True
            self.meta = {"generator": "dataset_a (streaming)", "params": self.char_cfg.to_dict()}

    def batch(self, step: int) -> dict:
        """The batch of global step `step` (0-based) for this rank."""
        cfg = self.cfg
        if cfg.data:
            epoch, k = divmod(step, self.steps_per_epoch)
            perm = np.random.default_rng([cfg.seed, self.rank, epoch]).permutation(len(self.train))
            idx = self.train[perm[k * cfg.batch_size:(k + 1) * cfg.batch_size]]
            return {key: self.tensors[key][idx] for key in ("bind", "targets")}
        if cfg.alpha_warmup and step < cfg.alpha_warmup:  # pose curriculum: α grows from 0
            c = characters.CharacterConfig(**{**self.char_cfg.to_dict(), "alpha": cfg.alpha * (step + 1) / cfg.alpha_warmup})
            return characters.generate(cfg.batch_size, c, seed=self.stream.batch_seed(step))
        return self.stream.batch(step)


def stack_of(batch: dict) -> torch.Tensor:
    """`(B, n+1, C, S, S)` input stack from a batch with `bind` and `targets`."""
    return torch.cat([batch["bind"][:, None], batch["targets"]], 1)


# --------------------------------------------------------------------------------------------------
# checkpoints


def _atomic_torch_save(obj, path: Path):
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def load_checkpoint(path, cfg: TrainConfig | None = None) -> dict:
    """Read a checkpoint; a corrupt file or one made with another configuration is a clear error."""
    path = Path(path)
    if not path.exists():
        raise TrainingError(f"no checkpoint at {path}")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:
        raise TrainingError(f"checkpoint {path} is unreadable ({type(e).__name__}: {e}); delete it to start again") from e
    if not isinstance(ck, dict) or "model" not in ck or "config" not in ck:
        raise TrainingError(f"checkpoint {path} is not a deeprig-lite checkpoint")
    if cfg is not None:
        keys = ("m", "n", "size", "mask", "transform", "b_design", "fraction", "activation", "data", "recipe", "seed")
        diff = {k: (ck["config"].get(k), getattr(cfg, k)) for k in keys if ck["config"].get(k) != getattr(cfg, k)}
        if diff:
            raise TrainingError(f"checkpoint {path} was made with another configuration: "
                                + ", ".join(f"{k}={a!r} there, {b!r} now" for k, (a, b) in diff.items()))
    return ck


def load_run(run_dir, device="cpu"):
    """`(rig, config)` of a trained run (last checkpoint), in eval mode."""
    run_dir = Path(run_dir)
    cfg_path = run_dir / "config.json"
    if not cfg_path.exists():
        raise FileNotFoundError(f"{run_dir} is not a run directory (no config.json)")
    cfg = TrainConfig(**{k: v for k, v in json.loads(cfg_path.read_text()).items() if k in {f.name for f in fields(TrainConfig)}})
    ck = load_checkpoint(run_dir / "checkpoints" / "last.pt")
    rig = Rig(cfg, in_channels=ck.get("in_channels", 4))
    rig.load_state_dict(ck["model"])
    return rig.to(device).eval(), cfg


# --------------------------------------------------------------------------------------------------
# figures


def plot_history(history: list, path: Path):
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    ep = [h["epoch"] for h in history]
    ax.plot(ep, [h["train_loss"] for h in history], color="tab:blue", label="train")
    ax.plot(ep, [h["test_loss"] for h in history], color="tab:orange", label="test")
    ax.set_xlabel("epoch")
    ax.set_ylabel("L2 loss (Eq. 3.3)")
    ax.set_yscale("log")
    ax.legend()
    ax.set_title("Loss per epoch (cf. Fig. 4-2)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def save_snapshot(stack, out, path: Path, title: str):
    import matplotlib.pyplot as plt

    from . import viz

    n = stack.shape[1] - 1
    fig, axs = plt.subplots(2, n + 1, figsize=(1.8 * (n + 1), 3.8))
    viz.show(axs[0, 0], stack[0, 0], "bind")
    viz.show(axs[1, 0], viz.colorize_weights(out.weights[0], stack[0, 0, 3] if stack.shape[2] == 4 else None), "weights")
    for k in range(n):
        viz.show(axs[0, k + 1], stack[0, k + 1], f"target {k + 1}")
        viz.show(axs[1, k + 1], out.output[0, k].clamp(0, 1), f"output {k + 1}")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


# --------------------------------------------------------------------------------------------------
# the trainer


def part_quality(rig: Rig, test: dict) -> dict:
    """The part metrics of `metrics` on the held-out characters (logged every epoch)."""
    from . import metrics

    with torch.no_grad():
        a = rig.net_a(test["bind"].to(next(rig.parameters()).device))
    w = (a[0] if isinstance(a, tuple) else a).cpu()
    r = metrics.evaluate_weights(w, test, poses=0)
    return {k: r[k] for k in ("part_miou", "grouped_channels", "split_parts", "disconnected_channels")}


def _dist_info():
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    return rank, world


def train(cfg: TrainConfig, out_dir, resume: bool = False, quiet: bool = False, evaluate_fn=None) -> dict:
    """Train a rig; returns `{"history": [...], "run_dir": path, "step": last step, "stopped": why}`.

    `evaluate_fn(rig, test_batch) -> dict` adds metrics to every epoch's record (the part metrics
    of `metrics` when the data has ground truth)."""
    from tqdm.auto import tqdm

    from . import config as runtime

    cfg = cfg.resolved()
    if evaluate_fn is None:
        evaluate_fn = part_quality
    rank, world = _dist_info()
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
    data = _Data(cfg, rank, world)
    cfg.size, cfg.n = data.size, data.n
    ckpt_path = out_dir / "checkpoints" / "last.pt"
    if is_main:
        (out_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
        (out_dir / "snapshots").mkdir(exist_ok=True)
        if not resume and ckpt_path.exists():
            raise TrainingError(f"{out_dir} already holds a run; use --resume to continue it or another --out")

    torch.manual_seed(cfg.seed)
    in_ch = data.test["bind"].shape[1]
    rig = Rig(cfg, in_channels=in_ch).to(device)
    opt = torch.optim.Adam(rig.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
    step, history = 0, []
    if resume and ckpt_path.exists():
        ck = load_checkpoint(ckpt_path, cfg)
        rig.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        torch.set_rng_state(ck["rng"]["torch"])
        np.random.set_state(ck["rng"]["numpy"])
        random.setstate(ck["rng"]["python"])
        step, history = ck["step"], ck["history"]
    model = rig
    if distributed:
        model = nn.parallel.DistributedDataParallel(rig, device_ids=[device.index] if device.type == "cuda" else None)

    if is_main:
        (out_dir / "config.json").write_text(json.dumps({**asdict(cfg), "world_size": world}, indent=2, default=str))
        steps_log = out_dir / "steps.jsonl"
        if steps_log.exists():  # drop steps after the checkpoint we resume from
            kept = [ln for ln in steps_log.read_text().splitlines() if ln and json.loads(ln)["step"] <= step]
            steps_log.write_text("".join(k + "\n" for k in kept))
        elif step:
            steps_log.touch()

    spe = data.steps_per_epoch
    total = cfg.epochs * spe
    if cfg.max_steps is not None:
        total = min(total, cfg.max_steps)
    test_stack = stack_of(data.test).to(device)

    def save(step_now):
        if not is_main:
            return
        _atomic_torch_save({
            "model": rig.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
            "rng": {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()},
            "step": step_now, "history": history, "config": asdict(cfg), "in_channels": in_ch,
        }, ckpt_path)

    def set_locks(epoch):
        lock_b = epoch < cfg.lock_b_epochs
        lock_mask = epoch < cfg.lock_mask_epochs
        return [*(rig.net_b.parameters() if lock_b else []), *(rig.net_a.mask_parameters() if lock_mask else [])]

    t_start = time.perf_counter()
    seconds_before = history[-1]["seconds"] if history else 0.0
    # a time budget far below the epoch budget: count steps without a misleading total, show the time left
    time_bound = cfg.max_minutes is not None and cfg.max_steps is None and total > 100_000
    bar = tqdm(total=None if time_bound else total, initial=step, desc="train", unit="step",
               disable=quiet or not is_main, dynamic_ncols=True)
    stopped = "done"
    epoch_losses = []
    last_good = step
    while step < total:
        epoch = step // spe
        locked = set_locks(epoch)
        batch = data.batch(step)
        stack = stack_of(batch).to(device)
        blur = cfg.coarse_to_fine * max(0.0, 1 - step / max(1, 0.7 * total)) if cfg.coarse_to_fine else 0.0
        g = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step)
        model.train()
        loss, terms, _ = model(stack, cfg.regularizer, cfg.reg_weight, blur, g, cfg.usage)
        if not torch.isfinite(loss):
            bar.close()
            raise TrainingError(f"non-finite loss ({loss.item()}) at step {step + 1}; the last good checkpoint "
                                f"(step {last_good}) is kept in {ckpt_path}")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        for p in locked:  # staggered training (§3.4.2): frozen parts get no update
            p.grad = None
        opt.step()
        sched.step()
        step += 1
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
        out_of_time = cfg.max_minutes is not None and elapsed > 60 * cfg.max_minutes
        if distributed and cfg.max_minutes is not None:  # every rank stops at the same step
            import torch.distributed as dist

            flag = torch.tensor([float(out_of_time)], device=device)
            dist.all_reduce(flag, op=dist.ReduceOp.MAX)
            out_of_time = bool(flag.item())
        end_of_epoch = step % spe == 0 or step == total or out_of_time
        if end_of_epoch:
            rig.eval()
            with torch.no_grad():
                out = procedure.procedure_a(rig.net_a, rig.net_b, test_stack)
                test_loss = float(procedure.l2(out.output, test_stack[:, 1:]))
                alpha = test_stack[:, 0, 3] if in_ch == 4 and cfg.background == "none" else (
                    out.mask[:, 0] if out.mask is not None else torch.ones_like(test_stack[:, 0, 0]))
                rec = {"epoch": epoch + 1, "step": step, "train_loss": float(np.mean(epoch_losses)),
                       "test_loss": test_loss, **collapse_metrics(out.weights, alpha),
                       "seconds": round(seconds_before + elapsed, 2), "lr": opt.param_groups[0]["lr"]}
                if evaluate_fn is not None and data.has_gt:
                    rec.update(evaluate_fn(rig, data.test))
            history.append(rec)
            epoch_losses = []
            if is_main:
                with open(out_dir / "history.jsonl", "w") as f:
                    f.writelines(json.dumps(h) + "\n" for h in history)
                plot_history(history, out_dir / "loss.png")
                if cfg.snapshot:
                    save_snapshot(test_stack.cpu(), procedure.ProcedureOutput(out.output.cpu(), out.weights.cpu(), out.tinv.cpu()),
                                  out_dir / "snapshots" / f"epoch_{epoch + 1:04d}.png", f"epoch {epoch + 1}, step {step}")
        if end_of_epoch or step % cfg.checkpoint_every == 0:
            save(step)
            last_good = step
        if out_of_time:
            stopped = f"max_minutes={cfg.max_minutes} reached"
            break
    bar.close()
    if step >= total and cfg.max_steps is not None and total == cfg.max_steps:
        stopped = f"max_steps={cfg.max_steps} reached"
    save(step)
    if distributed:
        import torch.distributed as dist

        dist.barrier()
    return {"history": history, "run_dir": str(out_dir), "step": step, "stopped": stopped, "rig": rig}
