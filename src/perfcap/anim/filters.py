"""Temporal filters on animation arrays, time on axis 0: ``[frames, ...]``.

- ``savgol``: Savitzky-Golay smoothing (solver output).
- ``one_euro``: the 1-euro filter (Casiez et al. 2012), adaptive low-pass against tracking jitter.
- ``smooth``: Gaussian smoothing with a width in frames.
- ``sharpen``: unsharp mask in time, the artist's control for crisper curves.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.signal import savgol_filter


def savgol(x: np.ndarray, window: int = 9, order: int = 2) -> np.ndarray:
    """Savitzky-Golay filter along frames. ``x``: ``[frames, ...]``; window shrinks for short takes."""
    n = x.shape[0]
    w = min(window, n if n % 2 == 1 else n - 1)
    if w <= order:
        return x.copy()
    return savgol_filter(x, w, order, axis=0, mode="interp")


def interp_frames(x: np.ndarray, t_src: np.ndarray, t_dst: np.ndarray) -> np.ndarray:
    """Linear interpolation along frames: ``x [len(t_src), ...]`` sampled at strictly increasing times ``t_src``,
    evaluated at ``t_dst`` (held constant outside ``t_src``'s range); returns ``[len(t_dst), ...]``."""
    t_src = np.asarray(t_src, dtype=float)
    t_dst = np.clip(np.asarray(t_dst, dtype=float), t_src[0], t_src[-1])
    if len(t_src) == 1:
        return np.repeat(x[:1], len(t_dst), axis=0)
    i = np.clip(np.searchsorted(t_src, t_dst, side="right") - 1, 0, len(t_src) - 2)
    w = ((t_dst - t_src[i]) / (t_src[i + 1] - t_src[i])).reshape((-1,) + (1,) * (x.ndim - 1))
    return (1.0 - w) * x[i] + w * x[i + 1]


def smooth(x: np.ndarray, width: float) -> np.ndarray:
    """Gaussian smoothing along frames; ``width`` is the standard deviation in frames (0: identity)."""
    if width <= 0:
        return np.asarray(x, dtype=float).copy()
    return gaussian_filter1d(np.asarray(x, dtype=float), width, axis=0, mode="nearest")


def sharpen(x: np.ndarray, strength: float = 0.0, width: float = 2.0) -> np.ndarray:
    """Unsharp mask along frames: ``x + strength * (x - smooth(x, width))``.

    ``strength`` 0 leaves the curves as they are; 1 doubles the detail finer than ``width`` frames.
    """
    x = np.asarray(x, dtype=float)
    if strength == 0:
        return x.copy()
    return x + strength * (x - smooth(x, width))


def _alpha(cutoff_hz: np.ndarray | float, rate_hz: float) -> np.ndarray | float:
    tau = 1.0 / (2 * np.pi * cutoff_hz)
    return 1.0 / (1.0 + tau * rate_hz)


def one_euro(
    x: np.ndarray,
    rate_hz: float,
    min_cutoff_hz: float = 1.0,
    beta: float = 0.0,
    d_cutoff_hz: float = 1.0,
    valid: np.ndarray | None = None,
) -> np.ndarray:
    """The 1-euro filter along frames, each channel independently.

    ``x``: ``[frames, ...]`` signal sampled at ``rate_hz``. Lower ``min_cutoff_hz`` removes more jitter
    at rest; higher ``beta`` removes more lag in fast motion. ``valid`` (``[frames]`` bool) restarts the
    filter after frames marked invalid, so a lost track is not smeared into the next one.
    """
    x = np.asarray(x, dtype=float)
    out = np.empty_like(x)
    if x.shape[0] == 0:
        return out
    a_d = _alpha(d_cutoff_hz, rate_hz)
    prev = x[0].copy()
    dprev = np.zeros_like(prev)
    out[0] = prev
    for t in range(1, x.shape[0]):
        if valid is not None and (not valid[t] or not valid[t - 1]):
            prev, dprev = x[t].copy(), np.zeros_like(prev)
            out[t] = prev
            continue
        dx = (x[t] - prev) * rate_hz
        dprev = dprev + a_d * (dx - dprev)
        cutoff = min_cutoff_hz + beta * np.abs(dprev)
        a = _alpha(cutoff, rate_hz)
        prev = prev + a * (x[t] - prev)
        out[t] = prev
    return out
