"""Gap filling before the solve: what a marker's own track, or its rigid neighbours, say where it was.

The network fills an occluded marker from the rest of the body each frame, which is a guess where a
limb has lost most of its markers. Classic gap filling (what Vicon, Motive and Shogun do before a solve)
knows better where it applies:

- ``linear``: straight line between the samples either side of the gap;
- ``spline``: a cubic Hermite segment between the samples either side, with the track's velocity there
  (from the next sample out), so the fill leaves and joins the track smoothly;
- ``rigid``: the marker carried by the markers that move rigidly with it (rigid-body fill): for each
  frame of the gap, the rigid motion of its donors (the visible markers whose distance to it varied
  least over the take) from the nearest frame where it and they were all seen, applied to it there.

All take ``positions [F, M, 3]`` cm and ``inliers [F, M]`` bool and return the filled positions and the
filled samples ``[F, M]`` bool; only gaps with a seen sample on both sides and at most ``max_gap``
frames long are filled (``rigid`` also fills the ends of a take: its donors carry it).
"""

from __future__ import annotations

import numpy as np

FILLS = ("none", "linear", "spline", "rigid")


def gap_bounds(inliers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(prev, next) [F, M]``: the last inlier frame at or before each frame (-1: none) and the first
    at or after it (``F``: none)."""
    f = inliers.shape[0]
    t = np.arange(f)[:, None]
    prev = np.maximum.accumulate(np.where(inliers, t, -1), axis=0)
    nxt = np.flip(np.minimum.accumulate(np.flip(np.where(inliers, t, f), 0), axis=0), 0)
    return prev, nxt


def fill_linear(positions: np.ndarray, inliers: np.ndarray, max_gap: int, bounds=None
                ) -> tuple[np.ndarray, np.ndarray]:
    """Gaps of at most ``max_gap`` frames by a straight line between the inlier samples either side
    (``bounds``: :func:`gap_bounds` of ``inliers`` when the caller has it)."""
    f = positions.shape[0]
    t = np.arange(f)[:, None]
    prev, nxt = gap_bounds(inliers) if bounds is None else bounds
    was = ~inliers & (prev >= 0) & (nxt < f) & (nxt - prev - 1 <= max_gap)
    cols = np.arange(positions.shape[1])[None]
    p0, p1 = positions[np.clip(prev, 0, f - 1), cols], positions[np.clip(nxt, 0, f - 1), cols]
    a = ((t - prev) / np.maximum(nxt - prev, 1))[..., None]
    return np.where(was[..., None], p0 + (p1 - p0) * a, positions), was


def fill_spline(positions: np.ndarray, inliers: np.ndarray, max_gap: int) -> tuple[np.ndarray, np.ndarray]:
    """Gaps of at most ``max_gap`` frames by cubic Hermite segments: the end samples and the track's
    velocity there (from the neighbouring inlier sample, or none at a lone one)."""
    f = positions.shape[0]
    prev, nxt = gap_bounds(inliers)
    filled, was = fill_linear(positions, inliers, max_gap, (prev, nxt))
    if not was.any():
        return filled, was
    frames, markers = np.nonzero(was)
    a, b = prev[frames, markers], nxt[frames, markers]

    def velocity(at, step):  # per frame, from the inlier sample beside ``at`` on the far side of the gap
        other = at + step
        ok = (other >= 0) & (other < f)
        ok[ok] = inliers[other[ok], markers[ok]]
        v = np.zeros((len(at), 3))
        v[ok] = (positions[at[ok], markers[ok]] - positions[other[ok], markers[ok]]) * (-step)
        return v

    va, vb = velocity(a, -1), velocity(b, 1)
    n = (b - a).astype(np.float64)
    s = ((frames - a) / n)[:, None]
    p0, p1 = positions[a, markers], positions[b, markers]
    h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
    filled[frames, markers] = h00 * p0 + h10 * n[:, None] * va + h01 * p1 + h11 * n[:, None] * vb
    return filled, was


def rigid_donors(positions: np.ndarray, inliers: np.ndarray, count: int = 3, min_frames: int = 30) -> np.ndarray:
    """``[M, count]`` per marker the markers whose distance to it varied least over the take (the std
    of the distance over the frames both are seen in; ``-1`` where too few other markers qualify)."""
    import torch

    m = positions.shape[1]
    both = inliers[:, :, None] & inliers[:, None, :]  # [F, M, M]
    x = torch.as_tensor(np.asarray(positions, dtype=np.float64))
    d = torch.cdist(x, x).numpy()  # without the [F, M, M, 3] differences a norm over them would hold
    n = both.sum(0)
    mean = (d * both).sum(0) / np.maximum(n, 1)
    std = np.sqrt(np.maximum((d**2 * both).sum(0) / np.maximum(n, 1) - mean**2, 0.0))
    std[(n < min_frames) | np.eye(m, dtype=bool)] = np.inf
    order = np.argsort(std, axis=1)[:, :count]
    return np.where(np.isfinite(np.take_along_axis(std, order, 1)), order, -1)


def _kabsch(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation ``[n, 3, 3]`` and translation ``[n, 3]`` taking point sets ``src [n, k, 3]`` to ``dst``."""
    cs, cd = src.mean(1, keepdims=True), dst.mean(1, keepdims=True)
    h = np.swapaxes(src - cs, 1, 2) @ (dst - cd)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(np.swapaxes(vt, 1, 2) @ np.swapaxes(u, 1, 2)))
    fix = np.ones((len(src), 3))
    fix[:, 2] = d
    rot = np.swapaxes(vt, 1, 2) @ (fix[:, :, None] * np.swapaxes(u, 1, 2))
    return rot, cd[:, 0] - np.einsum("nab,nb->na", rot, cs[:, 0])


