"""Training (thesis §3.4, §3.4.2, §4.1-4.2): recipes, the resumable trainer, staggered training, the
collapse metric, and loading a trained run.

A run directory holds `config.json` (the full configuration), `history.jsonl` (one JSON object per
epoch: `epoch`, `step`, `train_loss`, `test_loss`, `collapse`, `channels_2pct`, `seconds`, and part
metrics when the data has ground truth), `steps.jsonl` (the loss of every step), `loss.png`
(Fig. 4-2/4-4: train blue, test orange; redrawn at most every `PLOT_EVERY_S` and at the run's end),
`snapshots/` (per-epoch renders, Fig. 4-1) and `checkpoints/last.pt` (model, optimiser, scheduler, RNG states, step; written atomically).

Data: a dataset file with a seeded train/test split (the thesis: epochs over ~500 samples), or a
stream of fresh Dataset A characters (an "epoch" is `steps_per_epoch` steps) with a fixed held-out
set of characters the model never trains on. Every batch is a pure function of (seed, rank, step),
so a run killed at any point and resumed from its last checkpoint reproduces the same losses; the next
step's batch is made on a thread while a step trains (`prefetch`), which changes nothing but the time.

Our additions for part discovery (results/rig_quality.md has the measurements): re-seeding dead channels
(`reseed_every`: a channel that holds no pixels gets no gradient, so it is restarted as a noisy copy of
the channel whose pixels fit worst, a k-means "split" move; `reseed_redundant` also frees one of two
channels that move alike, `reseed_weakest` the channel whose removal costs least (a "merge" move; with
`reseed_trial` it is kept only if a probe stack's loss some steps later beats its recent trend, as
split-and-merge EM accepts a move only if the fit improves), `reseed_won` judges "dead" on the pixels a
channel wins, `reseed_teach` starts the copy on the far half of its source's region by training its row
of Network A's output layer alone — and with `teach_keypoints` the copy's keypoint, with `reseed_hold`
again and again for some steps on the pair's joint region —,
`reseed_source="gain"` splits the channel whose far half gains most from a transform of its own (`gain_cuts`:
at the best of several cuts), and with
`split_trial` an event's splits are undone unless every copy and its source still hold pixels half an
interval later, as `reseed_trial` undoes merges — with `split_undo="pairs"` only the failed splits'
channels, `restore_channels`; `reseed_source="colour"` splits the channel whose best cut is the most
two-coloured, `colour_cuts`, and `final_splits` does so for dead channels on the rig a run keeps, after which
`final_recuts` moves the boundary of two neighbouring channels to their colour boundary, `recut_candidates`, in up to
`FINAL_ROUNDS` rounds; `final_weak_share` and `final_merge_ratio` re-seed weak channels and one of two sharing a part), a size
curriculum (`small_size`, `small_until`), an entropy term that sharpens the weights (`sharpen`), a
falling learning rate (`lr_final`), the normalized composite of the moved layers (`composite`), rendering
with hard weights late in the run (`hard_from`) or with
Gumbel-softmax samples of them (`sample`), an edge-aware smoothness of the weights (`edge_smooth`),
Network B reading pooled images (`b_read_size`), analysis by synthesis (`refine`, `refine_b`, `distill`:
Network B's transforms corrected per sample through the renderer), keypoints tied to their channels
(`b_pivot`), growing the channels one split at a time (`grow_from`, `grow_until`), and Network A's own
width and learning rate and normalisation (`a_width`, `a_lr`, `a_norm`), a competitive forward-warp term
(`forward_fit`, `forward_size`), and training with more channels than the rig keeps (`extra_channels`:
the cheapest to remove are switched off from `prune_start` to `prune_until`, and the networks are then
cut down to `m`, `keep_channels`), an articulation prior on Network B (`articulate`: neighbouring
channels must turn about a shared joint), and Network A's logits averaged over the bind image's
superpixels (`a_segments`, from `a_segments_from` of the run on and always in use; the `parts` recipe
does so throughout), and the rig a run keeps re-cutting its weights' boundary band by colour in eval mode (`a_band`,
`networks.band_recut`; off in training and in the events after it). Schedules (coarse-to-fine blur, sharpening, the size
curriculum, the learning rate, hard weights, re-seeding stops at `reseed_until`) follow the run's progress: the larger of steps
done / step budget and time used / time budget (superpixel pooling too) — so a run under a time budget is not bit-reproducible on
resume, one under a step budget is.

Several processes: under `torchrun --nproc_per_node=N` the same entry point runs
DistributedDataParallel (gloo on CPU, NCCL on GPU), each rank with its own data shard and seed;
rank 0 writes the files.
"""

import copy
import json
import math
import os
import random
import time
import warnings
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from . import characters, dataset, networks, procedure, skinning, transforms

RECIPES = {
    # the thesis's methodology (§3.4): Adam, lr 2.2e-4, batch 8, L2, random initial transforms,
    # Network B regressing the transforms from the whole stack
    "thesis": dict(lr=2.2e-4, batch_size=8, regularizer="none", init="random", coarse_to_fine=0.0, alpha_warmup=0,
                   b_design="regress", reseed_every=0, composite="sum", b_read_size=0,
                   small_size=0, small_until=0.0, a_segments=0.0, a_segments_from=0.0, reseed_won=False, reseed_source="blame",
                   reseed_teach=0, ema=0.0, reseed_until=0.8, split_trial=0.0, split_trial_from=0.0, split_undo="event",
                   final_splits=0, final_recuts=0, final_weak_share=0.0, final_merge_ratio=0.0, a_band=0),
    # the best we measured (results/rig_quality.md): Network B finds a keypoint and an orientation per
    # joint in every image with one shared network (networks.KeypointNetworkB), Adam at 1e-3, dead
    # channels are re-seeded every 50 steps as splits of the worst-fitting channel, and overlapping
    # moved layers average instead of adding (skinning.render_eq32's normalized composite), and Network B
    # reads larger images pooled to 32² (at 64², 1.6x the steps in the same time); streamed characters
    # larger than 32² train at 32² for the first half of the run (a size curriculum; for the stream only, see FOR_FILES);
    # Network A's logits are averaged over the bind image's superpixels (Felzenszwalb, scale 5), and a channel is dead
    # when it wins (argmax) less than 1 % of the pixels; in the stream, the channel split is the one whose far half gains
    # most from a transform of its own (split_gains), and the copy is taught that half (teach_split; for the stream only);
    # from half the run on, an event's splits are undone unless both halves still live 25 steps later (split_trial), only the failed
    # ones where others live (split_undo="pairs"; round 16 of the results);
    # in the stream the rig kept is the moving average of the weights over the steps after re-seeding ends (ema, decay 0.98),
    # after up to three split events that give dead channels the far side of the channel whose best cut is the most two-coloured
    # (final_splits, colour_cuts; round 18), then up to twelve boundary events that re-cut two neighbouring channels at their colour
    # boundary (final_recuts; round 19), the split events treating a channel that wins less than 3 % as weak, re-seeded where the
    # labels get more of one colour each (final_weak_share; round 20), and with no channel dead or weak, freeing the smaller of two
    # channels that share one part for a channel whose best cut is 1.5 times as two-coloured (final_merge_ratio; round 21);
    # the rig kept gives each pixel on a boundary between two channels to the neighbouring channel nearest in colour (a_band, within
    # 4 pixels; round 22);
    # on one character's file re-seeding ends at half the run (FOR_FILES)
    "parts": dict(lr=1e-3, batch_size=8, regularizer="none", init="random", coarse_to_fine=0.0, alpha_warmup=0,
                  b_design="keypoints", reseed_every=50, composite="normalized", b_read_size=32,
                  small_size=32, small_until=0.5, a_segments=5.0, a_segments_from=0.0, reseed_won=True, reseed_source="gain",
                  reseed_teach=10, ema=0.98, reseed_until=0.8, split_trial=0.5, split_trial_from=0.5, split_undo="pairs",
                  final_splits=3, final_recuts=12, final_weak_share=0.03, final_merge_ratio=1.5, a_band=4),
}


RECIPE_FIELDS = ("lr", "batch_size", "regularizer", "init", "coarse_to_fine", "alpha_warmup", "b_design", "reseed_every", "composite",
                 "b_read_size", "small_size", "small_until", "a_segments", "a_segments_from", "reseed_won", "reseed_source", "reseed_teach",
                 "ema", "reseed_until", "split_trial", "split_trial_from", "split_undo", "final_splits",
                 "final_recuts", "final_weak_share", "final_merge_ratio", "a_band")
assert all(set(r) == set(RECIPE_FIELDS) for r in RECIPES.values())
# what a recipe does differently on a dataset file (one character, many epochs) than on the stream of fresh
# characters (results/rig_quality.md): on one character the size curriculum lowered part mIoU (0.58 -> 0.51
# in the 10-minute benchmark, round 5); splits ranked by gain, with every event at 64², cost 31 % of the steps and
# 0.15 of part mIoU on character 0 (round 10); re-seeding that stops at half the run, not 80 %, raised part mIoU on five
# characters by 0.033 on average, and the average of the weights (ema) lowered it there by 0.011 (round 12)
FOR_FILES = {"parts": dict(small_size=0, small_until=0.0, reseed_source="blame", reseed_teach=0, ema=0.0, reseed_until=0.5,
                           split_trial=0.0, final_splits=0, final_recuts=0, final_weak_share=0.0, final_merge_ratio=0.0)}
assert all(set(r) <= set(RECIPE_FIELDS) and k in RECIPES for k, r in FOR_FILES.items())
# what runs saved before a recipe field existed did instead (their config.json lacks it)
BEFORE_RECIPE_FIELDS = {"composite": "sum", "b_read_size": 0, "small_size": 0, "small_until": 0.0,
                        "a_segments": 0.0, "a_segments_from": 0.0, "reseed_won": False, "reseed_source": "blame", "reseed_teach": 0,
                        "ema": 0.0, "reseed_until": 0.8, "split_trial": 0.0, "split_trial_from": 0.0, "split_undo": "event",
                        "final_splits": 0, "final_recuts": 0, "final_weak_share": 0.0, "final_merge_ratio": 0.0,
                        "a_band": 0}

