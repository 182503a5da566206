"""Skeletons and forward kinematics (thesis §4.3, ref. [15]): local joint rotations -> world transforms.

A skeleton is a `parents` array (`parents[j]` is the parent of joint j, -1 for the root, parents
listed before their children) and one pivot per joint in bind-pose pixel coordinates, `joints (P, 2)`.
Joint j's local transform rotates about its own pivot; its world transform is its parent's world
transform composed with that: `W_j = W_parent(j) ∘ Rot(θ_j, about pivot_j)`, and the root also
carries a translation. `W_j` maps bind-pose pixels of part j to posed pixels (see `transforms`).
"""

from dataclasses import dataclass, field

import numpy as np
import torch

from . import transforms


def check_parents(parents) -> np.ndarray:
    """Validate a parents array and return it as int64 numpy: one root (-1) first, parents before children."""
    p = np.asarray(parents)
    if p.ndim != 1 or p.size == 0:
        raise ValueError(f"parents must be a non-empty 1-D array, got shape {p.shape}")
    if not np.issubdtype(p.dtype, np.integer):
        raise ValueError(f"parents must be integers, got dtype {p.dtype}")
    p = p.astype(np.int64)
    if p[0] != -1:
        raise ValueError(f"parents[0] must be -1 (the root), got {p[0]}")
    for j in range(1, p.size):
        if not 0 <= p[j] < j:
            raise ValueError(
                f"parents[{j}] = {p[j]}: every joint after the root needs a parent listed before it (0 <= parent < {j})"
            )
    return p


@dataclass
class Skeleton:
    """A hierarchy of joints: `parents (P,)`, bind-pose pivots `joints (P, 2)` in pixels, optional names."""

    parents: np.ndarray  # (P,) int, -1 for the root, parents before children
    joints: np.ndarray  # (P, 2) float pixel (x, y) of each joint's pivot in the bind pose
    names: list = field(default_factory=list)  # P strings, or empty

    def __post_init__(self):
        self.parents = check_parents(self.parents)
        self.joints = np.asarray(self.joints, dtype=np.float32)
        if self.joints.shape != (self.parents.size, 2):
            raise ValueError(f"joints must have shape ({self.parents.size}, 2), got {self.joints.shape}")
        if self.names and len(self.names) != self.parents.size:
            raise ValueError(f"names has {len(self.names)} entries, parents has {self.parents.size}")
        self.names = list(self.names) or [f"joint{j}" for j in range(self.parents.size)]

    @property
    def P(self) -> int:
        return int(self.parents.size)

    def children(self, j: int) -> list[int]:
        return [int(c) for c in np.nonzero(self.parents == j)[0]]

    def descendants(self, j: int) -> list[int]:
        """All joints below j (not j itself), in order."""
        out, stack = [], self.children(j)
        while stack:
            c = stack.pop(0)
            out.append(c)
            stack.extend(self.children(c))
        return sorted(out)

    def pose(self, angles, root_translation=None) -> torch.Tensor:
        """World transforms for local `angles (..., P)` (radians): see `forward_kinematics`."""
        angles = torch.as_tensor(angles, dtype=torch.float32)
        return forward_kinematics(angles, torch.as_tensor(self.joints), self.parents, root_translation)


def forward_kinematics(
    angles: torch.Tensor, joints: torch.Tensor, parents, root_translation: torch.Tensor | None = None
) -> torch.Tensor:
    """Forward kinematics: local rotations -> world rigid transforms.

    angles: `(..., P)` local rotation of each joint about its pivot (radians).
    joints: `(..., P, 2)` bind-pose pivots in pixels (broadcast against `angles`' batch).
    parents: `(P,)` parents array (see `check_parents`).
    root_translation: optional `(..., 2)` pixel translation applied to the whole figure.
    Returns `(..., P, 2, 3)` world transforms (bind pixels -> posed pixels).

    With zero angles and no translation every world transform is the identity (the bind pose).
    A short loop over the P joints: the hierarchy is sequential by nature and P is small.
    """
    parents = check_parents(parents)
    P = parents.size
    if angles.shape[-1] != P:
        raise ValueError(f"angles must have shape (..., {P}) for {P} joints, got {tuple(angles.shape)}")
    if joints.shape[-2:] != (P, 2):
        raise ValueError(f"joints must have shape (..., {P}, 2), got {tuple(joints.shape)}")
    if not torch.isfinite(angles).all():
        raise ValueError("angles contain non-finite values")
    joints = joints.to(angles.dtype)
    batch = torch.broadcast_shapes(angles.shape[:-1], joints.shape[:-2])
    angles = angles.expand(*batch, P)
    joints = joints.expand(*batch, P, 2)
    local = transforms.rotation_about(angles, joints)  # (..., P, 2, 3)
    world: list[torch.Tensor] = []
    for j in range(P):
        if parents[j] < 0:
            Wj = local[..., j, :, :]
            if root_translation is not None:
                rt = torch.as_tensor(root_translation, dtype=angles.dtype)
                Wj = torch.cat([Wj[..., :2], (Wj[..., 2] + rt).unsqueeze(-1)], dim=-1)
        else:
            Wj = transforms.compose(world[parents[j]], local[..., j, :, :])
        world.append(Wj)
    return torch.stack(world, dim=-3)  # (..., P, 2, 3)


def world_joint_positions(world: torch.Tensor, joints: torch.Tensor) -> torch.Tensor:
    """Posed pivot positions: apply each joint's world transform to its bind pivot. `(..., P, 2)`."""
    return transforms.apply(world, joints.unsqueeze(-2)).squeeze(-2)
