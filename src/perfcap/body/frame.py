"""The character-local reference frame: a robust rigid fit of torso markers.

The network works in a frame attached to the body, found from the raw markers before any cleaning:
``x_i ≈ R r_i + t`` for the torso markers ``x_i`` and their reference positions ``r_i`` (their mean
position in the reference joint's frame over the training database). The fit must survive the
noise it is meant to precede, so it first drops outliers by rigidity: the torso markers' pairwise
distances are nearly fixed, a shifted or swapped marker breaks its distances to the others, and the
worst violator is dropped until every remaining pair lies in the range seen over the database. Then a
weighted Kabsch (SVD) fit on the survivors, each marker weighted by how rigidly it follows the
reference joint over the database (pelvis markers count more than chest markers, which move with the
spine), so the frame barely changes when some markers drop out. Batched in torch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

TORSO_MARKERS = ("C7", "T10", "CLAV", "STRN", "LFWT", "RFWT", "LBWT", "RBWT")
REFERENCE_JOINT = "Hips"


@dataclass
class TorsoReference:
    """Torso markers in the reference joint's frame, as seen over a database.

    ``positions [T, 3]`` mean positions (cm); ``weights [T]`` fit weights (inverse spread); ``lo``, ``hi``
    ``[T, T]`` the range of pairwise distances (cm). Any of them may carry a leading batch axis.
    """

    positions: torch.Tensor
    weights: torch.Tensor
    lo: torch.Tensor
    hi: torch.Tensor

    def scaled(self, s: torch.Tensor | float) -> "TorsoReference":
        """The reference of an actor ``s`` times the size (``s``: a float or ``[B]``)."""
        s = torch.as_tensor(s, dtype=self.positions.dtype)
        s3 = s[..., None, None] if s.ndim else s
        return TorsoReference(self.positions * s3, self.weights.expand(s.shape + self.weights.shape[-1:]),
                              self.lo * s3, self.hi * s3)

    def to_dict(self) -> dict:
        return {k: getattr(self, k).numpy() for k in ("positions", "weights", "lo", "hi")}

    @staticmethod
    def from_dict(d: dict) -> "TorsoReference":
        return TorsoReference(*(torch.as_tensor(np.asarray(d[k]), dtype=torch.float32)
                                for k in ("positions", "weights", "lo", "hi")))


def build_reference(joint_rot: np.ndarray, joint_pos: np.ndarray, markers: np.ndarray, floor_cm: float = 1.0,
                    margin_cm: float = 3.0) -> TorsoReference:
    """Reference from database frames: reference joint ``joint_rot [F, 3, 3]``, ``joint_pos [F, 3]`` and
    clean torso markers ``[F, T, 3]`` (cm). Weights ``1 / (spread^2 + floor^2)``, normalized to mean 1;
    distance range from the 0.1 and 99.9 percentiles, widened by ``margin_cm``."""
    local = np.einsum("fji,ftj->fti", joint_rot, markers - joint_pos[:, None])
    mean = local.mean(0)
    spread2 = ((local - mean) ** 2).sum(-1).mean(0)
    w = 1.0 / (spread2 + floor_cm ** 2)
    d = np.linalg.norm(markers[:, :, None] - markers[:, None], axis=-1)
    lo = np.percentile(d, 0.1, axis=0) - margin_cm
    hi = np.percentile(d, 99.9, axis=0) + margin_cm
    return TorsoReference(*(torch.as_tensor(a, dtype=torch.float32) for a in (mean, w / w.mean(), lo, hi)))


def drop_violators(markers: torch.Tensor, visible: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor
                   ) -> torch.Tensor:
    """Drop the worst pairwise-distance violator until every visible pair lies in ``[lo, hi]``.

    ``markers``: ``[B, N, 3]``; ``visible``: ``[B, N]`` bool; ``lo``, ``hi``: ``[N, N]`` or ``[B, N, N]``
    distance bounds (cm). The marker with the most out-of-range pairs goes first (ties: the largest
    total excess). Returns inliers ``[B, N]`` bool. Used for the torso fit and for whole-body outlier
    removal before solving (Holden 2018).
    """
    d = torch.cdist(markers, markers)  # [B, N, N]
    excess = (lo - d).clamp_min(0) + (d - hi).clamp_min(0)
    bad = excess > 0
    inl = visible.clone()
    for _ in range(markers.shape[-2] - 2):
        pair_ok = inl[:, :, None] & inl[:, None, :]
        n_viol = (bad & pair_ok).sum(-1)  # [B, N]
        rows = n_viol.max(-1).values > 0
        if not bool(rows.any()):
            break
        score = n_viol.float() * 1e4 + (excess * pair_ok).sum(-1)
        score = torch.where(n_viol > 0, score, torch.full_like(score, -1.0))
        r = torch.nonzero(rows)[:, 0]
        inl[r, score[r].argmax(-1)] = False
    return inl


def kabsch(source: torch.Tensor, target: torch.Tensor, weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Weighted rigid fit ``target ≈ R @ source + t``.

    ``source``: ``[..., T, 3]`` (or ``[T, 3]``); ``target``: ``[..., T, 3]``; ``weights``: ``[..., T]``.
    Returns ``R [..., 3, 3]`` (det +1) and ``t [..., 3]``.
    """
    w = weights / weights.sum(-1, keepdim=True).clamp_min(1e-9)
    source = source.expand_as(target)
    cs = (w[..., None] * source).sum(-2)
    ct = (w[..., None] * target).sum(-2)
    h = ((source - cs[..., None, :]) * w[..., None]).transpose(-1, -2) @ (target - ct[..., None, :])
    u, _, vt = torch.linalg.svd(h)
    d = torch.sign(torch.linalg.det(vt.transpose(-1, -2) @ u.transpose(-1, -2)))
    d = torch.where(d == 0, torch.ones_like(d), d)
    diag = torch.ones(h.shape[:-2] + (3,), dtype=h.dtype)
    diag[..., 2] = d
    rot = vt.transpose(-1, -2) @ (diag[..., None] * u.transpose(-1, -2))
    return rot, ct - (rot @ cs[..., None])[..., 0]


