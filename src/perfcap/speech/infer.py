"""Inference: audio -> curves with the shipped (or a given) U-Net, streamed in chunks.

Long files: features are computed for 60 s chunks (with the STFT/delta context on both sides) and the U-Net
runs on chunks of ``chunk_frames`` with ``margin`` frames of context each side (multiples of its stride),
so the result equals a whole-file pass up to float rounding and memory stays bounded (a 1 h file: the
16 kHz audio, 230 MB, plus features, 56 MB).

Post-process (the artist's controls): a noise gate (frames under ``gate_db`` dBFS RMS go to rest, ramped),
resampling from 100 Hz to ``fps``, ``smooth`` (Gaussian, frames at ``fps``) and ``sharpen`` (unsharp mask,
strength and width in frames), clipped to 0..1.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import torch
from scipy.ndimage import gaussian_filter1d, maximum_filter1d

from perfcap.anim import filters
from perfcap.anim.curves import Curves
from perfcap.config import REPO_ROOT
from perfcap.errors import PerfcapError
from perfcap.speech.controls import CONTROLS
from perfcap.speech.features import FPS, HOP, SR, mfcc
from perfcap.speech.model import UNet1D, load

DEFAULT_MODEL = REPO_ROOT / "models" / "speech" / "speech_unet.pt"
FEATURE_CHUNK = 60 * SR


def load_model(path: str | Path | None = None) -> UNet1D:
    """A fresh copy of a speech model (the shipped one by default); one clear error for a missing or foreign file."""
    p = Path(path) if path else DEFAULT_MODEL
    if not p.is_file():
        raise PerfcapError(f"speech model not found: {p} (train one with `perfcap speech train`)")
    try:
        m, _ = load(p)
    except Exception as e:  # corrupt or foreign file
        raise PerfcapError(f"{p}: not a perfcap speech model ({type(e).__name__}: {str(e)[:100]})") from None
    return m


@functools.lru_cache(maxsize=4)
def get_model(path: str | None = None) -> UNet1D:
    """:func:`load_model`, cached for inference (do not train the returned model)."""
    return load_model(path)


def features_streamed(audio: np.ndarray) -> np.ndarray:
    """:func:`perfcap.speech.features.mfcc` of a long ``[samples]`` 16 kHz signal, in 60 s chunks."""
    n_frames = len(audio) // HOP + 1
    if len(audio) <= FEATURE_CHUNK:
        return mfcc(audio)
    out = np.empty((n_frames, 39), np.float32)
    ctx = 16  # frames of context (STFT half window + delta windows)
    per = FEATURE_CHUNK // HOP
    for f0 in range(0, n_frames, per):
        f1 = min(n_frames, f0 + per)
        a0 = max(0, (f0 - ctx) * HOP)
        a1 = min(len(audio), (f1 + ctx) * HOP)
        seg = audio[a0:a1]
        # pad the chunk start so frame k of the chunk is centred at a0 + k*HOP
        fs = mfcc(seg)
        off = f0 - a0 // HOP
        out[f0:f1] = fs[off:off + (f1 - f0)]
    return out


@torch.no_grad()
def predict(feats: np.ndarray, model: UNet1D, chunk_frames: int = 6000, margin: int = 256,
            bf16: bool = False) -> np.ndarray:
    """U-Net curves ``[frames, N_CONTROLS]`` at 100 Hz from features ``[frames, 39]``, chunked."""
    T = len(feats)
    s = model.stride
    margin = (margin + s - 1) // s * s
    chunk_frames = (chunk_frames + s - 1) // s * s
    out = np.empty((T, model.cfg.n_out), np.float32)
    x = torch.from_numpy(np.ascontiguousarray(feats, dtype=np.float32))
    for c0 in range(0, T, chunk_frames):
        c1 = min(T, c0 + chunk_frames)
        a0, a1 = max(0, c0 - margin), min(T, c1 + margin)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            y = model(x[a0:a1][None])[0].float().numpy()
        out[c0:c1] = y[c0 - a0:c0 - a0 + (c1 - c0)]
    return out


def frame_db(audio: np.ndarray, n_frames: int) -> np.ndarray:
    """RMS level in dBFS of each 100 Hz frame ``[n_frames]``: the 20 ms around the frame centre ``k * 10 ms``.

    Computed per 160-sample block, so memory stays at one float per block.
    """
    a = np.asarray(audio)
    nb = (len(a) + HOP - 1) // HOP
    blocks = np.zeros(nb + 1, np.float64)
    step = HOP * 4096
    for s0 in range(0, len(a), step):
        seg = a[s0:s0 + step].astype(np.float32)
        pad = (-len(seg)) % HOP
        if pad:
            seg = np.concatenate([seg, np.zeros(pad, np.float32)])
        blocks[s0 // HOP:s0 // HOP + len(seg) // HOP] = (seg.reshape(-1, HOP) ** 2).sum(1)
    k = np.arange(n_frames)
    e = (blocks[np.clip(k - 1, 0, nb)] * (k > 0) + blocks[np.clip(k, 0, nb)]) / (2 * HOP)
    return 10 * np.log10(e + 1e-12)


def gate(curves: np.ndarray, audio: np.ndarray, gate_db: float = -60.0, hold_frames: int = 8) -> np.ndarray:
    """Noise gate: frames whose neighbourhood (``hold_frames``) is below ``gate_db`` dBFS go to rest."""
    db = frame_db(audio, len(curves))
    loud = maximum_filter1d((db > gate_db).astype(float), 2 * hold_frames + 1)
    w = np.clip(gaussian_filter1d(loud, 2.0), 0, 1)[:, None]
    return curves * w


def animate(audio: np.ndarray, model: UNet1D | None = None, fps: float = 30.0, sharpen: float = 0.0,
            sharpen_width: float = 2.0, smooth: float = 0.0, gate_db: float = -60.0,
            bf16: bool = False) -> Curves:
    """Curves at ``fps`` from mono 16 kHz ``audio`` ``[samples]`` (the shipped model by default)."""
    if len(audio) == 0:
        raise PerfcapError("no audio samples")
    model = model or get_model()
    feats = features_streamed(audio)
    c = predict(feats, model, bf16=bf16)
    if gate_db is not None and gate_db > -200:
        c = gate(c, audio, gate_db)
    return postprocess(c, FPS, fps, sharpen, sharpen_width, smooth)


def postprocess(c100: np.ndarray, src_fps: float, fps: float, sharpen: float = 0.0, sharpen_width: float = 2.0,
                smooth: float = 0.0, names: list[str] | None = None) -> Curves:
    """Resample ``[frames, C]`` curves from ``src_fps`` to ``fps`` (anti-aliased), smooth, sharpen, clip."""
    if fps <= 0:
        raise PerfcapError(f"fps must be positive (got {fps})")
    c = np.asarray(c100, np.float64)
    if fps < src_fps:
        c = gaussian_filter1d(c, 0.35 * src_fps / fps, axis=0, mode="nearest")
    curves = Curves(names or CONTROLS, c, src_fps).resample(fps)
    v = curves.values.astype(np.float64)
    if smooth > 0:
        v = filters.smooth(v, smooth)
    if sharpen != 0:
        v = filters.sharpen(v, sharpen, sharpen_width)
    curves.values = np.clip(v, 0, 1).astype(np.float32)
    return curves