def fill_rigid(positions: np.ndarray, inliers: np.ndarray, max_gap: int, donors: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
    """Gaps of at most ``max_gap`` frames (the ends of the take too) by rigid-body fill (module
    docstring); samples whose donors are not all seen in that frame stay missing. ``donors [M, 3]``
    (default :func:`rigid_donors`)."""
    f, m = inliers.shape
    donors = rigid_donors(positions, inliers) if donors is None else donors
    prev, nxt = gap_bounds(inliers)
    filled, was = positions.copy(), np.zeros_like(inliers)
    for k in range(m):
        dk = donors[k]
        if (dk < 0).any():
            continue
        near_prev = np.where(prev[:, k] >= 0, np.arange(f) - prev[:, k], np.inf)
        near_next = np.where(nxt[:, k] < f, nxt[:, k] - np.arange(f), np.inf)
        gap = ~inliers[:, k] & inliers[:, dk].all(1) & (np.minimum(near_prev, near_next) <= max_gap)
        frames = np.nonzero(gap)[0]
        if len(frames) == 0:
            continue
        # Reference frame: the nearer side of the gap, where the marker is seen; its donors must be too.
        ref = np.where(near_prev[frames] <= near_next[frames], prev[frames, k], nxt[frames, k])
        ok = inliers[ref][:, dk].all(1)
        frames, ref = frames[ok], ref[ok]
        if len(frames) == 0:
            continue
        rot, t = _kabsch(positions[ref][:, dk], positions[frames][:, dk])
        filled[frames, k] = np.einsum("nab,nb->na", rot, positions[ref, k]) + t
        was[frames, k] = True
    return filled, was


def fill(positions: np.ndarray, inliers: np.ndarray, method: str, max_gap: int) -> tuple[np.ndarray, np.ndarray]:
    """One of :data:`FILLS` (``none`` fills nothing)."""
    if method == "none" or max_gap <= 0:
        return positions.copy(), np.zeros_like(inliers)
    if method == "rigid":
        # Rigid fill where donors carry the marker; the short gaps rigid fill cannot reach, linearly.
        out, done = fill_rigid(positions, inliers, max_gap)
        lin, more = fill_linear(out, inliers | done, max_gap)
        return lin, done | more
    return {"linear": fill_linear, "spline": fill_spline}[method](positions, inliers, max_gap)
