"""The events after training (our addition): moves on the finished rig that Network A's weights alone judge, on fresh
training characters; the boundary band's re-cut of the kept rig's weights and the colour regions' vote on them.

After training, in up to `ROUNDS` rounds (`after_training`), each on `BATCHES` fresh batches:
- `final_splits`: a dead (or weak) channel becomes the far side of the channel whose best straight cut is the most unlike
  in colour (`colour_cuts`, Otsu's between-class variance), only Network A's output row of the copy taught;
- `final_recuts`: two neighbouring channels whose boundary fell inside a part are re-cut at their colour boundary
  (`recut_candidates`); then the splits again, for a channel the re-cuts left dead.
Network B is not changed. And in eval mode the kept rig gives each pixel of a boundary between two channels to the
neighbouring channel nearest it in colour (`band_recut`, `model.RigModel.attachment_weights`), then, on an image where
no colour region holds more than two of the rig's channels (`votes`), each colour region's stray pixels to the channel at
home in that region (`region_vote`).
These read the bind image's colours: they need parts that differ in colour. On one character's file they run after the
motion event, on one sample of it (the events read only the bind image and Network A), and only where the bind image
shows that its colours name the rig's parts (`colour_names_parts`): it is painted flat, one hue a channel (a cuff or a
face puts two hues in one part, a photograph many), and no region of one colour holds more than two of the rig's channels
(a shirt spans the chest and the arms; two channels in one colour may be one part the rig cut in two, which the events
repair); there, and wherever the rig votes, Network B is refitted for the new weights. On a file of several characters they
do not run.
"""

import copy
import math
import time

import torch
import torch.nn.functional as F

from . import procedure, reseeding

BATCHES = 8  # the events judge and teach on this many batches of fresh training characters (64 in the stream)
TEACH_STEPS = 100  # teaching steps of a split's copy
ROUNDS = 5  # rounds of the events, each on fresh batches, while one changes the rig and the time budget has room for another
SPLIT_SECONDS = 10.0  # a time budget (max_minutes) ends training this much earlier with the splits on ...
RECUT_SECONDS = 20.0  # ... and this much earlier with the re-cuts on ...
ROUND_SECONDS = 15.0  # ... and this much more for each further round (the events took 15-28 s on 64 characters at 64²)
FILE_SECONDS = 20.0  # ... and on one character's file this much for its rounds on one sample (2-5 s at two threads) and
# Network B's refit for their labels after them (`FILE_B_STEPS` steps, `grouping.refit_network_b`: ~10 s)
FILE_B_STEPS = 200  # (the events left Network B's transforms for the old labels: replayed on ten parts-paint rigs, the
# held-out L2 rose 1.90 -> 2.87 x 10^-3 after them, 2.15 after this refit, lower on all ten; round 43)
BAND_PASSES = 2  # passes of band_recut in the kept rig's weights (one pass gains most; a third adds nothing)
REGION_STEP = 0.02  # a colour region joins 4-neighbour pixels of the character whose chromaticities (straight colour
# over r + g + b: hue and saturation, not the brightness a texture varies) lie this close (`colour_regions`)
REGION_SHARE = 0.01  # a colour region counts where it covers this share of the character, and a channel holds it where it
# wins this share of the character's pixels inside it (`channels_per_colour`)
NAMES_PARTS = 2  # a character's colours name the rig's parts where no colour region holds more channels than this: a
# garment covers three parts or more (a shirt: the chest and both upper arms at least), one colour for all every part, while
# two channels in one colour may be one part the rig cut in two, which the events repair (round 45: Dataset A's
# characters read with their true parts, 200 a paint: parts 199 at most 2, clothed all 3 or more, mono 9-15; 80 finished
# per-character rigs: every parts rig at most 2, every clothed rig 3-5, every mono rig 12-15)
FLAT_SHARE, FLAT = 0.65, 0.007  # ... in a character painted flat: 65 % of its pixels within this of their channel's hue
# (`hue_spread`; the share where the rigs of the two paints lay furthest apart, round 43: 0.0011-0.0048 on the 18 in the
# parts paint, 0.0103-0.0959 on the first five in the patterned paint, whose parts are of two colours, 0.013-0.101 on
# three more; 0.021-0.026 on five of the pose2sim video)
BAND_MARGIN = 3e-3  # a band pixel moves only to a channel this much nearer in colour (squared RGB) than its own (round 29)


