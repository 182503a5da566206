"""Run directories: atomic checkpoints, reading them back to resume, and loading the rig a run keeps.

A run directory holds `config.json` (the full `recipes.TrainConfig`), `history.jsonl` (one JSON object per epoch:
`epoch`, `step`, `train_loss`, `test_loss`, `collapse`, `channels_2pct`, `seconds`, and part metrics when the data has
ground truth; a last record for the kept rig where it differs from the last epoch's), `steps.jsonl` (the loss of every
step, and its re-seeding events), `loss.png`, `snapshots/` and `checkpoints/last.pt`.

A checkpoint holds the training state (`model`, `optimizer`, RNG states, `step`, `history`, the re-seeding state, the
moving average `average`, Adam's epoch so far, the seconds trained and the last step's progress) and, under `kept`, the
one model the run's weights come from: the rig after the events after training where they ran, else the moving average
where the run keeps one, else the last step's rig — with its name. A finished run's `last.pt` holds the training state
from before the events (`finished`, and its closing history records under `after`). Beside it, `branch-STEP.pt`: the
state at each step where a schedule switched (`recipes.TrainConfig.schedule_points`), where a resume under a larger
budget may have to continue from (`resume_point`).
"""

import contextlib
import json
import os
from dataclasses import replace
from pathlib import Path

import torch

from .model import RigModel
from .recipes import TrainConfig

# what `kept` can be, best first ("motion relabelling": the rig the motion event of `grouping` regrouped, the name
# checkpoints have carried since its first stage)
KEPT_FROM = ("motion relabelling", "events after training", "moving average", "last step")


class TrainingError(RuntimeError):
    """A run that cannot go on (non-finite loss, bad checkpoint): the message says why and where."""


@contextlib.contextmanager
def atomic_path(path):
    """A temporary path beside `path` to write to; renamed onto `path` when the block ends, removed if it fails: a file
    is whole or absent (a run killed while saving keeps its last checkpoint; a command that fails leaves nothing)."""
    path = Path(path)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_save(obj, path: Path) -> None:
    """torch.save to `path` through `atomic_path`."""
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def _read(path) -> dict:
    """A checkpoint's contents; a missing, corrupt or foreign file is a clear error."""
    path = Path(path)
    if not path.exists():
        raise TrainingError(f"no checkpoint at {path}")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:
        raise TrainingError(f"checkpoint {path} is unreadable ({type(e).__name__}: {e}); delete it to start again") from e
    if not isinstance(ck, dict) or "model" not in ck or "config" not in ck:
        raise TrainingError(f"checkpoint {path} is not a deeprig-lite checkpoint")
    return ck


def load_checkpoint(path, cfg: TrainConfig | None = None) -> dict:
    """Read a checkpoint to resume `cfg`'s run; a corrupt file, one made by an older deeprig-lite or one made with
    another configuration is a clear error."""
    ck = _read(path)
    if "kept" not in ck:
        raise TrainingError(f"checkpoint {path} was made by an older deeprig-lite: its rig loads (load_run), but the run cannot "
                            f"be resumed; start a fresh run")
    if cfg is not None:
        keys = ("m", "n", "size", "mask", "transform", "b_design", "fraction", "activation", "data", "recipe", "seed")
        diff = {k: (ck["config"].get(k), getattr(cfg, k)) for k in keys if ck["config"].get(k) != getattr(cfg, k)}
        if diff:
            raise TrainingError(f"checkpoint {path} was made with another configuration: "
                                + ", ".join(f"{k}={a!r} there, {b!r} now" for k, (a, b) in diff.items()))
    return ck


