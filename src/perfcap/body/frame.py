"""The character-local reference frame: a robust rigid fit of torso markers.

The network works in a frame attached to the body, found from the raw markers before any cleaning:
``x_i ≈ R r_i + t`` for the torso markers ``x_i`` and their reference positions ``r_i`` (their mean
position in the reference joint's frame over the training database). The fit must survive the
noise it is meant to precede, so it first drops outliers by rigidity: the torso markers' pairwise
distances are nearly fixed, a shifted or swapped marker breaks its distances to the others, and the
worst violator is dropped until every remaining pair agrees. Then a weighted Kabsch (SVD) fit on the
survivors. Batched over leading axes in torch.
"""

from __future__ import annotations

import numpy as np
import torch

TORSO_MARKERS = ("C7", "T10", "CLAV", "STRN", "LFWT", "RFWT", "LBWT", "RBWT")
REFERENCE_JOINT = "Hips"


def reference_positions(global_rot: np.ndarray, global_pos: np.ndarray, markers: np.ndarray) -> np.ndarray:
    """Mean position ``[T, 3]`` of markers ``[F, T, 3]`` in the reference joint's frame
    (``global_rot [F, 3, 3]``, ``global_pos [F, 3]`` of that joint)."""
    local = np.einsum("fji,ftj->fti", global_rot, markers - global_pos[:, None])
    return local.mean(0)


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


def rigid_inliers(markers: torch.Tensor, visible: torch.Tensor, reference: torch.Tensor,
                  tol_cm: float = 5.0, tol_rel: float = 0.1) -> torch.Tensor:
    """Torso outliers by rigidity: a pair violates when its distance differs from the reference's
    (``reference [T, 3]``, or ``[B, T, 3]``) by more than ``tol_cm + tol_rel * reference distance``."""
    ref_d = torch.cdist(reference, reference)
    tol = tol_cm + tol_rel * ref_d
    return drop_violators(markers, visible, ref_d - tol, ref_d + tol)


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


def fit_frame(markers: torch.Tensor, visible: torch.Tensor, reference: torch.Tensor, robust: bool = True,
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Local frame from torso markers ``[B, T, 3]`` (cm), ``visible [B, T]``, ``reference [T, 3]`` or ``[B, T, 3]``.

    Returns ``R [B, 3, 3]``, ``t [B, 3]`` (frame to world) and ``ok [B]`` (at least 3 inliers; where not,
    ``R`` is the identity and ``t`` the mean of the visible markers, and callers should fall back to a
    neighbouring frame).
    """
    inl = rigid_inliers(markers, visible, reference) if robust else visible
    ok = inl.sum(-1) >= 3
    w = inl.to(markers.dtype) + (~ok)[:, None].to(markers.dtype) * 1e-6  # keep SVD finite on failures
    rot, t = kabsch(reference, markers, w)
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