def seconds_needed(cfg) -> float:
    """Seconds a time budget keeps for the colour events after training of a resolved `recipes.TrainConfig` (0 where they
    are off): on the stream its rounds on 64 fresh characters each, on a file (`cfg.data`, one character's poses: the
    events read one sample) `FILE_SECONDS` for them and Network B's refit after them. The motion event's, on a file, are
    `grouping.SECONDS` (`training.event_reserve`)."""
    e = cfg.events
    if not (e.splits or e.recuts):
        return 0.0
    if cfg.data:
        return FILE_SECONDS
    return SPLIT_SECONDS * bool(e.splits) + RECUT_SECONDS * bool(e.recuts) + ROUND_SECONDS * (ROUNDS - 1)


def after_training(rig, cfg, batch_stack, first: int, time_left=None, say=None) -> dict:
    """The events after training on `rig` (the rig a run keeps, changed in place) with `cfg.events` of a resolved
    `recipes.TrainConfig`. `batch_stack(k)` gives training batch k as an input stack `(B, n+1, C, S, S)`; the rounds read
    batches `first`, `first + 1`, ... (ones the run has not drawn). `time_left()`: seconds left of the budget (None: no
    budget); a round that changed nothing ends them, as does a budget too short for another round like the last.
    `say(text)` reports progress. Returns `{"final_splits": pairs, "final_recuts": pairs, "final_rounds": rounds}`."""
    e, share = cfg.events, cfg.reseed.share
    made, recut, rounds = [], [], 0

    def splits(stacks, seed):
        return final_splits(rig, stacks, e.splits, share, TEACH_STEPS, seed=seed, merge_ratio=e.merge_ratio,
                            dead_share=e.weak_share) if e.splits else []

    for rnd in range(ROUNDS):
        t_round = time.perf_counter()
        stacks = batch_stack(first + BATCHES * rnd)
        if torch.equal(stacks[:, 0], stacks[:1, 0].expand_as(stacks[:, 0])):  # one character's poses: the events read only
            stacks = stacks[:1]  # the bind image and Network A, so one sample is all of them (the same means, 1/64 the time)
        else:
            stacks = torch.cat([stacks] + [batch_stack(first + BATCHES * rnd + k) for k in range(1, BATCHES)])
        if say is not None:
            say(f"events after training, round {rnd + 1}, on {len(stacks)} fresh characters (splits {e.splits}, "
                f"re-cuts {e.recuts}) ...")
        seed = cfg.seed * 7919 + first + 2 * rnd
        made_r = splits(stacks, seed)
        recut_r = final_recuts(rig, stacks, e.recuts, share) if e.recuts else []
        if recut_r:  # a channel the re-cuts left dead splits too
            made_r += splits(stacks, seed + 1)
        made, recut, rounds = made + made_r, recut + recut_r, rounds + 1
        if not (made_r or recut_r) or (time_left is not None and time_left() < 1.25 * (time.perf_counter() - t_round)):
            break
    return {"final_splits": made, "final_recuts": recut, "final_rounds": rounds}