def resume_point(folder, cfg: TrainConfig, total: int, progress_at, points) -> tuple:
    """`(checkpoint, newest step)`: the checkpoint a run resumed under `cfg`'s budget continues from, and the step of
    `last.pt`. Of `last.pt` and the branch checkpoints (saved where the old budget's schedules switched:
    `branch-STEP.pt`), the latest whose steps the new budget would have taken alike: at most `total` steps, each
    schedule point in `points` that the old run passed passed at the same step under the new budget
    (`progress_at(step, seconds)`), and none passed that the old run had not. The checkpoint is None where no state
    qualifies: start again."""
    candidates = [load_checkpoint(path, cfg) for path in [Path(folder) / "last.pt", *sorted(Path(folder).glob("branch-*.pt"))]]
    fit = [ck for ck in candidates if ck["step"] <= total and _same_steps(ck, progress_at, points)]
    return max(fit, key=lambda ck: ck["step"], default=None), candidates[0]["step"]


def _same_steps(ck: dict, progress_at, points) -> bool:
    k, crossed = ck["step"], ck.get("crossed")
    if not k or crossed is None:  # the start, or a checkpoint of an older deeprig-lite (resumed as it is)
        return True
    for p in points:
        if p in crossed:
            c, before, at = crossed[p]
            if not progress_at(c - 1, before) < p <= progress_at(c, at):
                return False
        elif progress_at(k - 1, ck["seconds_last"]) >= p:
            return False
    return True


def drop_branches_after(folder, step: int) -> None:
    """Delete the branch checkpoints past `step`: a run resumed from `step` leaves their timeline."""
    for path in Path(folder).glob("branch-*.pt"):
        if int(path.stem.split("-")[1]) > step:
            path.unlink()


def kept(ck: dict) -> tuple:
    """`(state_dict, what it is)` of the rig a checkpoint keeps (one of `KEPT_FROM`)."""
    if "kept" in ck:
        return ck["kept"]["state"], ck["kept"]["from"]
    # checkpoints of older deeprig-lite: the same order, under their old names, and a buffer Network A no longer has
    state, source = next((ck[k], name) for k, name in zip(("final_model", "ema_model", "model"), KEPT_FROM[1:]) if ck.get(k))
    return {k: v for k, v in state.items() if k != "net_a.active"}, source


# the neutral values of the options older runs' config.json may name that change the networks' shapes (retired: see
# results/rig_quality.md, "Tried and retired"); a run that used one cannot be loaded here
_RETIRED_SHAPES = {"a_width": 16, "a_norm": False}
# older config.json files: flat names of what is now in the groups
_FLAT = {"reseed_every": ("reseed", "every"), "reseed_share": ("reseed", "share"), "reseed_until": ("reseed", "until"),
         "reseed_source": ("reseed", "source"), "reseed_teach": ("reseed", "teach"), "split_trial": ("reseed", "trial"),
         "split_trial_from": ("reseed", "trial_from"), "final_splits": ("events", "splits"),
         "final_recuts": ("events", "recuts"), "final_weak_share": ("events", "weak_share"),
         "final_merge_ratio": ("events", "merge_ratio")}
# what runs saved before a recipe field existed did instead (their config.json lacks it)
_BEFORE = dict(composite="sum", b_read_size=0, small_size=0, small_until=0.0, a_segments=0.0, ema=0.0, a_band=0, a_gate=0.0, a_vote=False,
               reseed=dict(until=0.8, source="blame", teach=0, trial=0.0, trial_from=0.0),
               events=dict(splits=0, recuts=0, weak_share=0.0, merge_ratio=0.0, motion=0))


