"""Temporal filters on animation arrays, time on axis 0: ``[frames, ...]``.

- ``savgol``: Savitzky-Golay smoothing (solver output).
- ``one_euro``: the 1-euro filter (Casiez et al. 2012), adaptive low-pass against tracking jitter.
- ``smooth``: Gaussian smoothing with a width in frames.
- ``sharpen``: unsharp mask in time, the artist's control for crisper curves.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np


@lru_cache(maxsize=32)
def savgol_projection(window: int, order: int) -> np.ndarray:
    """``[window, window]``: the least-squares polynomial of degree ``order`` through a window of
    samples, evaluated at each of them (row ``window // 2`` is the classic Savitzky-Golay kernel)."""
    t = np.arange(window, dtype=np.float64) - window // 2
    a = t[:, None] ** np.arange(order + 1)
    return a @ np.linalg.pinv(a)


def savgol(x: np.ndarray, window: int = 9, order: int = 2) -> np.ndarray:
    """Savitzky-Golay filter along frames. ``x``: ``[frames, ...]``; window shrinks for short takes.

    The first and last ``window // 2`` frames take the polynomial fitted to the first and last window
    (scipy's ``mode="interp"``), so the ends are smoothed, not padded. numpy only: scipy.signal costs
    0.4 s to import, a tenth of a short solve."""
    x = np.asarray(x)
    n = x.shape[0]
    w = min(window, n if n % 2 == 1 else n - 1)
    if w <= order:
        return x.copy()
    p, h = savgol_projection(w, order), w // 2
    flat = x.reshape(n, -1).astype(np.float64)
    out = np.empty_like(flat)
    windows = np.lib.stride_tricks.sliding_window_view(flat, w, axis=0)  # [n - w + 1, C, w]
    out[h:n - h] = windows @ p[h]
    out[:h] = p[:h] @ flat[:w]
    out[n - h:] = p[h + 1:] @ flat[n - w:]
    return out.reshape(x.shape).astype(np.result_type(x.dtype, np.float32), copy=False)


def running(x: np.ndarray, size: int, how: str) -> np.ndarray:
    """Running ``"median"``, ``"max"`` or ``"mean"`` over ``size`` frames along axis 0, the ends padded
    with the edge values: scipy.ndimage's ``mode="nearest"``, with its window placement and its median
    (the element of rank ``size // 2``, a sample, not a mean of two) for even sizes too. numpy only:
    scipy.ndimage costs 0.3 s to import."""
    x = np.asarray(x)
    if size <= 1 or x.shape[0] == 0:
        return x.copy()
    left = size // 2
    pad = [(left, size - 1 - left)] + [(0, 0)] * (x.ndim - 1)
    win = np.lib.stride_tricks.sliding_window_view(np.pad(x, pad, mode="edge"), size, axis=0)
    if how == "median":
        out = np.partition(win, size // 2, axis=-1)[..., size // 2]
    else:
        out = {"max": np.max, "mean": np.mean}[how](win, axis=-1)
    return out.astype(x.dtype, copy=False) if how != "mean" else out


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
    from scipy.ndimage import gaussian_filter1d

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


def hold_last(values: np.ndarray, valid: np.ndarray, before: str = "zero") -> np.ndarray:
    """``values`` ``[N, C]`` with each invalid row (``valid`` ``[N]`` false) replaced by the last valid row
    before it. Rows before the first valid one: ``before="zero"`` zeros, ``"first"`` the first valid row.
    All zeros when nothing is valid."""
    values = np.asarray(values)
    if not valid.any():
        return np.zeros_like(values)
    src = np.maximum.accumulate(np.where(valid, np.arange(len(valid)), -1))
    first = src < 0
    out = values[np.where(first, int(np.flatnonzero(valid)[0]), src)]
    if before == "zero":
        out[first] = 0
    elif before != "first":
        raise ValueError(f"before={before!r} (zero or first)")
    return out
