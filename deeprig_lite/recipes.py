"""The training configuration (`TrainConfig`) and the named recipes: `thesis` (§3.4 as written) and `parts` (ours, the
default). A recipe fills every field left at None; a value given explicitly (0 included) is kept.

`TrainConfig` holds what a student reads first (data, sizes, the networks' variants, the optimiser, budgets) at its top
level; the `parts` recipe's own moves are two small groups: `Reseeding` (dead channels restarted as splits during
training, `reseeding`) and `Events` (splits and re-cuts on the finished rig, `refinement`). What each step of `parts`
buys, and where it was measured, is the summary page of results/rig_quality.md.
"""

import math
from dataclasses import asdict, dataclass, field, fields, replace

from . import procedure, skinning


@dataclass
class Reseeding:
    """Re-seeding dead channels during training (`reseeding`): a channel that wins no pixels gets no gradient and
    stays dead, so every `every` steps it is restarted as a split of a live channel. None: the recipe's."""

    every: int | None = None  # steps between re-seeding events (0 = off)
    share: float = 0.01  # a channel winning (argmax) less than this share of the characters' pixels is dead
    until: float | None = None  # re-seeding stops at this fraction of the run
    source: str | None = None  # the channel split: "blame" (the largest blamed error, `reseeding.channel_fit`) or "gain"
    # (the largest split gain, `reseeding.split_gains`: how much the loss falls when its far half moves on its own)
    teach: int | None = None  # steps on the copy's row of Network A's output layer that start it on its half (0 = off)
    trial: float | None = None  # an event's splits are judged this fraction of `every` later: a split whose copy or source
    # then wins less than `share` is undone (`reseeding.restore_channels`; 0 = always kept) ...
    trial_from: float | None = None  # ... from this fraction of the run on


@dataclass
class Events:
    """The events after training (`refinement`) on the rig a run keeps, on fresh training characters. None: the recipe's."""

    splits: int | None = None  # up to this many split events per round (`refinement.final_splits`; 0 = off)
    recuts: int | None = None  # up to this many boundary re-cuts per round (`refinement.final_recuts`; 0 = off)
    weak_share: float | None = None  # a channel winning less than this share is re-seeded too, where the labels get more
    # of one colour each (0 = only dead channels)
    merge_ratio: float | None = None  # with no channel dead or weak, one of two channels sharing a part is freed for a
    # channel whose best cut is this many times as two-coloured (0 = off)
    motion: int | None = None  # a file of one character's poses: the motion event, the rig's channels regrouped from
    # fragments by the fragments' own motions (`grouping.after_training`; 1 = on, 0 = off; a file of several characters skips it)


