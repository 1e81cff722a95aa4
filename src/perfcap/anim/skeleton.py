"""Skeletons and forward kinematics, batched over any leading axes (frames, clips, batches).

A skeleton is joint names, parent indices (``-1`` for a root, parents before children) and rest
offsets ``[joints, 3]`` in the skeleton's units (cm for the Bandai data). Poses are local rotations
``[..., joints, 3, 3]`` and local positions ``[..., joints, 3]`` (the offset, or the translation
channels where a joint has them). FK works on numpy arrays and torch tensors alike.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from perfcap.errors import PerfcapError


@dataclass
class Skeleton:
    names: list[str]
    parents: np.ndarray  # [joints] int, -1 for roots
    offsets: np.ndarray  # [joints, 3] rest offset from the parent, in the parent's frame
    end_sites: dict[int, np.ndarray] = field(default_factory=dict)  # joint -> end offset [3]

    def __post_init__(self) -> None:
        self.parents = np.asarray(self.parents, dtype=np.int64)
        self.offsets = np.asarray(self.offsets, dtype=np.float64)
        for j, p in enumerate(self.parents):
            if p >= j:
                raise ValueError(f"joint {self.names[j]}: parent {p} must come before it")

    @property
    def num_joints(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise PerfcapError(f"unknown joint {name!r}; the skeleton has: {', '.join(self.names)}") from None

    def children(self, j: int) -> list[int]:
        return [int(c) for c in np.nonzero(self.parents == j)[0]]

    def descendants(self, j: int) -> list[int]:
        """``j`` and every joint below it, in skeleton order (parents come before their children)."""
        below = {j}
        for k in range(j + 1, self.num_joints):
            if self.parents[k] in below:
                below.add(k)
        return sorted(below)

    def bone_lengths(self) -> np.ndarray:
        """``[joints]`` length of each joint's offset from its parent (0 for roots)."""
        return np.linalg.norm(self.offsets, axis=-1)


def _stack(xs: list, axis: int):
    return torch.stack(xs, dim=axis) if isinstance(xs[0], torch.Tensor) else np.stack(xs, axis=axis)


def fk(local_rot, local_pos, parents: np.ndarray):
    """Forward kinematics.

    ``local_rot``: ``[..., joints, 3, 3]``; ``local_pos``: ``[..., joints, 3]``; ``parents``: ``[joints]``.
    Returns global rotations ``[..., joints, 3, 3]`` and global positions ``[..., joints, 3]``.
    """
    g_rot: list = []
    g_pos: list = []
    for j, p in enumerate(parents):
        r, t = local_rot[..., j, :, :], local_pos[..., j, :]
        if p < 0:
            g_rot.append(r)
            g_pos.append(t)
        else:
            g_rot.append(g_rot[p] @ r)
            g_pos.append((g_rot[p] @ t[..., None])[..., 0] + g_pos[p])
    return _stack(g_rot, -3), _stack(g_pos, -2)


def local_positions(offsets: np.ndarray, root_pos: np.ndarray, root_joint: int) -> np.ndarray:
    """``[F, J, 3]`` local joint positions of a fixed-bone skeleton: its ``offsets [J, 3]`` in every frame,
    the root joint's replaced by ``root_pos [F, 3]`` (cm)."""
    lp = np.broadcast_to(offsets, root_pos.shape[:1] + offsets.shape).copy()
    lp[:, root_joint] = root_pos
    return lp


def global_to_local(global_rot, global_pos, parents: np.ndarray):
    """Inverse of :func:`fk`: local rotations and positions from global ones (numpy or torch)."""
    tr = (lambda m: m.transpose(-1, -2)) if isinstance(global_rot, torch.Tensor) else (lambda m: np.swapaxes(m, -1, -2))
    l_rot, l_pos = [], []
    for j, p in enumerate(parents):
        r, t = global_rot[..., j, :, :], global_pos[..., j, :]
        if p < 0:
            l_rot.append(r)
            l_pos.append(t)
        else:
            pinv = tr(global_rot[..., p, :, :])
            l_rot.append(pinv @ r)
            l_pos.append((pinv @ (t - global_pos[..., p, :])[..., None])[..., 0])
    return _stack(l_rot, -3), _stack(l_pos, -2)