FINAL_SPLIT_BATCHES = 8  # final_splits judge and teach on this many batches of fresh training characters (64 in the stream)
# (round 23: replayed on two finished benchmark rigs of seed 0 that kept a channel spanning pelvis, chest and upper arms, 8
# batches instead of 4 gave part mIoU 0.906 and 0.900 against 0.707 and 0.882 after five rounds; 16 gave 0.907 and 0.808)
FINAL_SPLIT_TEACH = 100  # teaching steps of a final split's copy (round 20: after 10, a weak channel's copy of a shin + foot channel
# won 0.1 % of the pixels and the event was undone; after 30, the foot; round 23, taught on the whole character, on seven finished
# benchmark rigs after the events: part mIoU 0.900-0.921 with 100 steps, 0.811-0.914 with 30; on the source's pixels alone with
# 30, 0.894-0.927, and 0.755 on an eighth rig, which the whole character's teaching took to 0.897)
FINAL_ROUNDS = 5  # rounds of the events after training (splits, re-cuts, splits), each on fresh batches, while one changes the rig
# and the time budget has room for another as long (x 1.25) (round 21: a second round raised six of seven finished benchmark rigs,
# part mIoU 0.747-0.836 -> 0.839-0.862, and left the seventh as it was; a third raised one of seven by 0.09 and two by 0.01;
# round 23, with 8 batches: a fourth and a fifth took a rig from 0.807 to 0.898 and 0.906, and left three others as they were)
FINAL_SPLIT_SECONDS = 10.0  # a time budget (max_minutes) ends training this much earlier with final_splits on ...
FINAL_RECUT_SECONDS = 20.0  # ... and this much earlier with final_recuts on ...
FINAL_ROUND_SECONDS = 15.0  # ... and this much more for each further round; together at most 15 % of a budget (round 23: with
# Network A alone judging the events and teach_split 6x faster, the events on 8 batches took 15-28 s in all, in two to four rounds,
# on eight finished benchmark rigs, and 19 s in two benchmark runs)
FINAL_EVAL_SECONDS = 10.0  # and a time budget ends training this much earlier for the kept rig's closing evaluation and checkpoint
# (round 23: without it, the per-character benchmark's 10-minute runs of rounds 22 and 23 took 602.3 and 603.2 s)
PLOT_EVERY_S = 30.0  # loss.png is redrawn at an epoch's end at most this often (and at the run's end): a plot cost ~0.5 s, a
# third of an epoch's evaluation (results/rig_quality.md, round 14)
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
    distal: float = 1.0  # streaming: the distal joints' pose range, a multiple of alpha's (characters.CharacterConfig.distal)
    background: str = "none"  # streaming background (masking experiments)
    lr: float | None = None  # Adam learning rate (None: the recipe's)
    batch_size: int | None = None  # samples per step (None: the recipe's)
    a_lr: float = 1.0  # Network A's learning rate, as a multiple of lr
    epochs: int = 500  # epochs (fixed data) or epochs of steps_per_epoch steps (streaming)
    steps_per_epoch: int = 50  # streaming: steps per "epoch"
    test_fraction: float = 0.1  # fixed data: held-out share
    test_samples: int = 32  # streaming: held-out characters
    max_steps: int | None = None  # stop after this many steps (a clean stop with a checkpoint)
    max_minutes: float | None = None  # stop after this wall time
    seed: int = 0  # everything random derives from it
    regularizer: str | None = None  # procedure.REGULARIZERS (None: the recipe's)
    reg_weight: float = 1.0
    init: str | None = None  # Network B's initial transforms: random (thesis) / identity (None: the recipe's)
    transform: str = "rigid"  # Network B output: rigid / affine
    b_design: str | None = None  # Network B: "regress" (thesis) or "keypoints" (networks.KeypointNetworkB) (None: the recipe's)
    b_read_size: int | None = None  # the keypoint design of Network B reads larger images average-pooled to this side (0 = as they are;
    # the regressing design ignores it) (None: the recipe's)
    fraction: float = 0.75  # Network A weights-texture size
    a_width: int = 16  # Network A's first-layer channels (networks.NetworkAConfig.width)
    a_norm: bool = False  # GroupNorm after each of Network A's convolutions (networks.NetworkAConfig.norm)
    a_segments: float | None = None  # > 0: Network A's logits averaged over the bind image's superpixels of this scale ...
    a_segments_from: float | None = None  # ... (networks.bind_segments) in training from this fraction of the run on (1 = only in use)
    a_band: int | None = None  # > 0: the rig a run keeps re-cuts its weights' boundary band by colour within this radius in eval mode
    # (networks.band_recut; off in training and in the events after it; 0 = off; None: the recipe's)
    activation: str = "softmax"  # Network A: softmax / sigmoid (thesis text)
    mask: bool = False  # Network A mask head (§3.3.2)
    lock_b_epochs: int = 0  # staggered training: Network B frozen for the first h epochs
    lock_mask_epochs: int = 0  # staggered training: the mask head frozen for the first k epochs
    coarse_to_fine: float | None = None  # blur sigma (pixels) of the loss at the start, annealed to 0 by 70 % of the run (0 = off)
    usage: float = 0.0  # weight of the channel-usage floor (procedure.training_loss) ...
    usage_floor: float = 0.0  # ... the share of a character's weight mass below which it acts (0 = 1/(2m)) ...
    usage_from: float = 0.0  # ... from this fraction of the run on
    alpha_warmup: int | None = None  # streaming: steps over which the pose range grows from 0 to alpha (0 = off)
    sharpen: float = 0.0  # weight of the weights' entropy (procedure.training_loss), ramped in from 20 % to 60 % of the run
    reseed_every: int | None = None  # steps between re-seeding dead channels as splits of the worst-fitting one (0 = off)
    reseed_share: float = 0.01  # a channel holding less than this share of the characters' weight mass is dead
    reseed_won: bool | None = None  # judge that share on the pixels each channel wins (argmax) rather than on weight mass
    reseed_until: float | None = None  # re-seeding stops at this fraction of the run (None: the recipe's)
    reseed_teach: int | None = None  # steps on the copy's output row of Network A that start it on the far half of its source's
    # region (0 = off) ...
    teach_keypoints: bool = False  # ... and as many on the copy's heatmap row of the keypoint Network B, its keypoint to that half
    reseed_hold: int = 0  # for this many steps after a taught split, the pair's region (the pixels either wins) is cut and taught
    reseed_hold_every: int = 10  # ... again every this many steps, so that the split holds while Network B learns the copy's motion
    grow_from: int = 0  # growing: start with this many channels, switch the others on as splits of the worst-fitting one ... (0 = off)
    grow_until: float = 0.5  # ... at re-seeding events, all of them in use by this fraction of the run
    reseed_weakest: float = 0.0  # with no dead channel, also re-seed the one whose removal costs < this share of the loss (0 = off)
    reseed_redundant: float = 0.0  # also re-seed one of two channels that move alike within this many pixels (at 64²; 0 = off)
    extra_channels: int = 0  # train with m + this many channels, then switch off the ones whose removal costs least, one by one ...
    prune_start: float = 0.3  # ... from this fraction of the run (at re-seeding events) ...
    prune_until: float = 0.5  # ... until m are left by this fraction; the rig is then cut down to its m channels (0 extra = off)
    reseed_source: str | None = None  # re-seeded channels copy the one with the largest blamed error ("blame"), share ("mass"),
    # split gain ("gain": split_gains, how much the loss falls when its far half moves on its own) or colour contrast ("colour":
    # colour_cuts, how unlike in colour the two sides of its best cut are, the copy taught the far side of that cut)
    final_splits: int | None = None  # after training, up to this many split events on the rig kept (final_splits: a dead channel
    # re-seeded as the far side of the channel whose best cut is the most unlike in colour; 0 = off; None: the recipe's)
    final_recuts: int | None = None  # then up to this many boundary events (final_recuts: two neighbouring channels re-cut at their
    # colour boundary; 0 = off; None: the recipe's)
    final_weak_share: float | None = None  # the split events also re-seed a channel winning less than this share, where the labels get
    # more of one colour each (final_splits' dead_share; 0 = only dead channels, below reseed_share; None: the recipe's)
    final_merge_ratio: float | None = None  # with no channel dead or weak, a split event first frees one of the two neighbouring channels
    # whose union is the most of one colour, where the most two-coloured channel's best cut is this many times as unlike in colour
    # (final_splits' merge_ratio; 0 = off; None: the recipe's)
    gain_steps: int = 5  # split gains: refinement steps of the transforms, one and two per channel (procedure.refine_transforms) ...
    gain_samples: int = 4  # ... on this many samples of the step's batch ...
    gain_size: int = 0  # ... pooled to this side (0 = as they are) ...
    gain_cuts: tuple = ()  # ... and, besides the cut at the region's centroid, cuts whose far side holds these fractions of it: the
    # split made is the channel's best cut (split_targets)
    reseed_trial: int = 0  # a merge move (reseed_weakest / reseed_redundant) is a trial judged after this many steps on a fixed probe
    # stack: it is kept only if the probe's loss fell below what its trend over the last as many steps predicts, else the networks
    # and the optimiser go back to before it (0 = always kept)
    split_trial: float | None = None  # a re-seeding event's splits are a trial judged this fraction of reseed_every later, on that
    # step's batch: kept only if every copy and its source still hold reseed_share of the pixels, else the networks and the optimiser
    # go back to before the event and the failed sources are not split again until a split is kept (0 = always kept; None: the
    # recipe's, or 0 where merge trials, extra channels or growing are on) ...
    split_trial_from: float | None = None  # ... from this fraction of the run on (None: the recipe's); what a failed trial undoes:
    split_undo: str | None = None  # "event" (the whole event) or "pairs" (only the failed splits' channels, restore_channels, while
    # another split of the event lives; None: the recipe's)
    composite: str | None = None  # moved layers combine by "sum" (Eq. 3.2) or "normalized" (skinning.render_eq32) (None: the recipe's)
    edge_smooth: float = 0.0  # weight of the edge-aware smoothness of the weights (procedure.edge_aware_smoothness; 0 = off)
    edge_sigma: float = 0.1  # its colour scale
    b_equivariance: float = 0.0  # weight of the keypoints' equivariance under random rigid motions (procedure.keypoint_equivariance)
    refine: int = 0  # steps of per-sample transform refinement through the renderer before each loss (procedure.refine_transforms; 0 = off)
    refine_lr: float = 0.02  # its Adam step (radians, half-images)
    distill: float = 0.0  # weight pulling Network B's transforms to the refined ones (procedure.training_loss)
    forward_fit: float = 0.0  # weight of the competitive forward-warp term (procedure.forward_warp_error; 0 = off)
    forward_size: int = 32  # ... computed on images average-pooled to this side (0 = as they are)
    articulate: float = 0.0  # weight of the articulation prior on Network B (procedure.articulation_error; 0 = off)
    b_pivot: float = 0.0  # weight of the tie of each keypoint to its channel's centre (procedure.keypoint_pivot_tie; 0 = off)
    refine_b: str = "refined"  # what trains Network B under refinement: "refined" or "own" transforms (procedure.training_loss)
    hard_from: float = 1.0  # from this fraction of the run on, render with hard (argmax) weights, straight-through (1 = never)
    sample: float = 0.0  # render a Gumbel-softmax sample of the weights at this temperature (procedure.procedure_a; 0 = off)
    lr_final: float = 1.0  # the learning rate falls linearly to lr * lr_final ... (1 = constant)
    lr_fall_from: float = 0.7  # ... from this fraction of the run to its end
    small_size: int | None = None  # size curriculum: images larger than this side (pixels) train at it first ... (0 = off)
    small_until: float | None = None  # ... until this fraction of the run (by steps or time); the test set stays full size
    ema: float | None = None  # the rig evaluated and saved is an exponential moving average of the parameters, this decay per
    # step, kept from the end of re-seeding (reseed_until) on (0 = off; None: the recipe's)
    prefetch: bool = True  # make the next batch on a thread while a step trains (the same batches; False: on the main thread)
    checkpoint_every: int = 25  # steps between checkpoints (and at every epoch end)
    snapshot: bool = True  # per-epoch snapshot images
    device: str | None = None  # None: CUDA when present
    threads: int | None = None  # None: the config module's policy
    extra: dict = field(default_factory=dict)  # free-form notes (e.g. the command line)

    def resolved(self) -> "TrainConfig":
        """A copy with the recipe's settings filled in: every field a recipe sets (`RECIPE_FIELDS`) that
        is None here takes the recipe's value; a value given explicitly (0 included) is kept. With a
        dataset file, the recipe's values for files (`FOR_FILES`) take precedence over its stream values."""
        if self.recipe not in RECIPES:
            raise ValueError(f"unknown recipe {self.recipe!r}; choose from {sorted(RECIPES)}")
        cfg = TrainConfig(**asdict(self))
        values = {**RECIPES[self.recipe], **(FOR_FILES.get(self.recipe, {}) if cfg.data else {})}
        if cfg.split_trial is None and (cfg.reseed_trial or cfg.extra_channels or cfg.grow_from):
            cfg.split_trial = 0.0  # the recipe's split trials do not combine with these (validate)
        for k in RECIPE_FIELDS:
            if getattr(cfg, k) is None:
                setattr(cfg, k, values[k])
        cfg.validate()
        return cfg

    def validate(self):
        unset = [k for k in RECIPE_FIELDS if getattr(self, k) is None]
        if unset:
            raise ValueError(f"{unset} are unset: call resolved() to fill them from the recipe")
        if self.m < 1:
            raise ValueError(f"m must be >= 1, got {self.m}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if self.epochs < 1 or self.steps_per_epoch < 1:
            raise ValueError("epochs and steps_per_epoch must be >= 1")
        if self.regularizer not in procedure.REGULARIZERS:
            raise ValueError(f"regularizer must be one of {procedure.REGULARIZERS}, got {self.regularizer!r}")
        if not 0 < self.lr_final <= 1 or not 0 <= self.lr_fall_from < 1:
            raise ValueError(f"lr_final must be in (0, 1] and lr_fall_from in [0, 1), got {self.lr_final}, {self.lr_fall_from}")
        if self.small_size and (self.small_size < 16 or not 0 < self.small_until <= 1):
            raise ValueError(f"small_size must be >= 16 and small_until in (0, 1], got {self.small_size}, {self.small_until}")
        if self.sharpen < 0 or self.reseed_every < 0 or not 0 <= self.reseed_share < 1:
            raise ValueError(f"sharpen and reseed_every must be >= 0 and reseed_share in [0, 1), got {self.sharpen}, "
                             f"{self.reseed_every}, {self.reseed_share}")
        if self.b_read_size and self.b_read_size < 16:
            raise ValueError(f"b_read_size must be 0 or >= 16, got {self.b_read_size}")
        if self.forward_fit < 0:
            raise ValueError(f"forward_fit must be >= 0, got {self.forward_fit}")
        if self.a_band < 0:
            raise ValueError(f"a_band (the radius of the weights' boundary band re-cut) must be >= 0, got {self.a_band}")
        if self.a_segments < 0 or not 0 <= self.a_segments_from <= 1:
            raise ValueError(f"a_segments must be >= 0 and a_segments_from in [0, 1], got {self.a_segments}, {self.a_segments_from}")
        if self.articulate < 0 or not math.isfinite(self.articulate):
            raise ValueError(f"articulate must be a number >= 0, got {self.articulate}")
        if self.usage < 0 or not 0 <= self.usage_floor < 1 or not 0 <= self.usage_from <= 1:
            raise ValueError(f"usage must be >= 0, usage_floor in [0, 1) and usage_from in [0, 1], got {self.usage}, {self.usage_floor}, "
                             f"{self.usage_from}")
        if self.b_pivot < 0:
            raise ValueError(f"b_pivot must be >= 0, got {self.b_pivot}")
        if self.b_pivot and self.b_design != "keypoints":
            raise ValueError("b_pivot needs the keypoint design of Network B (b_design='keypoints')")
        if self.b_equivariance and self.b_design != "keypoints":
            raise ValueError("b_equivariance needs the keypoint design of Network B (b_design='keypoints')")
        if self.reseed_source not in ("blame", "mass", "gain", "colour"):
            raise ValueError(f"reseed_source must be 'blame', 'mass', 'gain' or 'colour', got {self.reseed_source!r}")
        if not all(0 < f < 1 for f in self.gain_cuts):
            raise ValueError(f"gain_cuts must be fractions in (0, 1), got {self.gain_cuts}")
        if self.gain_steps < 1 or self.gain_samples < 1 or self.gain_size < 0:
            raise ValueError(f"gain_steps and gain_samples must be >= 1 and gain_size >= 0, got {self.gain_steps}, {self.gain_samples}, "
                             f"{self.gain_size}")
        if self.reseed_trial < 0:
            raise ValueError(f"reseed_trial must be >= 0, got {self.reseed_trial}")
        if self.split_undo not in ("event", "pairs"):
            raise ValueError(f"split_undo must be 'event' or 'pairs', got {self.split_undo!r}")
        if not 0 <= self.split_trial_from <= 1:
            raise ValueError(f"split_trial_from must be in [0, 1], got {self.split_trial_from}")
        if not 0 <= self.split_trial < 1 or (self.split_trial and (self.reseed_trial or self.extra_channels or self.grow_from)):
            raise ValueError(f"split_trial must be in [0, 1), and 0 with merge trials (reseed_trial), extra channels or growing (they "
                             f"change channels a split's trial would undo), got split_trial {self.split_trial}, reseed_trial "
                             f"{self.reseed_trial}, extra_channels {self.extra_channels}, grow_from {self.grow_from}")
        if self.extra_channels < 0 or (self.extra_channels and (not 0 <= self.prune_start < self.prune_until <= self.reseed_until
                                                                or not self.reseed_every or self.grow_from)):
            raise ValueError(f"extra_channels must be >= 0; pruning them needs 0 <= prune_start < prune_until <= reseed_until, "
                             f"re-seeding on (reseed_every > 0) and no growing (grow_from 0), got {self.extra_channels}, "
                             f"{self.prune_start}, {self.prune_until}, {self.reseed_until}, {self.reseed_every}, {self.grow_from}")
        if self.final_splits < 0 or self.final_recuts < 0:
            raise ValueError(f"final_splits and final_recuts (events after training) must be >= 0, got {self.final_splits}, "
                             f"{self.final_recuts}")
        if not 0 <= self.final_weak_share < 0.5:
            raise ValueError(f"final_weak_share (a share of the pixels) must be in [0, 0.5), got {self.final_weak_share}")
        if self.final_merge_ratio < 0:
            raise ValueError(f"final_merge_ratio (a ratio of two colour contrasts) must be >= 0 (0 = off), got {self.final_merge_ratio}")
        if not 0 <= self.ema < 1:
            raise ValueError(f"ema (a decay per step) must be in [0, 1), got {self.ema}")
        if self.reseed_hold < 0 or self.reseed_hold_every < 1 or (self.reseed_hold and not self.reseed_teach):
            raise ValueError(f"reseed_hold must be >= 0, reseed_hold_every >= 1, and holding a split needs reseed_teach > 0, got "
                             f"{self.reseed_hold}, {self.reseed_hold_every}, {self.reseed_teach}")
        if self.edge_smooth < 0 or self.edge_sigma <= 0 or self.reseed_weakest < 0 or self.reseed_teach < 0:
            raise ValueError(f"edge_smooth, reseed_weakest and reseed_teach must be >= 0 and edge_sigma > 0, got {self.edge_smooth}, "
                             f"{self.reseed_weakest}, {self.reseed_teach}, {self.edge_sigma}")
        if self.grow_from and (not 1 <= self.grow_from <= self.m or not 0 < self.grow_until < self.reseed_until or not self.reseed_every):
            raise ValueError(f"grow_from must be in [1, m] with 0 < grow_until < reseed_until and re-seeding on (reseed_every > 0), got "
                             f"{self.grow_from}, {self.grow_until}, {self.reseed_until}, {self.reseed_every}")
        if self.refine < 0 or self.refine_lr <= 0 or self.distill < 0:
            raise ValueError(f"refine and distill must be >= 0 and refine_lr > 0, got {self.refine}, {self.refine_lr}, {self.distill}")
        if self.refine_b not in ("refined", "own"):
            raise ValueError(f"refine_b must be 'refined' or 'own', got {self.refine_b!r}")
        if self.refine and self.mask:
            raise ValueError("refine does not support Network A's mask head (mask=True)")
        if self.sample < 0:
            raise ValueError(f"sample (a temperature) must be >= 0, got {self.sample}")
        if not 0 < self.hard_from <= 1 or not 0 < self.reseed_until <= 1:
            raise ValueError(f"hard_from and reseed_until must be in (0, 1], got {self.hard_from}, {self.reseed_until}")
        if self.composite not in skinning.COMPOSITES:
            raise ValueError(f"composite must be one of {skinning.COMPOSITES}, got {self.composite!r}")
        if self.a_lr <= 0 or not math.isfinite(self.a_lr):
            raise ValueError(f"a_lr must be a positive number, got {self.a_lr}")
        if self.lr <= 0 or not math.isfinite(self.lr):
            raise ValueError(f"lr must be a positive number, got {self.lr}")
        return self


class TrainingError(RuntimeError):
    """A run that cannot go on (non-finite loss, bad checkpoint): the message says why and where."""


# --------------------------------------------------------------------------------------------------
# the model: both networks in one module, so DistributedDataParallel sees one forward


class Rig(nn.Module):
    """Network A + Network B; `forward(stack)` is one training iteration's loss (Fig. 3-13)."""

    def __init__(self, cfg: TrainConfig, in_channels: int = 4, channels: int | None = None):
        """`channels`: how many weight channels the networks have (default `cfg.m`; a run with extra channels starts
        with `cfg.m + cfg.extra_channels` and is cut down to `cfg.m`, `keep_channels`)."""
        super().__init__()
        m = channels or cfg.m
        self.net_a = networks.NetworkA(m=m, in_channels=in_channels, fraction=cfg.fraction, width=cfg.a_width,
                                       norm=cfg.a_norm, activation=cfg.activation, mask=cfg.mask,
                                       segments=cfg.a_segments, band=cfg.a_band)
        self.net_b = networks.make_network_b(m=m, n=cfg.n, in_channels=in_channels, transform=cfg.transform,
                                             init=cfg.init, design=cfg.b_design, seed=cfg.seed, read_size=cfg.b_read_size)
        self.composite = cfg.composite
        if self.composite == "normalized" and in_channels != 4 and not cfg.mask:
            warnings.warn("opaque (3-channel) images carry no coverage to normalise by: using Eq. 3.2's sum", stacklevel=2)
            self.composite = "sum"

    def procedure(self, stack, hints=None) -> "procedure.ProcedureOutput":
        """Procedure A with this rig's networks and compositing."""
        return procedure.procedure_a(self.net_a, self.net_b, stack, hints, composite=self.composite)

    def forward(self, stack, **options):
        """`procedure.training_loss` of this rig's networks, with its compositing; `options` are that
        function's keyword arguments (`regularizer`, `blur`, `refine`, ...)."""
        return procedure.training_loss(self.net_a, self.net_b, stack, composite=self.composite, **options)


# --------------------------------------------------------------------------------------------------
# re-seeding dead channels (our addition): a channel that holds no pixels gets no gradient and stays
# dead; we restart it as a copy of the channel whose pixels fit worst (a k-means "split" move), with a
# little noise so that the two copies can tell their pixels apart


def channel_shares(weights: torch.Tensor, fg: torch.Tensor, won: bool = False) -> torch.Tensor:
    """Each channel's share of the characters' weight mass `(m,)`, the mean over the batch of weights `(B, m, S, S)` inside the
    characters' coverage `fg (B, 1, S, S)`; with `won`, its share of the pixels where it is the largest channel."""
    held = procedure.hard_weights(weights) if won else weights  # (B, m, S, S)
    mass = (held * fg).sum((2, 3))  # (B, m)
    return (mass / mass.sum(1, keepdim=True).clamp_min(1e-9)).mean(0)


def channel_fit(out: "procedure.ProcedureOutput", stack: torch.Tensor, won: bool = False) -> tuple:
    """Per channel: its share of the characters' weight mass `(m,)` — with `won`, its share of the
    character's pixels where it is the largest channel (a channel can hold a thin spread of mass
    and win no pixel) — and the squared reconstruction error its moved layer is responsible for
    `(m,)` (the error map weighted by the channel's weights warped into each target by its T⁻¹)."""
    w, tinv = out.weights, out.tinv  # (B, m, S, S), (B, n, m, 2, 3)
    B, m, H, W = w.shape
    n = tinv.shape[1]
    fg = procedure.bind_foreground(stack)  # (B, 1, S, S)
    share = channel_shares(w, fg, won)
    err = (out.output - stack[:, 1:]).square().sum(2)  # (B, n, S, S)
    theta = transforms.to_normalized(tinv, H, W).reshape(B * n * m, 2, 3).to(w.dtype)
    grid = skinning.sampling_grid(theta, H, W)  # (B*n*m, H, W, 2)
    layer = (w * fg)[:, None].expand(B, n, m, H, W).reshape(B * n * m, 1, H, W)
    moved = F.grid_sample(layer, grid, align_corners=False).view(B, n, m, H, W)  # w_j(T_j⁻¹ v)
    return share, (moved * err[:, :, None]).sum((0, 1, 3, 4))


def redundant_channels(out: "procedure.ProcedureOutput", stack: torch.Tensor, tol: float) -> list:
    """Channels that move like another one: for a pair (j, k), both transforms applied to both
    channels' weighted centroids land within `tol` pixels of each other on average over the batch's
    targets, so one of the two holds nothing the other could not. Returns the smaller channel of
    each such pair (greedy, closest pairs first), each channel at most once."""
    w, tinv = out.weights, out.tinv  # (B, m, S, S), (B, n, m, 2, 3)
    B, m, H, W = w.shape
    fg = procedure.bind_foreground(stack)
    wm = w * fg
    mass = wm.sum((2, 3))  # (B, m)
    c = procedure.channel_centres(wm)  # (B, m, 2) centroids
    ch = torch.cat([c, torch.ones_like(c[..., :1])], -1)  # (B, m, 3)
    P = torch.einsum("btjrc,bkc->btjkr", tinv.to(w.dtype), ch)  # (B, n, m, m, 2): transform j at centroid k
    own = torch.diagonal(P, dim1=2, dim2=3).permute(0, 1, 3, 2)  # (B, n, m, 2): transform k at centroid k
    d = (P - own[:, :, None]).norm(dim=-1)  # (B, n, j, k): |T_j c_k - T_k c_k|
    d = torch.maximum(d, d.transpose(2, 3))
    wt = (mass[:, :, None] * mass[:, None, :]).sqrt()  # (B, j, k): samples where both channels hold pixels count
    dist = (d.mean(1) * wt).sum(0) / wt.sum(0).clamp_min(1e-9)  # (m, m)
    share = mass.sum(0) / mass.sum().clamp_min(1e-9)
    pairs = [(float(dist[j, k]), j, k) for j in range(m) for k in range(j + 1, m) if dist[j, k] < tol]
    free, used = [], set()
    for _, j, k in sorted(pairs):
        if j in used or k in used:
            continue
        used |= {j, k}
        free.append(j if share[j] < share[k] else k)
    return free


def removal_costs(out: "procedure.ProcedureOutput", stack: torch.Tensor, composite: str = "sum") -> torch.Tensor:
    """Per channel `(m,)`: how much the batch's reconstruction loss rises when that channel is taken
    away and, at every pixel, its weight goes to the largest of the other channels there (the
    transforms stay) — the "merge" cost of split-and-merge EM (Ueda et al. 2000). A channel whose removal
    costs almost nothing holds nothing another channel could not."""
    w, tinv = out.weights.detach(), out.tinv.detach()  # (B, m, S, S), (B, n, m, 2, 3)
    bind, targets = stack[:, 0], stack[:, 1:]
    base = procedure.l2(out.output.detach(), targets)
    costs = []
    for j in range(w.shape[1]):  # m renders of the batch: a short loop over joints
        rest = w.clone()
        rest[:, j] = 0
        rest.scatter_add_(1, rest.argmax(1, keepdim=True), w[:, j:j + 1])  # each pixel's share goes to its next channel
        costs.append(procedure.l2(skinning.render_eq32(bind, rest, tinv, check=False, composite=composite), targets) - base)
    return torch.stack(costs)


def _copy_rows(param: torch.Tensor, opt, dst: list, src: list, noise: float, generator) -> None:
    """param[dst] = param[src] (+ noise · std of the row), the optimiser's moments likewise."""
    with torch.no_grad():
        rows = param[src].clone()
        if noise > 0 and rows.ndim > 1:
            std = rows.flatten(1).std(1).clamp_min(1e-6).view(-1, *[1] * (rows.ndim - 1))
            rows = rows + noise * std * torch.randn(rows.shape, generator=generator).to(rows)
        param[dst] = rows
        state = opt.state.get(param, {}) if opt is not None else {}
        for key in ("exp_avg", "exp_avg_sq"):
            if key in state:
                state[key][dst] = state[key][src].clone()


def _joint_rows(net_b, joints: list) -> tuple:
    """Network B's output layer and the rows of it that belong to `joints`: the keypoint design's heatmap, cos and
    sin rows (`r · m + j`), or the regressing design's n · k numbers per joint (`(t · m + j) · k + p`)."""
    m = net_b.config.m
    if isinstance(net_b, networks.KeypointNetworkB):
        return net_b.out, [r * m + j for r in range(3) for j in joints]
    return net_b.fc[-1], [(t * m + j) * net_b.k + p for t in range(net_b.config.n) for j in joints for p in range(net_b.k)]


def _keep_rows(module: nn.Module, name: str, rows: list, opt) -> None:
    """module.<name> = its rows `rows` (a new Parameter), and the optimiser's state and groups likewise."""
    old = getattr(module, name)
    new = nn.Parameter(old.detach()[rows].clone())
    setattr(module, name, new)
    if opt is None:
        return
    for group in opt.param_groups:
        group["params"] = [new if p is old else p for p in group["params"]]
    if old in opt.state:
        opt.state[new] = {k: (v[rows].clone() if torch.is_tensor(v) and v.ndim and v.shape[0] == old.shape[0] else v)
                          for k, v in opt.state.pop(old).items()}


def keep_channels(rig: "Rig", opt, keep: list) -> None:
    """Cut the rig down to the weight channels `keep` (in that order): Network A's output rows and its `active`
    flags, Network B's per-joint outputs (and the keypoints' prior centres), the optimiser's moments of both."""
    a, b = rig.net_a, rig.net_b
    keep = [int(j) for j in keep]
    _keep_rows(a.weights_out, "weight", keep, opt)
    _keep_rows(a.weights_out, "bias", keep, opt)
    a.active = a.active[keep].clone()
    a.config.m = len(keep)
    last, rows = _joint_rows(b, keep)
    _keep_rows(last, "weight", rows, opt)
    _keep_rows(last, "bias", rows, opt)
    if isinstance(b, networks.KeypointNetworkB):
        b.prior_centres = b.prior_centres[keep].clone()
    b.config.m = len(keep)


def restore_channels(rig: "Rig", opt, state: tuple, channels: list) -> None:
    """Put the rows of `channels` in Network A's output layer and Network B's per-joint outputs (and the
    keypoints' prior centres), and their Adam moments, back to `state`, a copy of `(rig.state_dict(),
    opt.state_dict())`; every other parameter keeps its value. A split whose trial failed is undone
    this way while the other splits of its event live on (`split_undo="pairs"`)."""
    model, optim = state
    names = {id(p): n for n, p in rig.named_parameters()}
    index = {id(p): i for i, p in enumerate(p for group in opt.param_groups for p in group["params"])}  # as state_dict numbers them
    channels = [int(j) for j in channels]
    a = rig.net_a.weights_out
    last, rows = _joint_rows(rig.net_b, channels)
    with torch.no_grad():
        for param, r in ((a.weight, channels), (a.bias, channels), (last.weight, rows), (last.bias, rows)):
            param[r] = model[names[id(param)]][r].to(param)
            now, then = opt.state.get(param, {}), optim["state"].get(index[id(param)], {})
            for key in ("exp_avg", "exp_avg_sq"):
                if key in now and key in then:
                    now[key][r] = then[key][r].to(now[key])
        if isinstance(rig.net_b, networks.KeypointNetworkB):
            rig.net_b.prior_centres[channels] = model["net_b.prior_centres"][channels].to(rig.net_b.prior_centres)


def reseed_dead_channels(rig: "Rig", opt, share: torch.Tensor, blame: torch.Tensor, min_share: float = 0.01,
                         max_new: int = 2, noise: float = 0.05, seed: int = 0, redundant: list = (), join: list = (),
                         waiting: list = (), source: str = "blame", avoid: list = ()) -> list:
    """Restart up to `max_new` dead channels (share < `min_share`, then the `redundant` ones) as noisy
    copies of the channels with the largest `blame` (the blamed error of `channel_fit`, or any score:
    with `source="gain"` the caller passes `split_gains`, or a function returning one, called only when
    a channel is to be re-seeded), in Network A's output
    layer and Network B's per-joint outputs. Growing: the `join` channels come first (beyond
    `max_new`), the `waiting` ones are neither restarted nor copied. `source="mass"` copies the
    channels with the largest share instead of the largest blame; `avoid` are not copied while another
    live channel can be.
    Returns the `(dead, source)` pairs."""
    skip = {int(j) for j in (*join, *waiting)}
    dead = [int(j) for j in torch.argsort(share) if share[j] < min_share and int(j) not in skip]
    dead = [int(j) for j in join] + (dead + [int(j) for j in redundant if int(j) not in dead and int(j) not in skip])[:max_new]
    if not dead:
        return []
    if callable(blame):  # a score that costs something (split_gains): computed only now that a split is due
        blame = blame()
    order = torch.argsort(share if source == "mass" else blame, descending=True)
    alive = [int(j) for j in order if share[j] >= min_share and int(j) not in dead and int(j) not in skip]
    alive = [j for j in alive if j not in avoid] or alive  # (every live channel avoided: none is, or nothing would be split again)
    pairs = list(zip(dead, alive))
    if not pairs:
        return []
    g = torch.Generator().manual_seed(seed)
    dst, src = [d for d, _ in pairs], [k for _, k in pairs]
    a = rig.net_a.weights_out
    _copy_rows(a.weight, opt, dst, src, noise, g)
    _copy_rows(a.bias, opt, dst, src, 0.0, g)
    b = rig.net_b
    last, rows_d = _joint_rows(b, dst)
    _, rows_s = _joint_rows(b, src)
    _copy_rows(last.weight, opt, rows_d, rows_s, noise, g)
    _copy_rows(last.bias, opt, rows_d, rows_s, 0.0, g)
    if isinstance(b, networks.KeypointNetworkB):
        with torch.no_grad():
            b.prior_centres[dst] = b.prior_centres[src] + noise * torch.randn(len(dst), 2, generator=g)
    return pairs


def _principal_axis(weights: torch.Tensor, fg: torch.Tensor, j: int, lab: torch.Tensor | None = None) -> tuple:
    """Channel `j`'s argmax region inside the character `(B, S, S)` and each pixel's distance past the region's
    centroid along its principal axis, the axis pointing away from the character's centre `(B, S, S)`."""
    B, m, H, W = weights.shape
    lab = procedure.labels(weights) if lab is None else lab  # (B, S, S)
    inside = fg[:, 0] > 0.5
    xy = transforms.pixel_grid(H, W, weights.dtype, weights.device)  # (S, S, 2)
    body = (inside[..., None] * xy).sum((1, 2)) / inside.sum((1, 2)).clamp_min(1)[:, None]  # (B, 2) the character's centre
    sel = (lab == j) & inside  # (B, S, S)
    cnt = sel.sum((1, 2)).clamp_min(1)[:, None]  # (B, 1)
    c = (sel[..., None] * xy).sum((1, 2)) / cnt  # (B, 2) the region's centroid
    d = (xy[None] - c[:, None, None]) * sel[..., None]  # (B, S, S, 2)
    cov = torch.einsum("bhwi,bhwj->bij", d, d) / cnt[..., None] + 1e-3 * torch.eye(2, dtype=d.dtype, device=d.device)
    axis = torch.linalg.eigh(cov)[1][..., -1]  # (B, 2) the principal direction
    axis = axis * torch.where(((c - body) * axis).sum(-1, keepdim=True) < 0, -1.0, 1.0)  # pointing away from the centre
    return sel, ((xy[None] - c[:, None, None]) * axis[:, None, None]).sum(-1)


def split_targets(weights: torch.Tensor, fg: torch.Tensor, pairs: list, union: bool = False, cuts: dict | None = None) -> tuple:
    """Where each re-seeded pair `(new, source)` should start: the source's pixels (its argmax region,
    inside the character) cut across their principal axis at their centroid, the half farther from
    the character's centre going to the new channel — a limb's region splits at its middle, between
    its proximal and distal parts (principal-direction divisive partitioning, Boley 1998). With
    `cuts[new]` = f the cut is where the far side holds the fraction f of the region's pixels instead
    (a hand is less than half of a forearm + hand). With `union` the region is the pixels either
    channel of the pair wins (a split held in place).
    weights `(B, m, S, S)`, fg `(B, 1, S, S)` -> target labels `(B, S, S)` and the mask of the pixels
    they constrain `(B, S, S)`."""
    lab = procedure.labels(weights)  # (B, S, S)
    if union:
        for new, src in pairs:
            lab = torch.where(lab == new, src, lab)
    inside = fg[:, 0] > 0.5
    target, mask = lab.clone(), torch.zeros_like(inside)
    for new, src in pairs:  # a short loop over the (at most a few) re-seeded channels
        sel, along = _principal_axis(weights, fg, src, lab)  # (B, S, S) the region, (B, S, S) distance past its centroid
        f = (cuts or {}).get(new)
        if f is None:
            far = along > 0
        else:  # the far fraction f (a number, or one per sample) of the region's pixels: past the k-th largest distance
            k = (torch.as_tensor(f, dtype=weights.dtype, device=weights.device) * sel.sum((1, 2))).round().long().clamp_min(1)  # (B,)
            ranked = along.masked_fill(~sel, -math.inf).flatten(1).sort(1, descending=True)[0]  # (B, S·S)
            far = along >= ranked.gather(1, (k - 1)[:, None])[:, :, None]
        target[sel & far] = new
        mask |= sel
    return target, mask


def colour_cuts(bind: torch.Tensor, weights: torch.Tensor, fractions: tuple = tuple(i / 20 for i in range(2, 19)),
                channels=None) -> tuple:
    """Per channel, how unlike in colour the two sides of its best straight cut are, and where that cut is:
    the channel's argmax region (inside the character) is cut across its principal axis as `split_targets`
    cuts it, at each far fraction of `fractions`, and the cut kept is the one with the largest between-side
    variance of the bind image's colours, n₁n₂/n² · |μ₁ − μ₂|² (Otsu 1979). A channel that holds two parts
    of different colours (a shin and its foot) scores high, with its cut at their boundary; one part, or
    one of two channels sharing a part, scores low. A bottom-up grouping cue, like the superpixels: it
    needs parts to differ in colour (true of Dataset A's parts and of most cartoon characters).
    bind `(B, 4, S, S)` premultiplied, weights `(B, m, S, S)` -> the mean contrast over the batch `(m,)`
    and each sample's best far fraction `(B, m)` (for `split_targets`' `cuts`); only the `channels` given are scored (None: all,
    the others 0)."""
    B, m, H, W = weights.shape
    fg = procedure.bind_foreground(bind[:, None])  # (B, 1, S, S)
    colour = procedure.straight_colours(bind).flatten(2).transpose(1, 2)  # (B, S·S, 3)
    f = torch.tensor(fractions, dtype=weights.dtype, device=weights.device)  # (F,)
    contrast = torch.zeros(B, m, dtype=weights.dtype, device=weights.device)
    best = torch.full((B, m), 0.5, dtype=weights.dtype, device=weights.device)
    lab = procedure.labels(weights)  # (B, S, S)
    for j in range(m) if channels is None else channels:  # a short loop over the channels; each sorts its pixels along its axis at once
        sel, along = _principal_axis(weights, fg, j, lab)  # (B, S, S) the region, (B, S, S) distance past its centroid
        k = sel.flatten(1).sum(1)  # (B,) the region's pixels
        order = along.masked_fill(~sel, -math.inf).flatten(1).argsort(1, descending=True)  # (B, S·S) the far end first
        cs = torch.gather(colour * sel.flatten(1)[..., None], 1, order[..., None].expand(-1, -1, 3)).cumsum(1)  # (B, S·S, 3)
        n1 = (f[None] * k[:, None]).round().clamp(min=1).minimum((k - 1).clamp_min(1)[:, None].to(f.dtype)).long()  # (B, F)
        far = torch.gather(cs, 1, (n1 - 1)[..., None].expand(-1, -1, 3))  # (B, F, 3) the colour sums of the far sides
        total = cs[:, -1:]  # (B, 1, 3)
        n1f, kf = n1.to(f.dtype), k.to(f.dtype)[:, None]
        gap = far / n1f[..., None] - (total - far) / (kf - n1f).clamp_min(1)[..., None]  # (B, F, 3) μ₁ − μ₂
        score = n1f * (kf - n1f) / kf.square().clamp_min(1) * gap.square().sum(-1)  # (B, F)
        score = torch.where((k >= 8)[:, None], score, torch.zeros_like(score))  # a region of a few pixels has no cut
        contrast[:, j], at = score.max(1)
        best[:, j] = torch.where(contrast[:, j] > 0, f[at], best[:, j])  # (no contrast: the centroid's half)
    return contrast.mean(0), best


def split_gains(out: "procedure.ProcedureOutput", stack: torch.Tensor, steps: int = 5, lr: float = 0.01, samples: int = 4,
                composite: str = "sum", size: int = 0, cuts: tuple | None = None) -> torch.Tensor:
    """Per channel `(m,)`: how much the reconstruction error of the first `samples` samples falls when
    the channel is split as `split_targets` would split it — its far half a layer of its own — with
    the transforms of the channel and of its far half refined per sample by `steps` Adam steps through
    the renderer (`procedure.refine_transforms`), against the channel refined alone: the gain of the
    split move, which split-and-merge EM ranks candidates by (Ueda et al. 2000). A channel that holds
    two parts moving apart (a shin and its foot) gains; one whose pixels all move alike (a part, or one
    of two channels sharing a part) gains nothing. All m candidates are rendered in one batch of
    m · samples, on images average-pooled to `size` (0 = as they are). With `cuts` (a sequence of far
    fractions for `split_targets`, None for the centroid cut) the gains of each cut: `(len(cuts), m)`."""
    w, tinv = out.weights[:samples].detach(), out.tinv[:samples].detach()  # (b, m, S, S), (b, n, m, 2, 3)
    stack = stack[:samples]
    S = w.shape[-1]
    if size and size < S:  # the same weights, images and motions at size²: each transform in the smaller pixel grid
        w = F.adaptive_avg_pool2d(w, size)
        stack = F.adaptive_avg_pool2d(stack.flatten(0, 1), size).view(*stack.shape[:3], size, size)
        tinv = transforms.to_pixel(transforms.to_normalized(tinv, S, S), size, size)
    b, m = w.shape[:2]
    bind, targets = stack[:, 0].repeat(m, 1, 1, 1), stack[:, 1:].repeat(m, 1, 1, 1, 1)  # candidate-major: (m·b, ...)
    fg = procedure.bind_foreground(stack)

    def refined_error(w, tinv, free):  # (m·b,) the error per sample after refining the `free` joints
        t = procedure.refine_transforms(bind, w, tinv, targets, steps, lr, composite, free=free)
        with torch.no_grad():
            return (skinning.render_eq32(bind, w, t, check=False, composite=composite) - targets).square().sum((1, 2, 3, 4))

    rig = w[None].repeat(m, 1, 1, 1, 1)  # (m, b, m, S, S): candidate j's rig ...
    own = torch.diagonal(rig, dim1=0, dim2=2).permute(3, 0, 1, 2)[:, :, None]  # (m, b, 1, S, S) channel j in candidate j
    eye = torch.eye(m, dtype=w.dtype, device=w.device)[:, None, :, None, None]  # (m, 1, m, 1, 1)
    tsplit = torch.cat([tinv[None].expand(m, *tinv.shape), tinv.permute(2, 0, 1, 3, 4)[:, :, :, None]], 3).flatten(0, 1)
    alone = torch.eye(m, dtype=torch.bool, device=w.device).repeat_interleave(b, 0)  # (m·b, m): channel j free in candidate j
    one = refined_error(rig.flatten(0, 1), tinv.repeat(m, 1, 1, 1, 1), alone)
    gains = []
    for f in (None,) if cuts is None else cuts:  # a short loop over the cuts tried
        far = torch.stack([split_targets(w, fg, [(m, j)], cuts={m: f})[0] == m for j in range(m)])  # (m, b, S, S)
        far = far.to(w.dtype)[:, :, None]  # (m, b, 1, S, S)
        split = torch.cat([rig - eye * own * far, own * far], 2).flatten(0, 1)  # ... with j's far half as channel m: (m·b, m+1, S, S)
        two = refined_error(split, tsplit, torch.cat([alone, torch.ones_like(alone[:, :1])], 1))
        gains.append((one - two).view(m, b).sum(1))
    return gains[0] if cuts is None else torch.stack(gains)


def _merged_pairs(weights: torch.Tensor, fg: torch.Tensor, live: torch.Tensor, skip: set):
    """Yield `(i, j, merged)` for each pair i < j of live neighbouring channels not in `skip`, `merged` `(B, m, S, S)` the weights
    with channel j's given to i. Neighbours: their argmax regions (inside the character, fg `(B, 1, S, S)`) touch on at least
    3 pixels per character at 64² (1.5 at 32²)."""
    B, m, S = weights.shape[0], weights.shape[1], weights.shape[-1]
    won = procedure.hard_weights(weights) * fg  # (B, m, S, S)
    touch = torch.einsum("bihw,bjhw->ij", won, F.max_pool2d(won, 3, 1, 1)) >= 3 * B * S / 64  # (m, m) pixels of i next to j
    for i in range(m):  # a short loop over the pairs that touch (a few dozen)
        for j in range(i + 1, m):
            if live[i] and live[j] and touch[i, j] and (i, j) not in skip:
                merged = weights.clone()
                merged[:, i] += merged[:, j]
                merged[:, j] = 0
                yield i, j, merged


def _one_colour_pair(weights: torch.Tensor, bind: torch.Tensor, live: torch.Tensor, skip: set) -> tuple | None:
    """The two neighbouring live channels whose union is the most of one colour: `(i, j, contrast)`, `colour_cuts`' contrast of
    the union (channel j's pixels given to i), or None. Neighbours: `_merged_pairs`."""
    best = None
    for i, j, merged in _merged_pairs(weights, procedure.bind_foreground(bind[:, None]), live, skip):
        c = float(colour_cuts(bind, merged, channels=[i])[0][i])
        if best is None or c < best[2]:
            best = (i, j, c)
    return best


def _won_shares(rig: "Rig", stacks: torch.Tensor) -> tuple:
    """Network A's weights of the bind images of `stacks` `(N, m, S, S)` (no gradients) and each channel's share of the pixels it
    wins `(m,)` (`channel_shares`). The events after training judge by these alone: Network B and the renderer are not run
    (round 23: they were 30 % of the events' time)."""
    with torch.no_grad():
        a = rig.net_a(stacks[:, 0])
    weights = a[0] if isinstance(a, tuple) else a
    return weights, channel_shares(weights, procedure.bind_foreground(stacks), won=True).cpu()


def final_splits(rig: "Rig", stacks: torch.Tensor, events: int, min_share: float = 0.01, teach_steps: int = 10, seed: int = 0,
                 merge_ratio: float = 0.0, dead_share: float | None = None, teach_on: str = "character") -> list:
    """Split events on a trained rig (results/rig_quality.md, round 18): up to `events` times, a dead channel
    (winning less than `min_share` of the pixels of `stacks`, fresh training stacks `(N, 1+n, C, S, S)`) is
    re-seeded as a copy of the live channel whose best cut is the most unlike in colour (`colour_cuts`), and
    taught the far side of that cut on each character (`teach_split`: only the copy's row of Network A's
    output layer learns; with `teach_on="character"`, on every pixel of the character, the pixels outside the source's region
    taught to keep their labels — a weak or freed channel's own old pixels to go to the channel next in line there —, so that
    the copy does not rise above other channels there; with `"source"`, round 18's, on the source's pixels alone — round 23: on
    a rig with one channel over the chest and both upper arms, such a copy won 24 % of the pixels and its source 5 %, and the
    event was undone); Network B's rows of the copy are the source's, exactly, so the copy
    moves with it. No other training follows: the weights separate the parts, the reconstruction stays about what it was. An event
    after which the copy or its source wins less than `min_share` is undone, and that source is not split
    again. With `merge_ratio` > 0, an event with no dead (or weak) channel frees one first: of the two neighbouring channels whose
    union is the most of one colour (two channels sharing one part), the smaller, where the best cut's contrast is at least
    `merge_ratio` times that union's (round 21: 2.08 on a rig with a shared thigh, 0.57 and 0.65 on rigs whose parts all had a
    channel, 1.10 and 1.24 on rigs with other faults); the freed channel is a live one, so the event is judged as a weak channel's
    is, below. With `dead_share` above `min_share` (below it, or None, means `min_share`) a *weak* channel, winning less than
    `dead_share`, is re-seeded too (round 20: one of two channels sharing a thigh, or scattered bits of several
    parts), but such an event is kept only if the within-class colour spread of the labels inside the character falls
    (`_colour_spread` over all channels): re-seeding a small part's own channel would fuse the part into its neighbour. A channel made
    or split by a kept event is not weak again. Stops when no channel is dead or weak (and none is freed). Returns the `(dead,
    source)` pairs kept."""
    if teach_on not in ("character", "source"):
        raise ValueError(f"teach_on must be 'character' or 'source', got {teach_on!r}")
    fg = procedure.bind_foreground(stacks)
    made, failed, merges_failed, was = [], [], set(), rig.training
    dead_share = max(min_share, dead_share or 0.0)
    rig.eval()
    weights, share = _won_shares(rig, stacks)
    inside = fg[:, 0] > 0.5  # (N, S, S)
    colour = procedure.straight_colours(stacks[:, 0])  # (N, 3, S, S)
    m = share.shape[0]
    for event in range(events):
        share_d = share.clone()  # a channel a kept event made or split is not weak
        share_d[[c for pair in made for c in pair]] = dead_share
        dead = bool((share_d < dead_share).any())
        if not dead and merge_ratio <= 0:
            break
        contrast, at = colour_cuts(stacks[:, 0], weights)  # (m,), (N, m)
        contrast[failed] = -1.0  # a source whose split failed is not split again
        freed, merge = [], None
        if not dead:
            live = share >= min_share
            merge = _one_colour_pair(weights, stacks[:, 0], live, merges_failed)
            if merge is None or float(contrast.masked_fill(~live, -1.0).max()) < merge_ratio * merge[2]:
                break
            freed = [merge[1] if share[merge[1]] <= share[merge[0]] else merge[0]]  # the smaller of the two is freed
        before = copy.deepcopy(rig.state_dict())
        pairs = reseed_dead_channels(rig, None, share_d, contrast.cpu(), dead_share, max_new=1, noise=0.0, seed=seed + event,
                                     redundant=freed, source="colour")
        if not pairs or contrast[pairs[0][1]] < 0:
            rig.load_state_dict(before)
            break
        copies = [d for d, _ in pairs]
        with torch.no_grad():
            target, where = split_targets(weights, fg, pairs, cuts={d: at[:, k] for d, k in pairs})
            if teach_on == "character":  # a copy's own old pixels (a weak or freed channel's) go to the channel next in line
                gone = torch.tensor(copies, device=weights.device)  # there: its row is its source's now
                next_best = procedure.labels(weights.index_fill(1, gone, 0.0))  # (N, S, S)
                target = torch.where(~where & torch.isin(target, gone), next_best, target)
        with torch.enable_grad():
            teach_split(rig.net_a, stacks[:, 0], target, inside if teach_on == "character" else where, copies, teach_steps)
        after, share_after = _won_shares(rig, stacks)
        (d, k), = pairs
        kept_partner = merge is None or min(share_after[merge[0]], share_after[merge[1]]) >= min_share
        if share[d] >= min_share:  # a weak channel, not a dead one: kept only if the labels get more of one colour each
            spread = [float(_colour_spread(colour, procedure.labels(w), range(m), inside)) for w in (weights, after)]
            kept_partner = kept_partner and spread[1] < spread[0]
        if share_after[d] < min_share or share_after[k] < min_share or not kept_partner:  # the copy took its source's whole region,
            rig.load_state_dict(before)  # or won nothing, or the merged pair's other channel lost its pixels
            if merge is not None:
                merges_failed.add(merge[:2])
            else:
                failed.append(k)
            continue
        made.append((d, k))
        weights, share = after, share_after
    rig.train(was)
    return made


def _colour_spread(colour: torch.Tensor, lab: torch.Tensor, channels: tuple, region: torch.Tensor) -> torch.Tensor:
    """The within-class sum of squares of the colours `(B, 3, S, S)` of the labels `channels` of `lab` `(B, S, S)` inside `region`
    `(B, S, S)`, summed over the batch: how far the classes are from being one colour each."""
    total = colour.new_zeros(())
    for c in channels:  # two channels
        sel = ((lab == c) & region)[:, None].to(colour.dtype)  # (B, 1, S, S)
        mean = (colour * sel).sum((2, 3)) / sel.sum((2, 3)).clamp_min(1)  # (B, 3)
        total = total + ((colour - mean[..., None, None]).square() * sel).sum()
    return total


def recut_candidates(bind: torch.Tensor, weights: torch.Tensor, live: torch.Tensor, skip: set = frozenset()) -> list:
    """Re-cuts of two neighbouring live channels (results/rig_quality.md, round 19): their union (channel j's pixels given to i)
    cut across its principal axis at its best colour cut (`colour_cuts`), each side going to the channel that holds more of it
    on that character. Two channels whose boundary fell inside a part (the foot's channel also holds the lower shin) are re-cut at
    the parts' colour boundary. Returns `(ratio, i, j, target, region)` sorted by `ratio`, the two
    channels' colour spread (`_colour_spread`) after the re-cut over before it; `target` `(B, S, S)` the labels with the re-cut
    (the current ones elsewhere), `region` `(B, S, S)` the union's pixels. Neighbours: `_merged_pairs`; pairs in `skip` are left out.
    bind `(B, 4, S, S)` premultiplied, weights `(B, m, S, S)`, live `(m,)` bool."""
    fg = procedure.bind_foreground(bind[:, None])  # (B, 1, S, S)
    inside = fg[:, 0] > 0.5
    lab = procedure.labels(weights)  # (B, S, S)
    colour = procedure.straight_colours(bind)  # (B, 3, S, S)
    out = []
    for i, j, merged in _merged_pairs(weights, fg, live, skip):
        _, at = colour_cuts(bind, merged, channels=[i])  # (B, m) the union's best cut
        cut, mask = split_targets(merged, fg, [(j, i)], cuts={j: at[:, i]})  # (B, S, S): its far side j, the near side i
        region = mask & inside
        far = (cut == j) & region
        near = region & ~far
        kept = (far & (lab == j)).sum((1, 2)) + (near & (lab == i)).sum((1, 2))  # (B,) pixels that keep their channel ...
        swapped = (far & (lab == i)).sum((1, 2)) + (near & (lab == j)).sum((1, 2))  # ... or would with the sides swapped
        far = far ^ ((swapped > kept)[:, None, None] & region)
        target = torch.where(region, torch.where(far, j, i), lab)
        ratio = _colour_spread(colour, target, (i, j), region) / _colour_spread(colour, lab, (i, j), region).clamp_min(1e-9)
        out.append((float(ratio), i, j, target, region))
    out.sort(key=lambda c: c[0])
    return out


def final_recuts(rig: "Rig", stacks: torch.Tensor, events: int, min_share: float = 0.01, teach_steps: int = 30, ratio: float = 0.9,
                 min_change: float = 0.02, min_gain: float = 0.02) -> list:
    """Boundary events on a trained rig (results/rig_quality.md, round 19), after `final_splits`: up to `events` times, the pair of
    neighbouring channels whose re-cut at their colour boundary (`recut_candidates`) leaves them the most of one colour each —
    their colour spread falls below `ratio` of what it was, and at least `min_change` of the pair's pixels change channel — is
    re-cut: both channels' rows of Network A's output layer learn the re-cut labels (`teach_split`, on every pixel of the
    character, so that the two do not take other channels' pixels). Network B is not changed. The event is undone (and the pair not
    tried again) if either channel then wins less than `min_share` of the pixels of `stacks` (fresh training stacks
    `(N, 1+n, C, S, S)`), or if Network A's argmax agrees with the re-cut labels on less than `min_gain` more of the pair's pixels
    than before (the output layer cannot draw that boundary). Returns the `(i, j)` pairs re-cut."""
    inside = procedure.bind_foreground(stacks)[:, 0] > 0.5  # (N, S, S)
    made, tried, was = [], set(), rig.training
    rig.eval()
    weights, share = _won_shares(rig, stacks)  # (N, m, S, S), (m,)
    for _ in range(events):
        lab = procedure.labels(weights)  # (N, S, S)
        cands = [c for c in recut_candidates(stacks[:, 0], weights, share >= min_share, tried) if c[0] < ratio
                 and float(((c[3] != lab) & c[4]).sum()) >= min_change * float(c[4].sum())]
        if not cands:
            break
        _, i, j, target, region = cands[0]
        tried.add((i, j))
        before = copy.deepcopy(rig.state_dict())
        with torch.enable_grad():
            teach_split(rig.net_a, stacks[:, 0], target, inside, [i, j], teach_steps)
        after, share_after = _won_shares(rig, stacks)
        agree = [float((labels == target)[region].float().mean()) for labels in (lab, procedure.labels(after))]
        if share_after[i] < min_share or share_after[j] < min_share or agree[1] - agree[0] < min_gain:
            rig.load_state_dict(before)
            continue
        made.append((i, j))
        weights, share = after, share_after
    rig.train(was)
    return made


def teach_split(net_a, bind: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, channels: list, steps: int = 10,
                lr: float = 1e-2) -> float:
    """A few Adam steps (an optimiser of its own) on the rows of Network A's output layer that give
    the re-seeded `channels`, towards `target` labels on `mask` (cross-entropy through the softmax
    Network A uses, pooled where it pools): each copy starts on its half of the source's pixels
    instead of sharing them, and no other channel's weights change. (Taught through the whole of
    Network A instead, 10 steps at 1e-3 re-labelled 67 % of the other channels' pixels: a fresh Adam
    moves every parameter by about lr per step.) The output layer is a 1x1 convolution and what follows it up to the softmax
    (resizing, superpixel pooling) is linear and keeps constants, so the steps run on what its rows read at the `mask` pixels
    (`NetworkA.row_inputs`), with the other rows' logits found once (round 23: five teachings in the events after training took
    2.4 s instead of 14.5 s, with the same steps). Returns the last cross-entropy."""
    m, rows = net_a.config.m, list(channels)
    layer = net_a.weights_out
    if not mask.any():
        return 0.0
    with torch.no_grad():
        x = net_a.row_inputs(net_a.features(bind), bind).permute(0, 2, 3, 1)[mask]  # (P, c) at the pixels taught
        fixed = x @ layer.weight[:m, :, 0, 0].T + layer.bias[:m]  # (P, m) every row's logits
        active = getattr(net_a, "active", None)
    index = torch.tensor(rows, device=x.device)
    labels = target[mask]  # (P,)

    def loss():  # only the taught rows' logits are computed again
        z = fixed.index_copy(1, index, x @ layer.weight[rows, :, 0, 0].T + layer.bias[rows])  # (P, m)
        if active is not None and not active.all():
            z = z.masked_fill(~active, float("-inf"))
        return F.cross_entropy(z, labels)

    return _train_rows(layer, rows, loss, steps, lr)


def _train_rows(layer: nn.Module, rows: list, loss_fn, steps: int, lr: float) -> float:
    """`steps` Adam steps (an optimiser of its own) on `loss_fn()` that change only the output `rows` of
    `layer`'s weight and bias (Adam leaves a row with zero gradients where it is). Returns the last loss."""
    learn = torch.zeros(layer.weight.shape[0], dtype=torch.bool, device=layer.weight.device)
    learn[list(rows)] = True
    opt = torch.optim.Adam([layer.weight, layer.bias], lr=lr)
    loss = torch.zeros(())
    for _ in range(steps):
        loss = loss_fn()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        layer.weight.grad[~learn] = 0
        layer.bias.grad[~learn] = 0
        opt.step()
    opt.zero_grad(set_to_none=True)
    return float(loss.detach())


def teach_keypoints(net_b, bind: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, channels: list, steps: int = 10,
                    lr: float = 1e-2) -> float:
    """The keypoint design's counterpart of `teach_split`: a few Adam steps (an optimiser of its own) on
    the heatmap rows of Network B's output layer that give the re-seeded `channels`, towards putting
    each copy's keypoint in the bind image `(B, C, S, S)` at the centre of its half (`target == j` on
    `mask`, normalised units as `procedure.keypoint_pivot_tie`), so that it turns and moves with the
    part it is to hold instead of with its source's keypoint; no other row changes. The heatmap reads
    each image alone, so a keypoint taught on the bind images finds the part in the targets too.
    Returns the last mean squared distance (normalised units)."""
    B, _, H, W = bind.shape
    xy = transforms.pixel_grid(H, W, bind.dtype, bind.device)  # (S, S, 2)
    half = torch.stack([(target == j) & mask for j in channels], 1).to(bind.dtype)  # (B, k, S, S)
    count = half.sum((2, 3))  # (B, k)
    centre = torch.einsum("bkhw,hwc->bkc", half, xy) / count.clamp_min(1)[..., None]
    centre = (2 * centre + 1) / torch.tensor([W, H], dtype=bind.dtype, device=bind.device) - 1  # (B, k, 2) normalised
    held = count > 0  # (B, k) samples where the copy has a half to go to
    if not held.any():
        return 0.0
    # rows j < m of the output layer are the heatmaps (r · m + j, r = 0)
    return _train_rows(net_b.out, channels, lambda: (net_b.keypoints(bind)[0][:, list(channels)] - centre).square().sum(-1)[held].mean(),
                       steps, lr)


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
                                                       distal=cfg.distal, background=cfg.background)
            self.stream = dataset.StreamingDatasetA(cfg.batch_size, self.char_cfg, seed=cfg.seed, rank=rank)
            # held-out characters: a seed the stream never uses
            self.test = characters.generate(cfg.test_samples, self.char_cfg, seed=10_000_019 + cfg.seed)
            self.steps_per_epoch = cfg.steps_per_epoch
            self.has_gt = True
            self.meta = {"generator": "dataset_a (streaming)", "params": self.char_cfg.to_dict()}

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
            idx = self.train[perm[k * cfg.batch_size:(k + 1) * cfg.batch_size]]
            b = {key: self.tensors[key][idx] for key in ("bind", "targets")}
            if small:
                shrink = lambda x: F.interpolate(x.flatten(0, -4), size=(small, small), mode="bilinear", antialias=True,
                                                 align_corners=False).view(*x.shape[:-2], small, small)
                b = {key: shrink(v) for key, v in b.items()}
            return b
        if small or (cfg.alpha_warmup and step < cfg.alpha_warmup):
            c = self.char_cfg.to_dict()
            if cfg.alpha_warmup and step < cfg.alpha_warmup:  # pose curriculum: α grows from 0
                c["alpha"] = cfg.alpha * (step + 1) / cfg.alpha_warmup
            if small:
                c["size"] = small
            return characters.generate(cfg.batch_size, characters.CharacterConfig(**c), seed=self.stream.batch_seed(step))
        return self.stream.batch(step)