RECIPES = {
    # the thesis's methodology (§3.4): Adam, lr 2.2e-4, batch 8, L2 (Eq. 3.3), random initial transforms, Network B
    # regressing the transforms from the whole stack, Eq. 3.2's sum
    "thesis": dict(lr=2.2e-4, batch_size=8, regularizer="none", init="random", b_design="regress", b_read_size=0,
                   composite="sum", a_segments=0.0, a_band=0, a_gate=0.0, a_vote=False, small_size=0, small_until=0.0, ema=0.0,
                   reseed=dict(every=0, until=0.8, source="blame", teach=0, trial=0.0, trial_from=0.0),
                   events=dict(splits=0, recuts=0, weak_share=0.0, merge_ratio=0.0, motion=0)),
    # ours (results/rig_quality.md's summary page has each step's measured gain): Network B finds a keypoint and an
    # orientation per joint (networks.KeypointNetworkB) reading the images pooled to 32², Adam at 1e-3, overlapping moved
    # layers average (the normalized composite), Network A's logits averaged over the bind image's superpixels, a 32²
    # size curriculum for the first half of a streamed run, dead channels re-seeded every 50 steps as taught splits
    # ranked by gain and judged from half the run on, the rig kept is the moving average of the weights once
    # re-seeding ends, then the events after training, and the kept rig re-cuts its boundary band by colour, pools a
    # character only where the pooling agrees with the network's own labels (the pooling gate) and, where no colour region
    # of the bind image holds more than two of its channels, gives each colour region's stray pixels to the channel at home
    # there
    "parts": dict(lr=1e-3, batch_size=8, regularizer="none", init="random", b_design="keypoints", b_read_size=32,
                  composite="normalized", a_segments=5.0, a_band=4, a_gate=0.1, a_vote=True, small_size=32, small_until=0.5, ema=0.98,
                  reseed=dict(every=50, until=0.8, source="gain", teach=10, trial=0.5, trial_from=0.5),
                  events=dict(splits=3, recuts=12, weak_share=0.03, merge_ratio=1.5, motion=0)),
}
# what a recipe does differently on a dataset file (one character, many epochs) than on the stream of fresh characters:
# no size curriculum, splits by blamed error (every event is at full size there), untaught, never undone, re-seeding
# until half the run, no moving average, no pooling gate (round 29: level there, the motion event decides which pixels
# go together), and after training, on a file of one character's poses, first the motion event (the channels regrouped
# from fragments by their motions, `grouping`; results/rig_quality.md, rounds 34-35), then the stream's colour events,
# where its bind image shows that its colours name the rig's parts (`refinement.colour_names_parts`, round 43)
FOR_FILES = {"parts": dict(small_size=0, small_until=0.0, ema=0.0, a_gate=0.0,
                           reseed=dict(source="blame", teach=0, until=0.5, trial=0.0),
                           events=dict(motion=1))}
# what a recipe does differently on one character's file started from another run's rig (`TrainConfig.start`, a stream's):
# Network A is frozen through training, so nothing is re-seeded, and no event after training changes it (measured at 5
# minutes on the benchmark's characters, results/rig_quality.md round 44): the colour events cost 0.04-0.16 part mIoU on
# three of four parts-paint rigs (the stream's rig went through them on 64 characters at a time) and the motion event,
# where it kept its regrouping, lowered all three clothed and one-colour rigs (-0.011 to -0.067) and the footage's held-out
# L2; the kept rig pools a character only where the pooling agrees with the network's own labels, as the stream's rig was
# made to (always pooled, two one-colour rigs scored 0.578 and 0.525 where the start rig alone scored 0.782 and 0.783)
FOR_START = {"parts": dict(a_gate=RECIPES["parts"]["a_gate"], reseed=dict(every=0), events=dict(splits=0, recuts=0, motion=0))}
DEFAULT_RECIPE = "parts"  # what `deeprig-lite train` and `deeprig-lite demo` use unless told
# from the thesis's recipe to ours, one addition at a time (each row keeps the ones before it): the rungs notebook 06 and
# `benchmarks/run_ablations.py --which ladder` train at one budget; the last rung is the `parts` recipe on the stream
LADDER = [
    ("thesis", {}),
    ("+ keypoint Network B", dict(b_design="keypoints", b_read_size=32, lr=1e-3)),
    ("+ normalized composite", dict(composite="normalized")),
    ("+ superpixel pooling", dict(a_segments=5.0)),
    ("+ 32² curriculum", dict(small_size=32, small_until=0.5)),
    ("+ re-seeding (taught splits by gain, trials)", dict(reseed=dict(every=50, until=0.8, source="gain", teach=10, trial=0.5,
                                                                       trial_from=0.5))),
    ("+ weight averaging", dict(ema=0.98)),
    ("+ events after training, band re-cut, pooling gate, colour-region vote",
     dict(events=dict(splits=3, recuts=12, weak_share=0.03, merge_ratio=1.5), a_band=4, a_gate=0.1, a_vote=True)),
]