def fit_frame(markers: torch.Tensor, visible: torch.Tensor, ref: TorsoReference, robust: bool = True,
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Local frame from torso markers ``[B, T, 3]`` (cm) and ``visible [B, T]`` against ``ref``.

    Returns ``R [B, 3, 3]``, ``t [B, 3]`` (frame to world) and ``ok [B]`` (at least 3 inliers; where not,
    ``R`` is the identity and ``t`` the mean of the visible markers, and callers should fall back to a
    neighbouring frame).
    """
    inl = drop_violators(markers, visible, ref.lo, ref.hi) if robust else visible
    ok = inl.sum(-1) >= 3
    w = inl.to(markers.dtype) * ref.weights + (~ok)[:, None].to(markers.dtype) * 1e-6  # finite SVD on failures
    rot, t = kabsch(ref.positions, markers, w)
    eye = torch.eye(3, dtype=markers.dtype).expand_as(rot)
    vis_w = visible.to(markers.dtype)
    mean_vis = (vis_w[..., None] * markers).sum(-2) / vis_w.sum(-1, keepdim=True).clamp_min(1)
    rot = torch.where(ok[:, None, None], rot, eye)
    t = torch.where(ok[:, None], t, mean_vis)
    return rot, t, ok


def to_local(rot: torch.Tensor, t: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """World points ``[B, N, 3]`` into the frame ``(rot [B, 3, 3], t [B, 3])``."""
    return (points - t[:, None]) @ rot


def to_world(rot: torch.Tensor, t: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Frame-local points ``[B, N, 3]`` to world."""
    return points @ rot.transpose(-1, -2) + t[:, None]
