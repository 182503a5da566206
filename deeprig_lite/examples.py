"""Tiny hand-made rigs for teaching and tests: a limb of rigid segments with hard or smooth weights.

Not Dataset A (see `characters`): one horizontal limb of `parts` segments, each a capsule, chained
left to right (segment j's parent is j-1), premultiplied RGBA with a smooth colour ramp.
"""

import numpy as np
import torch

from . import transforms
from .skeleton import Skeleton


def limb(S: int = 64, parts: int = 2, width: float = 10.0, smooth: float | None = None, margin: float = 6.0):
    """A horizontal limb across an S x S image, split into `parts` equal segments.

    Returns `(bind (1, 4, S, S), weights (1, parts, S, S), skeleton)`: premultiplied RGBA, weights
    one-hot by segment (or a logistic blend across each joint over `smooth` px), and the chain
    skeleton whose joint j sits at the left end of segment j.
    """
    if parts < 1:
        raise ValueError(f"parts must be >= 1, got {parts}")
    if S < 16:
        raise ValueError(f"S must be >= 16, got {S}")
    xy = transforms.pixel_grid(S, S)
    x, y = xy[..., 0], xy[..., 1]
    cy, x0, x1 = (S - 1) / 2, margin, S - 1 - margin
    r = width / 2
    # capsule: distance to the segment [x0, x1] on the line y = cy, anti-aliased over one pixel
    dist = torch.sqrt((x - x.clamp(x0 + r, x1 - r)) ** 2 + (y - cy) ** 2)
    alpha = (r - dist + 0.5).clamp(0, 1)
    rgb = torch.stack([0.25 + 0.6 * x / S, 0.3 + 0.5 * y / S, 0.8 - 0.5 * x / S])
    bind = torch.cat([rgb * alpha, alpha[None]])[None]  # (1, 4, S, S)
    cuts = np.linspace(x0, x1, parts + 1)  # joint j at cuts[j]
    if smooth:
        steps = [torch.sigmoid((x - c) / smooth) for c in cuts[1:-1]]
    else:
        steps = [(x >= c).float() for c in cuts[1:-1]]
    cum = [torch.ones_like(x)] + steps + [torch.zeros_like(x)]  # P(x beyond joint j)
    weights = torch.stack([cum[j] - cum[j + 1] for j in range(parts)])[None]  # (1, parts, S, S)
    joints = np.stack([cuts[:-1], np.full(parts, cy)], -1)
    skel = Skeleton(parents=np.arange(parts) - 1, joints=joints, names=[f"segment{j}" for j in range(parts)])
    return bind, weights, skel
