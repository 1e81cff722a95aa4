"""The character-local reference frame: a robust rigid fit of torso markers.

The network works in a frame attached to the pelvis (the reference joint), found from the raw markers
before any cleaning. Torso markers fall in two rigid groups: those skinned to the reference joint (the
four pelvis markers) and the others (chest and back markers, which move with the spine). The fit:

1. *Outliers by rigidity.* Pairwise torso-marker distances stay in a narrow range over the database (very
   narrow within a group); a shifted or swapped marker breaks them. The worst violator is dropped until
   every remaining pair is in range (:func:`drop_violators`, the same rule the solver applies to all
   markers).
2. *The pelvis group* with 3 or more inliers gives the frame by Kabsch (SVD) alone. Its reference
   positions are the marker configuration's own offsets for those markers (known to the network too),
   so the fit is exact up to marker jitter, whichever 3 of the 4 survive.
3. With 1 or 2 pelvis inliers, the missing pelvis markers are predicted from a weighted fit of all torso
   inliers (chest markers at their mean position) and enter the pelvis fit with a small weight: they
   only settle what the surviving pelvis markers leave free.
4. With none, the weighted fit of all torso inliers is the frame.
Batched in torch over leading axes.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

TORSO_MARKERS = ("C7", "T10", "CLAV", "STRN", "RBAC", "LFWT", "RFWT", "LBWT", "RBWT")
REFERENCE_JOINT = "Hips"


@dataclass
class TorsoReference:
    """Torso markers in the reference joint's frame, as seen over a database.

    ``positions [T, 3]`` mean positions (cm); ``weights [T]`` fit weights (inverse spread); ``lo``, ``hi``
    ``[T, T]`` the range of pairwise distances (cm); ``rigid [T]`` bool, markers skinned to the reference
    joint alone. ``positions``, ``weights``, ``lo`` and ``hi`` may carry a leading batch axis.
    """

    positions: torch.Tensor
    weights: torch.Tensor
    lo: torch.Tensor
    hi: torch.Tensor
    rigid: torch.Tensor

    def scaled(self, s: torch.Tensor | float) -> "TorsoReference":
        """The reference of an actor ``s`` times the size (``s``: a float or ``[B]``)."""
        s = torch.as_tensor(s, dtype=self.positions.dtype)
        s3 = s[..., None, None] if s.ndim else s
        return replace(self, positions=self.positions * s3, weights=self.weights.expand(s.shape + self.weights.shape[-1:]),
                       lo=self.lo * s3, hi=self.hi * s3)

    def with_offsets(self, rigid_offsets: torch.Tensor, tol_cm: float = 1.5) -> "TorsoReference":
        """Reference positions of the rigid markers set to their known offsets ``[..., R, 3]`` (cm) in the
        reference joint's frame (the marker configuration), so the pelvis fit is exact; their pairwise
        distance ranges shrink to the known distances ``± tol_cm``."""
        batch = rigid_offsets.shape[:-2]
        pos = self.positions.expand(batch + self.positions.shape[-2:]).clone()
        pos[..., self.rigid, :] = rigid_offsets.to(pos.dtype)
        d = torch.cdist(pos, pos)
        both = self.rigid[:, None] & self.rigid[None, :]
        lo = torch.where(both, d - tol_cm, self.lo.expand(batch + self.lo.shape[-2:]))
        hi = torch.where(both, d + tol_cm, self.hi.expand(batch + self.hi.shape[-2:]))
        return replace(self, positions=pos, lo=lo, hi=hi)

    def to_dict(self) -> dict:
        return {k: getattr(self, k).numpy() for k in ("positions", "weights", "lo", "hi", "rigid")}

    @staticmethod
    def from_dict(d: dict) -> "TorsoReference":
        t = {k: torch.as_tensor(np.asarray(d[k])) for k in ("positions", "weights", "lo", "hi", "rigid")}
        return TorsoReference(t["positions"].float(), t["weights"].float(), t["lo"].float(), t["hi"].float(),
                              t["rigid"].bool())


def build_reference(joint_rot: np.ndarray, joint_pos: np.ndarray, markers: np.ndarray, rigid: np.ndarray,
                    scale: np.ndarray | None = None, floor_cm: float = 1.0, margin_cm: float = 2.0) -> TorsoReference:
    """Reference from database samples: reference joint ``joint_rot [F, 3, 3]``, ``joint_pos [F, 3]``,
    clean torso markers ``[F, T, 3]`` (cm) of sampled actors of size ``scale [F]`` (normalized out).
    Weights ``1 / (spread^2 + floor^2)``, normalized to mean 1; distance ranges from the 0.05 and 99.95
    percentiles, widened by ``margin_cm``."""
    s = np.ones(len(markers)) if scale is None else np.asarray(scale)
    local = np.einsum("fji,ftj->fti", joint_rot, markers - joint_pos[:, None]) / s[:, None, None]
    mean = local.mean(0)
    spread2 = ((local - mean) ** 2).sum(-1).mean(0)
    w = 1.0 / (spread2 + floor_cm ** 2)
    d = np.linalg.norm(markers[:, :, None] - markers[:, None], axis=-1) / s[:, None, None]
    lo = np.percentile(d, 0.05, axis=0) - margin_cm
    hi = np.percentile(d, 99.95, axis=0) + margin_cm
    f32 = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    return TorsoReference(f32(mean), f32(w / w.mean()), f32(lo), f32(hi), torch.as_tensor(np.asarray(rigid), dtype=torch.bool))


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
    bad = (excess > 0).to(markers.dtype)
    inl = visible.clone()
    active = torch.arange(markers.shape[0])
    for _ in range(markers.shape[-2] - 2):
        # Counts by batched mat-vec (broken pairs with current inliers); only rows still in violation go on.
        w = inl[active].to(markers.dtype)[..., None]  # [A, N, 1]
        n_viol = (bad[active] @ w)[..., 0] * w[..., 0]
        has = n_viol.amax(-1) > 0
        if not bool(has.any()):
            break
        active, n_viol, w = active[has], n_viol[has], w[has]
        score = n_viol * 1e4 + (excess[active] @ w)[..., 0]
        score = torch.where(n_viol > 0, score, torch.full_like(score, -1.0))
        inl[active, score.argmax(-1)] = False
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
              predicted_weight: float = 0.05) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Local frame from torso markers ``[B, T, 3]`` (cm) and ``visible [B, T]`` against ``ref``.

    Returns ``R [B, 3, 3]``, ``t [B, 3]`` (frame to world) and ``quality [B]`` int: 2 where 3 or more
    pelvis markers fixed the frame exactly, 1 where it leaned on the other torso markers, 0 where fewer
    than 3 torso markers survived (``R`` is then the identity and ``t`` the mean of the visible markers;
    callers should take a neighbouring frame).
    """
    dt = markers.dtype
    inl = drop_violators(markers, visible, ref.lo, ref.hi) if robust else visible
    rigid = ref.rigid.expand_as(inl)
    inl_r = inl & rigid
    n_r = inl_r.sum(-1)
    ok = inl.sum(-1) >= 3
    eps = 1e-6  # keeps every SVD finite where a stage has too few points; those rows are not used
    rot_all, t_all = kabsch(ref.positions, markers, inl.to(dt) * ref.weights + eps)
    pred = to_world(rot_all, t_all, ref.positions.expand_as(markers))
    target = torch.where(inl_r[..., None], markers, pred)
    w_pred = torch.where(n_r[:, None] >= 3, 0.0, predicted_weight)  # predictions only where the pelvis can't
    w = torch.where(inl_r, torch.ones_like(w_pred, dtype=dt), rigid.to(dt) * w_pred) + eps
    rot_r, t_r = kabsch(ref.positions, target, w)
    use_r = (n_r >= 1)[:, None]
    rot = torch.where(use_r[..., None], rot_r, rot_all)
    t = torch.where(use_r, t_r, t_all)
    eye = torch.eye(3, dtype=dt).expand_as(rot)
    vis_w = visible.to(dt)
    mean_vis = (vis_w[..., None] * markers).sum(-2) / vis_w.sum(-1, keepdim=True).clamp_min(1)
    rot = torch.where(ok[:, None, None], rot, eye)
    t = torch.where(ok[:, None], t, mean_vis)
    quality = torch.where(n_r >= 3, 2, torch.where(ok, 1, 0))
    return rot, t, quality


def to_local(rot: torch.Tensor, t: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """World points ``[B, N, 3]`` into the frame ``(rot [B, 3, 3], t [B, 3])``."""
    return (points - t[:, None]) @ rot


def to_world(rot: torch.Tensor, t: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Frame-local points ``[B, N, 3]`` to world."""
    return points @ rot.transpose(-1, -2) + t[:, None]