class _Prefetch:
    """The next step's batch made on a thread while this step trains. A streamed batch is drawn and
    rendered on the CPU, and its superpixels found there too (at 64², 42 and 22 ms of a 220 ms step on two
    threads; most of it overlaps the step's convolutions: results/rig_quality.md, round 11). A batch is a
    pure function of its step and side, so what training sees is the same, made ahead or not; a batch
    made for another side than the step needs (the size curriculum switched) is made again."""

    def __init__(self, data: "_Data", segments: float = 0.0, ahead: bool = True):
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


def checkpoint_channels(ck: dict) -> int:
    """The number of weight channels a checkpoint's networks have (a run with extra channels that stopped
    before they were pruned has more than its `m`)."""
    return int(ck["model"]["net_a.weights_out.bias"].shape[0])


def load_run(run_dir, device="cpu"):
    """`(rig, config)` of a trained run (last checkpoint; its moving average of the weights where it kept one), in eval mode."""
    run_dir = Path(run_dir)
    cfg_path = run_dir / "config.json"
    if not cfg_path.exists():
        raise FileNotFoundError(f"{run_dir} is not a run directory (no config.json)")
    saved = {**BEFORE_RECIPE_FIELDS, **json.loads(cfg_path.read_text())}
    cfg = TrainConfig(**{k: v for k, v in saved.items() if k in {f.name for f in fields(TrainConfig)}})
    ck = load_checkpoint(run_dir / "checkpoints" / "last.pt")
    rig = Rig(cfg, in_channels=ck.get("in_channels", 4), channels=checkpoint_channels(ck))
    # the rig after its final split events, else the moving average of the weights where the run kept one
    rig.load_state_dict(ck.get("final_model") or ck.get("ema_model") or ck["model"])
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


