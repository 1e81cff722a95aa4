"""Marker synthesis ``X = LBS(Y, Z)``, marker-configuration sampling and actor-proportion sampling.

LBS: a marker is the skin-weighted sum of its offsets carried by its joints,
``x_m = sum_k w_mk (R_{j_mk} o_mk + p_{j_mk})``. Works on numpy arrays and torch tensors alike,
batched over any leading axes.

Marker configuration ``Z ~ N(mu, Sigma)`` (per sample): ``mu`` is the layout's offsets. ``Sigma`` is
built from three independent parts, so the offsets of different markers are correlated the way they are
between real actors and capture days:

1. *build*: all offsets scale with one factor ``g ~ N(1, sigma_build)`` (a broader or slimmer actor moves
   every marker away from or toward its bone together);
2. *segment slide*: all markers on one segment share a shift ``N(0, sigma_segment^2 I)`` (a suit part
   or strap sitting higher or lower), so markers on the same segment move together;
3. *placement*: each marker gets its own ``N(0, sigma_marker^2 I)`` (where the technician put it).

Since (1) multiplies ``mu``, the covariance is ``sigma_build^2 mu mu^T + sigma_segment^2 S + sigma_marker^2 I``
with ``S`` the same-segment indicator: a proper Gaussian with correlated components.

Proportions: per-sample bone scales ``s_j = height * (1 + limb_group noise)``, symmetric left/right,
applied to the skeleton offsets (and the root height), so the network sees actors of other sizes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from perfcap.anim.skeleton import Skeleton
from perfcap.body.layout import Layout


def lbs(global_rot, global_pos, joints: np.ndarray, weights, offsets):
    """Linear blend skinning of markers.

    ``global_rot``: ``[..., J, 3, 3]``; ``global_pos``: ``[..., J, 3]`` (cm); ``joints``: ``[M, K]`` int;
    ``weights``: ``[M, K]`` (or ``[..., M, K]``); ``offsets``: ``[M, K, 3]`` or ``[..., M, K, 3]`` cm.
    Returns marker positions ``[..., M, 3]`` in cm.
    """
    r = global_rot[..., joints, :, :]  # [..., M, K, 3, 3]
    p = global_pos[..., joints, :]  # [..., M, K, 3]
    x = (r @ offsets[..., None])[..., 0] + p
    return (weights[..., None] * x).sum(-2)


def lbs_layout(global_rot, global_pos, layout: Layout, offsets=None):
    """:func:`lbs` with a layout's indices and weights; ``offsets`` defaults to the layout's mean."""
    w, o = layout.weights, layout.offsets if offsets is None else offsets
    if isinstance(global_rot, torch.Tensor):
        w = torch.as_tensor(w, dtype=global_rot.dtype)
        o = torch.as_tensor(o, dtype=global_rot.dtype)
    return lbs(global_rot, global_pos, layout.joints, w, o)


# ---------------------------------------------------------------- segments

# Joints that move as one rigid part for marker sliding and proportion groups.
SEGMENT_OF_JOINT = {
    "joint_Root": "root", "Hips": "pelvis", "Spine": "torso", "Chest": "torso", "Neck": "head", "Head": "head",
    "Shoulder_L": "torso", "Shoulder_R": "torso", "UpperArm_L": "upperarm_L", "UpperArm_R": "upperarm_R",
    "LowerArm_L": "forearm_L", "LowerArm_R": "forearm_R", "Hand_L": "hand_L", "Hand_R": "hand_R",
    "UpperLeg_L": "thigh_L", "UpperLeg_R": "thigh_R", "LowerLeg_L": "shank_L", "LowerLeg_R": "shank_R",
    "Foot_L": "foot_L", "Foot_R": "foot_R", "Toes_L": "foot_L", "Toes_R": "foot_R",
}

# Proportion groups: bones whose length scales together (left and right share a group: symmetric actors).
PROPORTION_GROUP = {
    "Spine": "spine", "Chest": "spine", "Neck": "neck", "Head": "neck", "Shoulder_L": "shoulder",
    "Shoulder_R": "shoulder", "UpperArm_L": "shoulder", "UpperArm_R": "shoulder", "LowerArm_L": "upperarm",
    "LowerArm_R": "upperarm", "Hand_L": "forearm", "Hand_R": "forearm", "UpperLeg_L": "hipwidth",
    "UpperLeg_R": "hipwidth", "LowerLeg_L": "thigh", "LowerLeg_R": "thigh", "Foot_L": "shank",
    "Foot_R": "shank", "Toes_L": "foot", "Toes_R": "foot",
}


def segment_ids(layout: Layout) -> np.ndarray:
    """``[markers]`` integer id of the rigid segment each marker mostly follows."""
    segs = [SEGMENT_OF_JOINT.get(layout.joint_names[j], layout.joint_names[j]) for j in layout.primary_joint()]
    uniq = sorted(set(segs))
    return np.array([uniq.index(s) for s in segs], dtype=np.int64)


@dataclass
class ConfigNoise:
    """Standard deviations of the marker-configuration distribution (see module docstring)."""

    sigma_build: float = 0.10  # relative
    sigma_segment_cm: float = 1.0
    sigma_marker_cm: float = 1.0


def sample_marker_config(layout: Layout, batch: int, gen: torch.Generator, noise: ConfigNoise = ConfigNoise()) -> torch.Tensor:
    """Sample offsets ``Z`` ``[batch, M, K, 3]`` (cm) around the layout's mean offsets."""
    mu = torch.as_tensor(layout.offsets, dtype=torch.float32)  # [M, K, 3]
    m, k = mu.shape[:2]
    seg = torch.as_tensor(segment_ids(layout))
    n_seg = int(seg.max()) + 1
    g = 1.0 + noise.sigma_build * torch.randn(batch, 1, 1, 1, generator=gen)
    slide = noise.sigma_segment_cm * torch.randn(batch, n_seg, 1, 3, generator=gen)[:, seg]  # [B, M, 1, 3]
    place = noise.sigma_marker_cm * torch.randn(batch, m, 1, 3, generator=gen)
    valid = torch.as_tensor(layout.weights > 0, dtype=torch.float32)[None, :, :, None]
    return (mu * g + slide + place) * valid


@dataclass
class ProportionNoise:
    sigma_height: float = 0.07  # relative actor size (adult range about 150-200 cm for a 170 cm skeleton)
    sigma_group: float = 0.04  # relative, per proportion group


def sample_proportions(skel: Skeleton, batch: int, gen: torch.Generator,
                       noise: ProportionNoise = ProportionNoise()) -> torch.Tensor:
    """Per-sample, per-joint offset scale ``[batch, J]``: overall size times per-group variation."""
    groups = sorted(set(PROPORTION_GROUP.values()))
    gid = torch.tensor([groups.index(PROPORTION_GROUP[n]) if n in PROPORTION_GROUP else -1 for n in skel.names])
    h = 1.0 + noise.sigma_height * torch.randn(batch, 1, generator=gen)
    grp = 1.0 + noise.sigma_group * torch.randn(batch, len(groups), generator=gen)
    per_joint = torch.where(gid >= 0, grp[:, gid.clamp_min(0)], torch.ones(batch, len(skel.names)))
    return (h * per_joint).clamp(0.7, 1.4)