def ladder(**common) -> list:
    """`LADDER` as `(name, TrainConfig)` pairs, resolved: the thesis recipe with each rung's additions and all those before
    it, every one with the `common` fields (size, budget, seed, ...). The last is the `parts` recipe (checked)."""
    out, acc = [], {}
    for name, add in LADDER:
        for k, v in add.items():
            acc[k] = {**acc.get(k, {}), **v} if isinstance(v, dict) else v
        top = {k: v for k, v in acc.items() if k not in ("reseed", "events")}
        groups = {"reseed": Reseeding(**acc.get("reseed", {})), "events": Events(**acc.get("events", {}))}
        out.append((name, TrainConfig(recipe="thesis", **common, **top, **groups).resolved()))
    parts = TrainConfig(recipe="parts", **common).resolved()
    if replace(out[-1][1], recipe="parts") != parts:
        raise AssertionError("the ladder's last rung is not the parts recipe")
    return out


@dataclass
class TrainConfig:
    """Everything a run needs; saved as `config.json`. Fields at None take the recipe's value (`resolved`)."""

    recipe: str = DEFAULT_RECIPE  # a key of RECIPES
    # data
    data: str | None = None  # dataset .npz; None streams fresh Dataset A characters
    size: int = 64  # image side S (streaming; a file sets its own)
    n: int = 4  # target poses (streaming; a file sets its own)
    alpha: float = 35.0  # streaming pose range (degrees)
    coupling: float = 0.0  # streaming coupling
    distal: float = 1.0  # streaming: the distal joints' pose range, a multiple of alpha's (characters.CharacterConfig.distal)
    background: str = "none"  # streaming background (masking experiments)
    paint: str = "parts"  # streaming: how the characters are painted (characters.PAINTS; the held-out ones too)
    poses: str = "alpha"  # streaming: the target poses, the α-range sampler or motion capture (characters.POSES)
    test_fraction: float = 0.1  # fixed data: held-out share
    test_samples: int = 32  # streaming: held-out characters
    # the networks (§3.3)
    m: int = 15  # weight channels
    fraction: float = 0.75  # Network A's weights-texture size w₂ / S (§3.4.1)
    activation: str = "softmax"  # Network A: softmax / sigmoid (the thesis's text)
    mask: bool = False  # Network A's mask head (§3.3.2)
    a_segments: float | None = None  # > 0: Network A's logits averaged over the bind image's superpixels of this scale
    a_band: int | None = None  # > 0: the kept rig re-cuts its weights' boundary band by colour within this radius
    # (refinement.band_recut; 0 = off)
    a_gate: float | None = None  # > 0: the kept rig pools a character only where that changes at most this share of its labels
    # (networks.pooling_gate; 0 = always pooled)
    a_vote: bool | None = None  # the kept rig gives each colour region's stray pixels to the channel at home there, on a bind
    # image where no colour region holds more than two of its channels (refinement.region_vote, refinement.votes)
    b_design: str | None = None  # Network B: "regress" (the thesis) or "keypoints" (networks.KeypointNetworkB)
    b_read_size: int | None = None  # the keypoint design reads larger images average-pooled to this side (0 = as they are)
    transform: str = "rigid"  # Network B's output: rigid / affine (§3.4.1)
    init: str | None = None  # Network B's initial transforms: random (the thesis) / identity
    composite: str | None = None  # moved layers combine by "sum" (Eq. 3.2) or "normalized" (skinning.render_eq32)
    start: str | None = None  # a run directory (a stream's, `deeprig-lite demo`'s) whose kept rig starts this run on one
    # character's file: its Network A is kept (frozen: only Network B learns the character's motion; `FOR_START`)
    # the loss and the optimiser (§3.3.5, §3.4)
    regularizer: str | None = None  # procedure.REGULARIZERS
    lr: float | None = None  # Adam's learning rate
    batch_size: int | None = None  # samples per step
    # schedule and budgets
    epochs: int = 500  # epochs (fixed data) or epochs of steps_per_epoch steps (streaming)
    steps_per_epoch: int = 50  # streaming: steps per "epoch"
    max_steps: int | None = None  # stop after this many steps (a clean stop with a checkpoint)
    max_minutes: float | None = None  # stop after this much time in all (a resumed run's earlier time and the events included)
    seed: int = 0  # everything random derives from it
    lock_b_epochs: int = 0  # staggered training (§3.4.2): Network B frozen for the first h epochs
    lock_mask_epochs: int = 0  # staggered training: the mask head frozen for the first k epochs
    small_size: int | None = None  # size curriculum: images larger than this side train at it first ... (0 = off)
    small_until: float | None = None  # ... until this fraction of the run; the test set stays full size
    ema: float | None = None  # the rig kept is the moving average of the parameters, this decay per step, from the end of
    # re-seeding on (0 = off)
    reseed: Reseeding = field(default_factory=Reseeding)  # dead channels during training
    events: Events = field(default_factory=Events)  # the events after training
    # the machine
    prefetch: bool = True  # make the next batch on a thread while a step trains (the same batches)
    checkpoint_every: int = 25  # steps between checkpoints (and at every epoch end)
    snapshot: bool = True  # per-epoch snapshot images
    device: str | None = None  # None: CUDA when present
    threads: int | None = None  # None: the config module's policy (with `processes` > 1: each process its share of the cores)
    processes: int | None = 1  # training processes on this machine, one model each (DistributedDataParallel), every
    # step's batch_size samples split between them; > 1 is started by `training.train` itself (under torchrun: leave it at
    # 1); None: `training.auto_processes` (2 for one character's file on a CPU of 2 or more cores, the CLI's default)
    extra: dict = field(default_factory=dict)  # free-form notes (e.g. the command line)

    def __post_init__(self):
        if isinstance(self.reseed, dict):  # from config.json
            self.reseed = Reseeding(**self.reseed)
        if isinstance(self.events, dict):
            self.events = Events(**self.events)

    def resolved(self) -> "TrainConfig":
        """A copy with the recipe's values filled in where this one has None; with a dataset file, the recipe's values
        for files (`FOR_FILES`) take precedence over its stream values, and from a start rig those of `FOR_START` over both."""
        if self.recipe not in RECIPES:
            raise ValueError(f"unknown recipe {self.recipe!r}; choose from {sorted(RECIPES)}")
        values = RECIPES[self.recipe]
        for applies, over in ((self.data, FOR_FILES), (self.start, FOR_START)):
            extra = over.get(self.recipe, {}) if applies else {}
            values = {**values, **extra, **{g: {**values[g], **extra[g]} for g in ("reseed", "events") if g in extra}}
        top = {k: values[k] for k in values if k not in ("reseed", "events") and getattr(self, k) is None}
        groups = {g: replace(getattr(self, g), **{k: v for k, v in values[g].items() if getattr(getattr(self, g), k) is None})
                  for g in ("reseed", "events")}
        return replace(self, **top, **groups).validate()

    def to_dict(self) -> dict:
        return asdict(self)

    def schedule_points(self) -> tuple:
        """The fractions of the run at which a schedule switches (of a resolved config): the size curriculum's end,
        re-seeding's end (where the moving average starts), the split trials' start. A run resumed under another budget
        is the run that budget would have made only up to the first of these its old budget had passed and its new one
        has not (`training.train` resumes from there)."""
        r = self.reseed
        points = {self.small_until} if self.small_size and self.small_size < self.size else set()
        if r.every:
            points |= {r.until, *([r.trial_from] if r.trial else [])}
        return tuple(sorted(p for p in points if 0 < p <= 1))

    @classmethod
    def from_dict(cls, saved: dict) -> "TrainConfig":
        """A config from `config.json` (its own fields only: a run's file also notes `world_size`)."""
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in saved.items() if k in names})

    def validate(self) -> "TrainConfig":
        r, e = self.reseed, self.events
        unset = [k for k in RECIPES[self.recipe] if k not in ("reseed", "events") and getattr(self, k) is None]
        unset += [f"{g}.{k}" for g in ("reseed", "events") for k, v in asdict(getattr(self, g)).items() if v is None]
        if unset:
            raise ValueError(f"{unset} are unset: call resolved() to fill them from the recipe")
        if self.m < 1:
            raise ValueError(f"m must be >= 1, got {self.m}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if self.processes is not None and (self.processes < 1 or self.batch_size % self.processes):
            raise ValueError(f"processes must be >= 1 and divide batch_size ({self.batch_size}), got {self.processes}")
        if self.epochs < 1 or self.steps_per_epoch < 1:
            raise ValueError("epochs and steps_per_epoch must be >= 1")
        if self.lr <= 0 or not math.isfinite(self.lr):
            raise ValueError(f"lr must be a positive number, got {self.lr}")
        if self.regularizer not in procedure.REGULARIZERS:
            raise ValueError(f"regularizer must be one of {procedure.REGULARIZERS}, got {self.regularizer!r}")
        if self.composite not in skinning.COMPOSITES:
            raise ValueError(f"composite must be one of {skinning.COMPOSITES}, got {self.composite!r}")
        if self.small_size and (self.small_size < 16 or not 0 < self.small_until <= 1):
            raise ValueError(f"small_size must be >= 16 and small_until in (0, 1], got {self.small_size}, {self.small_until}")
        if self.b_read_size and self.b_read_size < 16:
            raise ValueError(f"b_read_size must be 0 or >= 16, got {self.b_read_size}")
        if self.a_band < 0:
            raise ValueError(f"a_band (the radius of the weights' boundary band re-cut) must be >= 0, got {self.a_band}")
        if not 0 <= self.a_gate <= 1:
            raise ValueError(f"a_gate (a share of a character's pixels) must be in [0, 1], got {self.a_gate}")
        if self.a_segments < 0:
            raise ValueError(f"a_segments (a superpixel scale) must be >= 0, got {self.a_segments}")
        if not 0 <= self.ema < 1:
            raise ValueError(f"ema (a decay per step) must be in [0, 1), got {self.ema}")
        if r.every < 0 or not 0 <= r.share < 1 or r.teach < 0:
            raise ValueError(f"reseed.every and reseed.teach must be >= 0 and reseed.share in [0, 1), got {r.every}, {r.teach}, "
                             f"{r.share}")
        if not 0 < r.until <= 1:
            raise ValueError(f"reseed.until must be in (0, 1], got {r.until}")
        if r.source not in ("blame", "gain"):
            raise ValueError(f"reseed.source must be 'blame' or 'gain', got {r.source!r}")
        if not 0 <= r.trial < 1 or not 0 <= r.trial_from <= 1:
            raise ValueError(f"reseed.trial must be in [0, 1) and reseed.trial_from in [0, 1], got {r.trial}, {r.trial_from}")
        if self.start and not self.data:
            raise ValueError("start (a run whose rig starts this one) needs a dataset file of one character (data)")
        if self.start and r.every:
            raise ValueError("a run from a start rig keeps its Network A through training: re-seeding (reseed.every) must be 0")
        if e.splits < 0 or e.recuts < 0:
            raise ValueError(f"events.splits and events.recuts must be >= 0, got {e.splits}, {e.recuts}")
        if not 0 <= e.weak_share < 0.5:
            raise ValueError(f"events.weak_share (a share of the pixels) must be in [0, 0.5), got {e.weak_share}")
        if e.merge_ratio < 0:
            raise ValueError(f"events.merge_ratio (a ratio of two colour contrasts) must be >= 0 (0 = off), got {e.merge_ratio}")
        if e.motion not in (0, 1):
            raise ValueError(f"events.motion (the motion event) must be 0 or 1, got {e.motion}")
        if e.motion and not self.data:
            raise ValueError("events.motion regroups one character's weights by its poses: it needs a dataset file (data), "
                             "not the stream")
        return self