def event_reserve(cfg: TrainConfig) -> float:
    """Seconds a time budget (`max_minutes`, of a resolved config) keeps free for what follows training: the kept rig's closing
    evaluation and checkpoint (FINAL_EVAL_SECONDS) and, where they are on, the events after training (FINAL_SPLIT_SECONDS,
    FINAL_RECUT_SECONDS and FINAL_ROUND_SECONDS for each further round); at most 15 % of the budget."""
    if cfg.max_minutes is None:
        return 0.0
    want = FINAL_EVAL_SECONDS
    if cfg.final_splits or cfg.final_recuts:
        want += FINAL_SPLIT_SECONDS * bool(cfg.final_splits) + FINAL_RECUT_SECONDS * bool(cfg.final_recuts)
        want += FINAL_ROUND_SECONDS * (FINAL_ROUNDS - 1)
    return min(want, 9.0 * cfg.max_minutes)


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
    ck = load_checkpoint(ckpt_path, cfg) if resume and ckpt_path.exists() else None
    if distributed and cfg.extra_channels:
        raise ValueError("extra_channels cuts the networks down during the run: it is not supported with several processes")
    rig = Rig(cfg, in_channels=in_ch, channels=checkpoint_channels(ck) if ck else cfg.m + cfg.extra_channels).to(device)
    if device.type == "cpu":  # oneDNN's convolutions run faster with channels-last weights (a 32² step 94-99 ms vs 106-117 ms)
        rig = rig.to(memory_format=torch.channels_last)
    if cfg.grow_from:
        rig.net_a.active[cfg.grow_from:] = False
    rig.net_a.band_in_use = False  # the band's re-cut (a_band) is the kept rig's, after training and its events
    groups = rig.parameters() if cfg.a_lr == 1 else [{"params": list(rig.net_a.parameters()), "lr": cfg.lr * cfg.a_lr},
                                                     {"params": list(rig.net_b.parameters())}]
    opt = torch.optim.Adam(groups, lr=cfg.lr)
    lr_factor = [1.0]  # set from the run's progress every step (`lr_final`)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor[0])
    step, history = 0, []
    if ck is not None:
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

    # the moving average of the parameters (ema), from the end of re-seeding on: None until it starts
    # (by parameter name, so that the rig's state dict with these in place is the averaged rig's)
    ema = {name: ck["ema_model"][name].clone() for name, _ in rig.named_parameters()} if ck and ck.get("ema_model") else None

    final_model = None  # the rig kept after the events after training (final_splits, final_recuts), where they changed it
    split_reserve = event_reserve(cfg)

    def averaged():
        """The rig to evaluate and keep: the moving average of the parameters once it has started, else the rig."""
        if ema is None:
            return rig
        avg = copy.deepcopy(rig)
        avg.load_state_dict({**rig.state_dict(), **ema})
        return avg

    def save(step_now):
        if not is_main:
            return
        _atomic_torch_save({
            "model": rig.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
            "rng": {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()},
            "step": step_now, "history": history, "config": asdict(cfg), "in_channels": in_ch, "holds": holds,
            "ema_model": {**rig.state_dict(), **ema} if ema is not None else None, "split_trial": split_on_trial,
            "final_model": final_model,
            "tabu": sorted(tabu),
        }, ckpt_path)

    def evaluated(final):
        """The held-out figures of the rig `final` (in eval mode): test loss, collapse metrics, part metrics where
        the data has ground truth; and its output on the test stack."""
        nonlocal test_segments
        if final.net_a.config.segments > 0:  # the test set's superpixels, found once (the stream's batches evict them)
            if test_segments is None:
                test_segments = final.net_a.segments(test_stack[:, 0])
            else:
                final.net_a.use_segments(test_stack[:, 0], test_segments)
        with torch.no_grad():
            out = final.procedure(test_stack)
            alpha = test_stack[:, 0, 3] if in_ch == 4 and cfg.background == "none" else (
                out.mask[:, 0] if out.mask is not None else torch.ones_like(test_stack[:, 0, 0]))
            rec = {"test_loss": float(procedure.l2(out.output, test_stack[:, 1:])), **collapse_metrics(out.weights, alpha)}
            if evaluate_fn is not None and data.has_gt:
                rec.update(evaluate_fn(final, data.test))
        return rec, out

    def write_history():
        with open(out_dir / "history.jsonl", "w") as f:
            f.writelines(json.dumps(h) + "\n" for h in history)

    def set_locks(epoch):
        lock_b = epoch < cfg.lock_b_epochs
        lock_mask = epoch < cfg.lock_mask_epochs
        return [*(rig.net_b.parameters() if lock_b else []), *(rig.net_a.mask_parameters() if lock_mask else [])]

    # procedure.training_loss's options that stay fixed through the run (blur, sharpening, hard weights follow the schedule)
    loss_options = {k: getattr(cfg, k) for k in ("regularizer", "reg_weight", "usage_floor", "edge_smooth", "edge_sigma", "b_equivariance",
                                                 "refine", "refine_lr", "distill", "refine_b", "b_pivot",
                                                 "forward_fit", "forward_size", "articulate", "sample")}
    t_start = time.perf_counter()
    seconds_before = history[-1]["seconds"] if history else 0.0
    # a time budget far below the epoch budget: count steps without a misleading total, show the time left
    time_bound = cfg.max_minutes is not None and cfg.max_steps is None and total > 100_000
    bar = tqdm(total=None if time_bound else total, initial=step, desc="train", unit="step",
               disable=quiet or not is_main, dynamic_ncols=True)
    stopped = "done"
    epoch_losses = []
    trial = None  # a merge move on trial (reseed_trial): the probe's loss before it and expected without it, the states to go back to
    probe, probe_log = None, {}  # a fixed probe stack (training batches) and its loss by step
    # sources of merge moves (or splits, split_trial) undone since the last one kept: not split again until one is kept
    tabu = set((ck or {}).get("tabu", ()))
    cut_of = {}  # per channel, the cut of its best split at the last ranking (gain_cuts; None: at the centroid; colour: one per sample)
    # a split on trial (split_trial): its pairs, the step it is judged at, the states to go back to (kept in checkpoints)
    split_on_trial = (ck or {}).get("split_trial")

    def saved_state():
        """What a trial (a merge move, a split) goes back to: the networks' and the optimiser's states, copied."""
        return copy.deepcopy((rig.state_dict(), opt.state_dict()))

    def go_back(state):
        rig.load_state_dict(state[0])
        opt.load_state_dict(state[1])

    def shared_fit():
        """`channel_fit` of this step's batch, the share averaged and the blame summed over the ranks."""
        share, blame = channel_fit(train_out, stack, won=cfg.reseed_won)
        if distributed:
            both = torch.cat([share, blame])
            dist.all_reduce(both)
            share, blame = both[:share.numel()] / world, both[share.numel():]
        return share, blame

    def probe_loss(probe):
        """The rig's reconstruction loss on a probe stack (the mean over the ranks)."""
        was = rig.training
        rig.eval()
        with torch.no_grad():
            loss_now = procedure.l2(rig.procedure(probe).output, probe[:, 1:]).reshape(1)
            if distributed:
                dist.all_reduce(loss_now)
                loss_now = loss_now / world
        rig.train(was)
        return float(loss_now)

    # the next batch is made on a thread (the stream's superpixels too: one character's file needs them once, NetworkA keeps them)
    fetch = _Prefetch(data, 0.0 if cfg.data else cfg.a_segments, ahead=cfg.prefetch)
    # held splits (reseed_hold): copy -> (its source, the step until which the pair is taught again)
    holds = {int(d): tuple(v) for d, v in (ck or {}).get("holds", {}).items()}

    def teach(pairs, union=False, keypoints=False):
        """Teach the copies of `pairs` their half of their source's region (`union`: of the pair's) on this step's batch."""
        with torch.no_grad():
            target, where = split_targets(train_out.weights, procedure.bind_foreground(stack), pairs, union=union,
                                          cuts=None if union else {d: cut_of.get(k) for d, k in pairs})
        with torch.enable_grad():
            teach_split(rig.net_a, stack[:, 0], target, where, [d for d, _ in pairs], cfg.reseed_teach)
            taught = [rig.net_a.weights_out]
            if keypoints and isinstance(rig.net_b, networks.KeypointNetworkB):
                teach_keypoints(rig.net_b, stack[:, 0], target, where, [d for d, _ in pairs], cfg.reseed_teach)
                taught.append(rig.net_b.out)
        if distributed:  # each rank taught the copies on its own batch: they go on with the mean (the other rows are equal)
            with torch.no_grad():
                for param in (p for layer in taught for p in (layer.weight, layer.bias)):
                    dist.all_reduce(param)
                    param /= world

    last_good = step
    test_segments = None  # the test set's superpixels (Network A's pooling), found at the first evaluation
    last_plot = -math.inf  # when loss.png was last drawn
    while step < total:
        epoch = step // spe
        locked = set_locks(epoch)
        # how far the run is, by steps or by the time budget, whichever is further (schedules use it)
        progress = step / total
        if cfg.max_minutes is not None:
            progress = max(progress, (seconds_before + time.perf_counter() - t_start) / (60 * cfg.max_minutes))
            if distributed:  # the ranks' clocks differ: all follow the furthest, or one re-seeds (a collective) while another does not
                shared = torch.tensor([progress], dtype=torch.float64, device=device)
                dist.all_reduce(shared, op=dist.ReduceOp.MAX)
                progress = float(shared)
        batch = fetch.get(step, progress)
        stack = stack_of(batch).to(device)
        if "segments" in batch:
            rig.net_a.use_segments(stack[:, 0], batch["segments"])
        blur = cfg.coarse_to_fine * max(0.0, 1 - progress / 0.7) if cfg.coarse_to_fine else 0.0
        sharpen = cfg.sharpen * min(1.0, max(0.0, (progress - 0.2) / 0.4))
        lr_factor[0] = 1 + (cfg.lr_final - 1) * min(1.0, max(0.0, (progress - cfg.lr_fall_from) / (1 - cfg.lr_fall_from)))
        g = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step)
        # (a step that starts after the time budget, once the last epoch's evaluation took it there, has progress > 1:
        # hard_from and a_segments_from at 1 mean "never in training", so they are not reached by it)
        rig.net_a.pool_in_training = progress >= cfg.a_segments_from and cfg.a_segments_from < 1
        hard = progress >= cfg.hard_from and cfg.hard_from < 1
        model.train()
        usage = cfg.usage if progress >= cfg.usage_from else 0.0
        loss, terms, train_out = model(stack, blur=blur, generator=g, sharpen=sharpen, hard=hard, usage=usage, **loss_options)
        if not torch.isfinite(loss):
            bar.close()
            fetch.close()
            raise TrainingError(f"non-finite loss ({loss.item()}) at step {step + 1}; the last good checkpoint "
                                f"(step {last_good}) is kept in {ckpt_path}")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        for p in locked:  # staggered training (§3.4.2): frozen parts get no update
            p.grad = None
        opt.step()
        sched.step()
        step += 1
        if cfg.reseed_trial and cfg.reseed_every and step % cfg.reseed_every == 0:  # the probe's loss: the trend a merge move must beat
            if probe is None:
                probe = torch.cat([stack_of(data.batch(k)) for k in range(4)]).to(device)  # 4 training batches, full size
            probe_log[step] = probe_loss(probe)
        pairs = []
        if cfg.reseed_every and step % cfg.reseed_every == 0 and progress < cfg.reseed_until and trial is None and split_on_trial is None:
            with torch.no_grad():
                share, blame = shared_fit()  # (every rank re-seeds the same channels)
                # (redundant pairs are judged on rank 0's batch only: broadcast keeps the ranks in step)
                redundant = redundant_channels(train_out, stack, cfg.reseed_redundant * data.size / 64) if cfg.reseed_redundant else []
                if distributed and cfg.reseed_redundant:
                    box = [redundant]
                    dist.broadcast_object_list(box, src=0)
                    redundant = box[0]
                if cfg.reseed_weakest and not (share < cfg.reseed_share).any():
                    costs = removal_costs(train_out, stack, rig.composite)
                    if distributed:
                        dist.all_reduce(costs)
                        costs = costs / world
                    weakest = int(costs.argmin())
                    if costs[weakest] < cfg.reseed_weakest * terms["recon"]:
                        redundant = [weakest] + [j for j in redundant if j != weakest]
                active = rig.net_a.active  # growing (grow_from): the channels due now join as splits, the rest wait
                due = cfg.grow_from + math.ceil((cfg.m - cfg.grow_from) * min(1.0, progress / cfg.grow_until)) if cfg.grow_from else cfg.m
                if cfg.extra_channels and progress >= cfg.prune_start and active.sum() > cfg.m:  # pruning: the cheapest channels go
                    left = cfg.m + cfg.extra_channels - math.ceil(
                        cfg.extra_channels * min(1.0, (progress - cfg.prune_start) / (cfg.prune_until - cfg.prune_start)))
                    costs = removal_costs(train_out, stack, rig.composite).masked_fill(~active, float("inf"))
                    gone = [int(j) for j in costs.argsort()[:max(0, int(active.sum()) - left)]]
                    active[gone] = False
                    redundant = [j for j in redundant if j not in gone]
                    if gone:
                        terms["pruned"] = gone
                waiting = [int(j) for j in torch.nonzero(~active).flatten()]
                join, waiting = waiting[:max(0, due - int(active.sum()))], waiting[max(0, due - int(active.sum())):]
                active[join] = True
                saved = None
                if cfg.reseed_trial:
                    if redundant and rig.net_a.config.m == cfg.m:  # the merge move is a trial (not while pruning): what to judge
                        # it by (the loss the probe would reach by the recent trend) and what to go back to
                        before = probe_log[step]
                        trend = min(1.0, before / probe_log.get(step - cfg.reseed_trial, before))
                        saved = {"before": before, "expected": before * trend, "state": saved_state()}
                on_trial = cfg.split_trial and progress >= cfg.split_trial_from
                if on_trial:
                    before_split = saved_state()
                score = blame.cpu()
                if cfg.reseed_source == "gain":  # the split gains, computed only when a split is due (reseed_dead_channels calls it)
                    def score():
                        gains = split_gains(train_out, stack, cfg.gain_steps, samples=cfg.gain_samples, composite=rig.composite,
                                            size=cfg.gain_size, cuts=(None, *cfg.gain_cuts))  # (1 + cuts, m)
                        if distributed:
                            dist.all_reduce(gains)
                        best = gains.argmax(0).cpu()
                        cut_of.update({j: (None, *cfg.gain_cuts)[int(best[j])] for j in range(len(best))})
                        return gains.max(0).values.cpu()
                elif cfg.reseed_source == "colour":  # the colour contrast across each channel's best cut, and where it is
                    def score():
                        contrast, at = colour_cuts(stack[:, 0], train_out.weights.detach())  # (m,), (B, m)
                        if distributed:
                            dist.all_reduce(contrast)
                        cut_of.update({j: at[:, j] for j in range(at.shape[1])})  # this batch's cuts, for teach() below
                        return contrast.cpu()
                pairs = reseed_dead_channels(rig, opt, share.cpu(), score, cfg.reseed_share, seed=cfg.seed * 7919 + step,
                                             redundant=redundant, join=join, waiting=waiting, source=cfg.reseed_source, avoid=tabu)
                merged = [(d, k) for d, k in pairs if d in redundant]
                if saved and merged:
                    trial = {**saved, "start": step, "until": step + cfg.reseed_trial, "pairs": merged}
                if on_trial and pairs:
                    split_on_trial = {"pairs": pairs, "until": step + max(1, round(cfg.split_trial * cfg.reseed_every)),
                                      "state": before_split, "holds": dict(holds)}
            if pairs and cfg.reseed_teach:
                teach(pairs, keypoints=cfg.teach_keypoints)  # from the source's region as it was before (its copy shares it now)
            if pairs:
                terms["reseeded"] = pairs
                for d, k in pairs:  # held splits (reseed_hold): a re-seeded channel's old pairs end
                    holds = {a: v for a, v in holds.items() if d not in (a, v[0]) and k != a}
                    if cfg.reseed_hold:
                        holds[d] = (k, step + cfg.reseed_hold)
            if cfg.extra_channels and rig.net_a.config.m > cfg.m and int(rig.net_a.active.sum()) == cfg.m:
                keep_channels(rig, opt, [int(j) for j in torch.nonzero(rig.net_a.active).flatten()])  # the rig has its m channels now
                holds = {}  # (numbered anew)
        held = [(d, k) for d, (k, until) in holds.items() if step < until and step % cfg.reseed_hold_every == 0
                and not any(d == p for p, _ in pairs)]
        if held:  # the splits made in the last reseed_hold steps, cut and taught again on this step's batch
            teach(held, union=True)
            terms["held"] = held
        if trial is not None and step >= trial["until"]:  # judge the merge move: kept only if it beat the probe's trend
            after = probe_log[step] if step in probe_log else probe_loss(probe)
            kept = after < trial["expected"]
            if not kept:
                go_back(trial["state"])
                tabu |= {k for _, k in trial["pairs"]}  # the next trials split other channels
                probe_log = {k: v for k, v in probe_log.items() if k <= trial["start"]}  # the trend of the state we went back to
                probe_log[step] = trial["before"]
            else:
                tabu.clear()
            terms["merge_trial"] = {"pairs": trial["pairs"], "before": trial["before"], "expected": trial["expected"], "after": after,
                                    "kept": kept}
            trial = None
        if split_on_trial is not None and step >= split_on_trial["until"]:  # judge the split: kept only if both halves live
            with torch.no_grad():
                share, _ = shared_fit()
            failed = [(d, k) for d, k in split_on_trial["pairs"] if min(float(share[d]), float(share[k])) < cfg.reseed_share]
            partial = cfg.split_undo == "pairs" and 0 < len(failed) < len(split_on_trial["pairs"])
            if partial:  # the failed splits' channels go back, the event's other splits stay (and clear the avoided sources)
                restore_channels(rig, opt, split_on_trial["state"], [j for pair in failed for j in pair])
                tabu = {k for _, k in failed}
                holds = {a: v for a, v in holds.items() if not any(a in pair or v[0] in pair for pair in failed)}
            elif failed:
                go_back(split_on_trial["state"])
                tabu |= {k for _, k in failed}
                holds = split_on_trial["holds"]
            else:
                tabu.clear()
            terms["split_trial"] = {"pairs": split_on_trial["pairs"], "shares": [[float(share[d]), float(share[k])]
                                                                                 for d, k in split_on_trial["pairs"]], "kept": not failed,
                                    "undone": [list(pair) for pair in failed] if partial else None}
            split_on_trial = None
        # the average starts when re-seeding has ended (and no merge move is on trial: undoing one does not undo an average)
        if cfg.ema and trial is None and split_on_trial is None and (progress >= cfg.reseed_until or not cfg.reseed_every):
            with torch.no_grad():
                if ema is None:
                    ema = {name: p.detach().clone() for name, p in rig.named_parameters()}
                else:
                    for name, p in rig.named_parameters():
                        ema[name].lerp_(p.detach(), 1 - cfg.ema)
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
        out_of_time = cfg.max_minutes is not None and elapsed > 60 * cfg.max_minutes - split_reserve
        if distributed and cfg.max_minutes is not None:  # every rank stops at the same step
            flag = torch.tensor([float(out_of_time)], device=device)
            dist.all_reduce(flag, op=dist.ReduceOp.MAX)
            out_of_time = bool(flag.item())
        end_of_epoch = step % spe == 0 or step == total or out_of_time
        if end_of_epoch:
            final = averaged().eval()  # what the run would keep if it stopped now
            rec, out = evaluated(final)
            history.append({"epoch": epoch + 1, "step": step, "train_loss": float(np.mean(epoch_losses)), **rec,
                            "seconds": round(seconds_before + elapsed, 2), "lr": opt.param_groups[-1]["lr"]})
            epoch_losses = []
            if is_main:
                write_history()
                if time.perf_counter() - last_plot >= PLOT_EVERY_S or out_of_time or step >= total:
                    plot_history(history, out_dir / "loss.png")
                    last_plot = time.perf_counter()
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
    fetch.close()
    if step >= total and cfg.max_steps is not None and total == cfg.max_steps:
        stopped = f"max_steps={cfg.max_steps} reached"
    kept = averaged()
    t_splits, made, recut, rounds = time.perf_counter(), [], [], 0
    if cfg.final_splits or cfg.final_recuts:  # split and boundary events on the rig kept, on batches the run has not drawn (the
        # stream's next ones), in up to FINAL_ROUNDS rounds

        def splits(stacks, seed):
            return final_splits(kept, stacks, cfg.final_splits, cfg.reseed_share, FINAL_SPLIT_TEACH, seed=seed,
                                merge_ratio=cfg.final_merge_ratio, dead_share=cfg.final_weak_share) if cfg.final_splits else []

        for rnd in range(FINAL_ROUNDS):
            t_round = time.perf_counter()
            stacks = torch.cat([stack_of(data.batch(total + FINAL_SPLIT_BATCHES * rnd + k)).to(device) for k in range(FINAL_SPLIT_BATCHES)])
            if not quiet and is_main:  # ~10-30 s without a bar
                print(f"events after training, round {rnd + 1}, on {len(stacks)} fresh characters (final_splits {cfg.final_splits}, "
                      f"final_recuts {cfg.final_recuts}) ...", flush=True)
            seed = cfg.seed * 7919 + total + 2 * rnd
            made_r = splits(stacks, seed)
            recut_r = final_recuts(kept, stacks, cfg.final_recuts, cfg.reseed_share) if cfg.final_recuts else []
            if recut_r:  # a channel the re-cuts left dead splits too (round 19)
                made_r += splits(stacks, seed + 1)
            made, recut, rounds = made + made_r, recut + recut_r, rounds + 1
            elapsed = seconds_before + time.perf_counter() - t_start
            if not (made_r or recut_r) or (cfg.max_minutes is not None  # a round that changed nothing ends them, as does a budget
                                           and elapsed + 1.25 * (time.perf_counter() - t_round) > 60 * cfg.max_minutes):  # too short
                break  # for another round like it
        if distributed:  # each rank split on its own batches: all keep the first rank's rig
            with torch.no_grad():
                for tensor in kept.state_dict().values():
                    dist.broadcast(tensor, 0)
                box = [made, recut]
                dist.broadcast_object_list(box, 0)
            made, recut = [[tuple(p) for p in pairs] for pairs in box]
        if not quiet and is_main:
            print(f"  splits (copy, source) {made or 'none'}, re-cuts {recut or 'none'}; {time.perf_counter() - t_splits:.0f} s",
                  flush=True)
        if made or recut:
            final_model = kept.state_dict()
    kept.net_a.band_in_use = True
    if final_model is not None or cfg.a_band:  # the figures of the rig kept, where they are not the last ones evaluated
        rec, _ = evaluated(kept.eval())
        events = {"final_splits": made, "final_recuts": recut, "final_rounds": rounds,
                  "split_seconds": round(time.perf_counter() - t_splits, 2)} if cfg.final_splits or cfg.final_recuts else {}
        band = {"band": cfg.a_band} if cfg.a_band else {}
        history.append({"epoch": history[-1]["epoch"] if history else 0, "step": step, **rec, **events, **band,
                        "seconds": round(seconds_before + time.perf_counter() - t_start, 2)})
        if is_main:
            write_history()
    save(step)
    if distributed:
        dist.barrier()
    return {"history": history, "run_dir": str(out_dir), "step": step, "stopped": stopped, "rig": kept}