def _channel_medians(values: torch.Tensor, lab: torch.Tensor, m: int) -> torch.Tensor:
    """Each channel's (lower) median of per-pixel `values (B, K, S, S)` over its pixels of `lab (B, S, S)` (-1: none) ->
    `(B, m, K)` (inf for a channel without pixels). The pixels are sorted by value, then stably by label: each channel's
    values form one sorted run, its median the middle of the run (two sorts of S·S, not one of m·S·S)."""
    B, K = values.shape[:2]
    v, key = values.flatten(2), lab.flatten(1).clamp_min(-1) + 1  # (B, K, N), (B, N): 0 for no channel
    by_value = v.sort(2)  # (B, K, N)
    keys = key[:, None].expand(-1, K, -1).gather(2, by_value.indices)  # (B, K, N) each sorted value's label
    runs = by_value.values.gather(2, keys.sort(dim=2, stable=True).indices)  # (B, K, N) grouped by label, sorted within
    counts = F.one_hot(key, m + 1).sum(1)[:, 1:]  # (B, m) pixels per channel
    start = counts.cumsum(1) - counts + (key == 0).sum(1, keepdim=True)  # (B, m) where each channel's run begins
    middle = (start + (counts - 1).clamp_min(0) // 2).clamp_max(v.shape[2] - 1)  # (B, m)
    median = runs.gather(2, middle[:, None].expand(-1, K, -1)).transpose(1, 2)  # (B, m, K)
    return torch.where(counts[..., None] > 0, median, math.inf)


def _colours_inside(bind: torch.Tensor) -> tuple:
    """Bind images `(B, 4, S, S)` premultiplied (or opaque RGB `(B, 3, S, S)`) -> `(colour (B, 3, S, S)` straight,
    `inside (B, S, S)` the character's pixels: alpha over 0.5, all of an opaque image)."""
    if bind.shape[1] == 4:
        return procedure.straight_colours(bind), bind[:, 3] > 0.5
    return bind[:, :3], torch.ones_like(bind[:, 0], dtype=torch.bool)


def _labelled_colours(bind: torch.Tensor, weights: torch.Tensor) -> tuple:
    """`(lab (B, S, S)` the labels inside the character and -1 outside, `colour (B, 3, S, S)` straight)."""
    colour, inside = _colours_inside(bind)
    return torch.where(inside, procedure.labels(weights), -1), colour


def colour_regions(bind: torch.Tensor, step: float = REGION_STEP) -> torch.Tensor:
    """The bind image's regions of one colour: the connected sets of 4-neighbour pixels inside the character whose
    chromaticities (straight colour over r + g + b, so that a texture's or shading's brightness does not cut a part) differ
    by at most `step`. bind `(B, 4, S, S)` premultiplied (or opaque RGB) -> region ids `(B, S, S)` (the smallest pixel index
    of each region, -1 outside the character)."""
    colour, inside = _colours_inside(bind)  # (B, 3, S, S), (B, S, S)
    chroma = colour / colour.sum(1, keepdim=True).clamp_min(1e-3)  # (B, 3, S, S)
    B, _, S, W = chroma.shape
    outside = S * W
    ids = torch.where(inside, torch.arange(outside, device=bind.device).view(1, S, W), outside)  # (B, S, W)
    right = inside[:, :, 1:] & inside[:, :, :-1] & ((chroma[..., 1:] - chroma[..., :-1]).norm(dim=1) <= step)  # (B, S, W-1)
    down = inside[:, 1:] & inside[:, :-1] & ((chroma[:, :, 1:] - chroma[:, :, :-1]).norm(dim=1) <= step)  # (B, S-1, W)
    while True:  # each joined pair takes the smaller id, then each pixel its id's id (pointer jumping), until nothing moves
        new = ids.clone()
        new[:, :, 1:] = torch.where(right, torch.minimum(new[:, :, 1:], ids[:, :, :-1]), new[:, :, 1:])
        new[:, :, :-1] = torch.where(right, torch.minimum(new[:, :, :-1], ids[:, :, 1:]), new[:, :, :-1])
        new[:, 1:] = torch.where(down, torch.minimum(new[:, 1:], ids[:, :-1]), new[:, 1:])
        new[:, :-1] = torch.where(down, torch.minimum(new[:, :-1], ids[:, 1:]), new[:, :-1])
        flat = new.flatten(1)  # (B, S·W)
        new = torch.minimum(flat, torch.cat([flat, flat.new_full((B, 1), outside)], 1).gather(1, flat)).view(B, S, W)
        if torch.equal(new, ids):
            return torch.where(inside, ids, -1)
        ids = new


def _region_counts(bind: torch.Tensor, weights: torch.Tensor, share: float) -> tuple:
    """`(region (B, S·S)` colour region ids (-1 outside), `lab (B, S·S)` the weights' labels, `counts (B, S·S, m)` pixels of
    each channel in each region, `big (B, S·S)` the regions that cover `share` of the character, `least (B, 1)` that many
    pixels)."""
    B, m, S, W = weights.shape
    region = colour_regions(bind).flatten(1)  # (B, S·W)
    lab = procedure.labels(weights).flatten(1)  # (B, S·W)
    inside = region >= 0
    cell = ((torch.arange(B, device=lab.device)[:, None] * (S * W) + region.clamp_min(0)) * m + lab)[inside]
    counts = torch.bincount(cell, minlength=B * S * W * m).view(B, S * W, m)
    least = share * inside.sum(1, keepdim=True)  # (B, 1)
    return region, lab, counts, counts.sum(2) >= least, least


def _most_held(counts: torch.Tensor, big: torch.Tensor, least: torch.Tensor) -> torch.Tensor:
    """The most channels one big region holds, a channel holding it where it wins `least` of its pixels -> `(B,)`."""
    return torch.where(big, (counts >= least[..., None]).sum(2), 0).amax(1)


def channels_per_colour(bind: torch.Tensor, weights: torch.Tensor, share: float = REGION_SHARE) -> torch.Tensor:
    """The most channels of `weights` that one colour region of the bind image holds (`colour_regions`; a region that
    covers `share` of the character, a channel that wins `share` of the character's pixels inside it): 1 where each part
    is its own colour and the rig found them, 2 where the rig cut one part in two, 3 or more where one colour spans three
    parts or more (a shirt over the chest and arms, one colour for all). bind `(B, 4, S, S)` premultiplied (or opaque RGB),
    weights `(B, m, S, S)` -> `(B,)` long."""
    _, _, counts, big, least = _region_counts(bind, weights, share)
    return _most_held(counts, big, least)


def hue_spread(bind: torch.Tensor, weights: torch.Tensor, share: float = FLAT_SHARE) -> torch.Tensor:
    """How far each character is from flat paint, one hue a channel: the distance from its channel's median chromaticity
    (the straight colour over r + g + b: the hue and saturation, not the brightness) that `share` of the character's pixels
    stay within. A part painted one colour whose brightness a texture or shading varies keeps it near 0; a part of two
    colours (a cuff, a face) or a photograph's pixels raise it. bind `(B, 4, S, S)` premultiplied (or opaque RGB), weights
    `(B, m, S, S)` -> `(B,)`."""
    m = weights.shape[1]
    lab, colour = _labelled_colours(bind, weights)  # (B, S, S), (B, 3, S, S)
    chroma = colour / colour.sum(1, keepdim=True).clamp_min(1e-3)  # (B, 3, S, S)
    median = _channel_medians(chroma, lab, m)  # (B, m, 3)
    own = torch.gather(median, 1, lab.clamp_min(0).flatten(1)[..., None].expand(-1, -1, 3))  # (B, S·S, 3)
    off = (chroma.flatten(2).transpose(1, 2) - own).norm(dim=-1).masked_fill(lab.flatten(1) < 0, math.nan)  # (B, S·S)
    return off.nanquantile(share, dim=1)


def votes(bind: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Where the kept rig votes its weights by colour region (`region_vote`): no colour region of the bind image holds more
    than `NAMES_PARTS` of the weights' channels (`channels_per_colour`; a shirt over the chest and the arms, one colour for
    all, a photograph's background do). The paint need not be flat, as the colour events need: a part of two hues is two
    regions, and the vote moves pixels only into a channel's home region. bind `(B, 4, S, S)`, weights `(B, m, S, S)` ->
    `(B,)` bool."""
    return channels_per_colour(bind, weights) <= NAMES_PARTS


def region_vote(bind: torch.Tensor, weights: torch.Tensor, share: float = REGION_SHARE, gated: bool = False) -> torch.Tensor:
    """The weights' stray pixels given to the channel at home in their colour region (our addition): each channel's home is
    the colour region (`colour_regions`, one that covers `share` of the character) of which it holds the largest share; in
    each region, a pixel of a channel not at home there goes to the region's largest channel at home there, where it has one
    (the pixel's weights of the two channels trade places, as in `band_recut`). Two channels at home in one region (a part
    the rig cut in two, two parts of one colour) keep their pixels, and a region no channel calls home keeps its labels.
    Why: where two neighbouring parts differ little in colour, a rig's boundary between them can stop short of their colour
    boundary, a channel reaching into its neighbour's region; the band's re-cut moves only the pixels along the boundary.
    The kept rig votes where `votes` says (`gated`: only those characters, from the same counts). bind `(B, 4, S, S)`
    premultiplied (or opaque RGB),
    weights `(B, m, S, S)` -> weights of the same shape."""
    B, m, S, W = weights.shape
    R = S * W
    region, lab, counts, big, least = _region_counts(bind, weights, share)  # (B, R) ids and labels, (B, R, m), (B, R), (B, 1)
    counts = counts.to(weights.dtype)
    inside = region >= 0
    batch = torch.arange(B, device=lab.device)[:, None]  # (B, 1)
    held = torch.where(big[..., None], counts / counts.sum(2, keepdim=True).clamp_min(1), 0)  # (B, R, m) each region's share
    home = held.argmax(1)  # (B, m) each channel's home region
    at_home = (torch.arange(R, device=lab.device)[None, :, None] == home[:, None]) & (held > 0)  # (B, R, m)
    target = torch.where(at_home, counts, -1).argmax(2)  # (B, R) the region's largest channel at home there
    r = region.clamp_min(0)
    move = inside & at_home.any(2).gather(1, r) & ~at_home[batch, r, lab]  # (B, S·W)
    if gated:
        move &= (_most_held(counts, big, least) <= NAMES_PARTS)[:, None]
    to = target.gather(1, r)  # (B, S·W)
    flat = weights.flatten(2)  # (B, m, S·W)
    w_own, w_to = flat.gather(1, lab[:, None]), flat.gather(1, to[:, None])  # (B, 1, S·W)
    swapped = flat.scatter(1, lab[:, None], w_to).scatter(1, to[:, None], w_own)
    return torch.where(move[:, None], swapped, flat).view(B, m, S, W)


def colour_names_parts(bind: torch.Tensor, weights: torch.Tensor) -> dict:
    """Whether each character's bind image shows that its colours name the parts of its weights, which the colour events
    assume: it is painted flat (`hue_spread` at most `FLAT`) and no colour region holds more than `NAMES_PARTS` channels
    (`channels_per_colour`). bind `(B, 4, S, S)`, weights `(B, m, S, S)` -> `{"channels_per_colour": (B,), "hue_spread":
    (B,), "names_parts": (B,) bool}`."""
    per, spread = channels_per_colour(bind, weights), hue_spread(bind, weights)
    return {"channels_per_colour": per, "hue_spread": spread, "names_parts": (per <= NAMES_PARTS) & (spread <= FLAT)}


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
        sel, along = reseeding.principal_axis(weights, fg, j, lab)  # (B, S, S) the region, (B, S, S) distance past its centroid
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


def won_shares(rig, stacks: torch.Tensor) -> tuple:
    """Network A's weights of the bind images of `stacks` `(N, m, S, S)` (no gradients) and each channel's share of the pixels it
    wins `(m,)` (`reseeding.channel_shares`). The events after training judge by these alone: Network B and the renderer are
    not run (they were 30 % of the events' time)."""
    with torch.no_grad():
        a = rig.net_a(stacks[:, 0])
    weights = a[0] if isinstance(a, tuple) else a
    return weights, reseeding.channel_shares(weights, procedure.bind_foreground(stacks)).cpu()


def final_splits(rig, stacks: torch.Tensor, events: int, min_share: float = 0.01, teach_steps: int = 10, seed: int = 0,
                 merge_ratio: float = 0.0, dead_share: float | None = None) -> list:
    """Split events on a trained rig: up to `events` times, a dead channel (winning less than `min_share` of the pixels of
    `stacks`, fresh training stacks `(N, 1+n, C, S, S)`) is re-seeded as a copy of the live channel whose best cut is the
    most unlike in colour (`colour_cuts`), and taught the far side of that cut on each character (`reseeding.teach_split`:
    only the copy's row of Network A's output layer learns, on every pixel of the character; the pixels outside the
    source's region are taught to keep their labels — a weak or freed channel's own old pixels to go to the channel next
    in line there —, so that the copy does not rise above other channels). Network B's rows of the copy are the source's,
    exactly, so the copy moves with it. No other training follows: the weights separate the parts, the reconstruction
    stays about what it was. An event after which the copy or its source wins less than `min_share` is undone, and that
    source is not split again.
    With `merge_ratio` > 0, an event with no dead (or weak) channel frees one first: of the two neighbouring channels
    whose union is the most of one colour (two channels sharing one part), the smaller, where the best cut's contrast is
    at least `merge_ratio` times that union's; the freed channel is a live one, so the event is judged as a weak
    channel's is, below. With `dead_share` above `min_share` (below it, or None, means `min_share`) a *weak* channel,
    winning less than `dead_share`, is re-seeded too (one of two channels sharing a thigh, or scattered bits of several
    parts), but such an event is kept only if the within-class colour spread of the labels inside the character falls
    (`_colour_spread` over all channels): re-seeding a small part's own channel would fuse the part into its neighbour. A
    channel made or split by a kept event is not weak again. Stops when no channel is dead or weak (and none is freed).
    Returns the `(dead, source)` pairs kept."""
    fg = procedure.bind_foreground(stacks)
    made, failed, merges_failed, was = [], [], set(), rig.training
    dead_share = max(min_share, dead_share or 0.0)
    rig.eval()
    weights, share = won_shares(rig, stacks)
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
        pairs = reseeding.reseed_dead_channels(rig, None, share_d, contrast.cpu(), dead_share, max_new=1, noise=0.0, seed=seed + event,
                                               freed=freed)
        if not pairs or contrast[pairs[0][1]] < 0:
            rig.load_state_dict(before)
            break
        copies = [d for d, _ in pairs]
        with torch.no_grad():
            target, where = reseeding.split_targets(weights, fg, pairs, cuts={d: at[:, k] for d, k in pairs})
            # a copy's own old pixels (a weak or freed channel's) go to the channel next in line there: its row is its source's now
            gone = torch.tensor(copies, device=weights.device)
            next_best = procedure.labels(weights.index_fill(1, gone, 0.0))  # (N, S, S)
            target = torch.where(~where & torch.isin(target, gone), next_best, target)
        with torch.enable_grad():
            reseeding.teach_split(rig.net_a, stacks[:, 0], target, inside, copies, teach_steps)
        after, share_after = won_shares(rig, stacks)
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
    """Re-cuts of two neighbouring live channels: their union (channel j's pixels given to i)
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
        cut, mask = reseeding.split_targets(merged, fg, [(j, i)], cuts={j: at[:, i]})  # (B, S, S): its far side j, the near side i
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


def final_recuts(rig, stacks: torch.Tensor, events: int, min_share: float = 0.01, teach_steps: int = 30, ratio: float = 0.9,
                 min_change: float = 0.02, min_gain: float = 0.02) -> list:
    """Boundary events on a trained rig, after `final_splits`: up to `events` times, the pair of
    neighbouring channels whose re-cut at their colour boundary (`recut_candidates`) leaves them the most of one colour each —
    their colour spread falls below `ratio` of what it was, and at least `min_change` of the pair's pixels change channel — is
    re-cut: both channels' rows of Network A's output layer learn the re-cut labels (`reseeding.teach_split`, on every pixel of the
    character, so that the two do not take other channels' pixels). Network B is not changed. The event is undone (and the pair not
    tried again) if either channel then wins less than `min_share` of the pixels of `stacks` (fresh training stacks
    `(N, 1+n, C, S, S)`), or if Network A's argmax agrees with the re-cut labels on less than `min_gain` more of the pair's pixels
    than before (the output layer cannot draw that boundary). Returns the `(i, j)` pairs re-cut."""
    inside = procedure.bind_foreground(stacks)[:, 0] > 0.5  # (N, S, S)
    made, tried, was = [], set(), rig.training
    rig.eval()
    weights, share = won_shares(rig, stacks)  # (N, m, S, S), (m,)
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
            reseeding.teach_split(rig.net_a, stacks[:, 0], target, inside, [i, j], teach_steps)
        after, share_after = won_shares(rig, stacks)
        agree = [float((labels == target)[region].float().mean()) for labels in (lab, procedure.labels(after))]
        if share_after[i] < min_share or share_after[j] < min_share or agree[1] - agree[0] < min_gain:
            rig.load_state_dict(before)
            continue
        made.append((i, j))
        weights, share = after, share_after
    rig.train(was)
    return made


def band_recut(bind: torch.Tensor, weights: torch.Tensor, radius: int = 4, passes: int = BAND_PASSES) -> torch.Tensor:
    """The weights' boundary band re-cut by colour (our addition), the last step of the kept rig's weights.

    `bind (B, C, S, S)` (RGBA premultiplied, or opaque RGB), `weights (B, m, S, S)` -> weights of the same shape. A *band*
    pixel is one of the character whose 3x3 neighbourhood holds another channel's pixels (argmax labels). It goes to the
    channel, of those in that neighbourhood, that has the pixel nearest to it in colour among its *inside* (not band) pixels
    within `radius`, where that pixel is nearer than any of its own channel's by `BAND_MARGIN`: the pixel's weights of the two
    channels trade places (the partition of unity and the soft values stay). A pixel stays where the colours tie (two
    channels on one garment, or on a character of one colour: no colour boundary to move to) and where its own channel has
    no inside pixel within `radius` (a thin channel, all band, keeps its pixels). `passes` times, each on the labels the
    last one left. Why: the superpixels
    that Network A pools over merge the antialiased pixels along a boundary into one side or the other, and 86-91 % of a
    good rig's wrong pixels touch a boundary; an antialiased pixel is a blend of the two parts' colours, nearer
    to the part that covers more of it, which is the part it is labelled with."""
    B, m, S, W = weights.shape
    if bind.shape[0] != B or bind.shape[-2:] != weights.shape[-2:]:
        raise ValueError(f"bind {tuple(bind.shape)} and weights {tuple(weights.shape)} must agree in batch and size")
    if radius < 1 or passes < 0:
        raise ValueError(f"radius must be >= 1 and passes >= 0, got {radius}, {passes}")
    colour, inside_char = _colours_inside(bind)  # (B, 3, S, W), (B, S, W)
    r, inf = radius, torch.tensor(float("inf"), dtype=colour.dtype, device=colour.device)
    colour_p = F.pad(colour, (r, r, r, r))  # (B, 3, S+2r, W+2r)
    for _ in range(passes):
        lab = procedure.labels(weights)  # (B, S, W)
        onehot = F.one_hot(lab, m).permute(0, 3, 1, 2).to(colour.dtype) * inside_char[:, None]  # (B, m, S, W)
        near = F.max_pool2d(onehot, 3, 1, 1) > 0  # (B, m, S, W) the channels in each 3x3 neighbourhood
        band = inside_char & (near.sum(1) > 1)  # (B, S, W)
        inner = torch.where(inside_char & ~band, lab, m)  # (B, S, W) label of each inside pixel; m: none
        inner_p = F.pad(inner[:, None].float(), (r, r, r, r), value=m)[:, 0].long()  # (B, S+2r, W+2r)
        dist = torch.full((B, m + 1, S, W), float("inf"), dtype=colour.dtype, device=colour.device)
        for dy in range(2 * r + 1):  # a short loop over the window's offsets: (2r+1)² batched steps
            for dx in range(2 * r + 1):
                d = (colour_p[:, :, dy:dy + S, dx:dx + W] - colour).square().sum(1)  # (B, S, W)
                dist.scatter_reduce_(1, inner_p[:, None, dy:dy + S, dx:dx + W], d[:, None], "amin")
        dist = torch.where(near, dist[:, :m], inf)  # (B, m, S, W) only channels next to the pixel
        best_d, best = dist.min(1)  # (B, S, W)
        own_d = dist.gather(1, lab[:, None])[:, 0]  # (B, S, W) the own channel's nearest colour (inf: none near)
        move = band & torch.isfinite(own_d) & (best_d + BAND_MARGIN < own_d)  # (B, S, W) only where the colour tells
        if not move.any():
            break
        w_own, w_best = weights.gather(1, lab[:, None]), weights.gather(1, best[:, None])  # (B, 1, S, W)
        swapped = weights.scatter(1, lab[:, None], w_best).scatter(1, best[:, None], w_own)
        weights = torch.where(move[:, None], swapped, weights)
    return weights