def read_config(run_dir) -> TrainConfig:
    """The `TrainConfig` of a run directory (older runs' flat `config.json` too)."""
    path = Path(run_dir) / "config.json"
    if not path.exists():
        raise FileNotFoundError(f"{run_dir} is not a run directory (no config.json)")
    saved = json.loads(path.read_text())
    used = {k: saved[k] for k, neutral in _RETIRED_SHAPES.items() if k in saved and saved[k] != neutral}
    if used:
        raise TrainingError(f"{run_dir} was trained with {used}, options since retired; `git show ba7c9b3:deeprig_lite/training.py` "
                            f"has the code that loads it")
    groups = {g: {**_BEFORE[g], **(saved.get(g) or {})} for g in ("reseed", "events")}
    for flat, (group, name) in _FLAT.items():
        if flat in saved and saved[flat] is not None:
            groups[group][name] = saved[flat]
    if groups["reseed"].get("source") not in (None, "blame", "gain"):
        groups["reseed"]["source"] = "blame"  # retired in-training sources: the rig loads all the same
    events = groups["events"]  # the motion event's retired stages (EM rounds in `motion`, `clusters` its last stage; their
    # code last lived in commit a74860b): an older run's event is the one there is now
    last_stage = events.pop("clusters", 0)
    events["motion"] = int(bool(events.get("motion") or last_stage))
    return TrainConfig.from_dict({**_BEFORE, **saved, **groups})


def framing(run_dir, cfg: TrainConfig) -> dict:
    """How the run's training data framed its characters (`images.framing_of`, in its `config.json`); for runs written
    before it was kept, that of Dataset A's characters at the run's size."""
    saved = json.loads((Path(run_dir) / "config.json").read_text()).get("framing")
    if saved:
        return saved
    from . import characters, images

    return images.framing_of(characters.generate(64, characters.CharacterConfig(size=cfg.size), seed=0)["bind"])


def check_start(run_dir, m: int) -> None:
    """A clear error where `run_dir` holds no trained run to start a new run of `m` channels from (`TrainConfig.start`),
    or its rig has another number of channels (read from its config, the checkpoint left unread)."""
    if not (Path(run_dir) / "checkpoints" / "last.pt").exists():
        raise TrainingError(f"start: no trained run in {run_dir} (no checkpoints/last.pt)")
    theirs = read_config(run_dir).m
    if theirs != m:
        raise TrainingError(f"start: the rig of {run_dir} has m = {theirs} channels; this run has m = {m}")


def load_start(rig, run_dir) -> None:
    """Start `rig` (`model.RigModel`, a new run's) from the rig the run in `run_dir` keeps (`check_start`); a clear error
    where its networks do not fit the new run's (another m, image channels, Network B's design)."""
    check_start(run_dir, rig.net_a.config.m)
    source, _ = load_run(run_dir)
    theirs, mine = source.net_a.config.in_channels, rig.net_a.config.in_channels
    if theirs != mine:
        raise TrainingError(f"start: the rig of {run_dir} reads {theirs}-channel images; this run's are {mine}-channel")
    try:
        rig.load_state_dict(source.state_dict())
    except RuntimeError as e:
        last = str(e).strip().splitlines()[-1].strip()
        raise TrainingError(f"start: the rig of {run_dir} does not fit this run's networks ({last})") from e


def load_run(run_dir, device="cpu", trained: bool = False) -> tuple:
    """`(rig, config)` of a trained run: the rig its last checkpoint keeps (`kept`), in eval mode, as a `model.RigModel` (made
    with the settings the checkpoint keeps beside it, where an event changed them: `grouping.KEPT_SETTINGS`); the config
    is the run's own. With `trained`, the rig of the last training step instead (before any event after training, with the
    run's own settings)."""
    run_dir = Path(run_dir)
    cfg = read_config(run_dir)
    ck = _read(run_dir / "checkpoints" / "last.pt")
    settings = {} if trained else ck.get("kept", {}).get("settings", {})
    rig = RigModel(replace(cfg, **settings), in_channels=ck.get("in_channels", 4))
    try:
        rig.load_state_dict(ck["model"] if trained else kept(ck)[0])
    except RuntimeError as e:  # a config.json edited or copied from another run
        first = str(e).strip().splitlines()
        raise TrainingError(f"{run_dir}: the checkpoint does not fit the run's config.json ({first[-1].strip() if first else e})") from e
    return rig.to(device).eval(), cfg
