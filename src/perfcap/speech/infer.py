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
from typing import Callable, Iterable

import numpy as np
import torch
from scipy.ndimage import gaussian_filter1d, maximum_filter1d

from perfcap.anim import filters
from perfcap.anim.curves import Curves
from perfcap.config import REPO_ROOT
from perfcap.errors import PerfcapError, no_such
from perfcap.speech.controls import CONTROLS, CUE_SHAPES
from perfcap.speech.features import FPS, HOP, SR, mfcc
from perfcap.speech.model import UNet1D, load
from perfcap.speech.rules import shapes_to_cues

DEFAULT_MODEL = REPO_ROOT / "models" / "speech" / "speech_unet.pt"
FEATURE_CHUNK = 60 * SR


def load_model(path: str | Path | None = None) -> UNet1D:
    """A fresh copy of a speech model (the shipped one by default); one clear error for a missing or foreign file."""
    p = Path(path) if path else DEFAULT_MODEL
    if not p.is_file():
        raise no_such(p, hint="a speech model: train one with `perfcap speech train`")
    m, _ = load(p)  # a corrupt or foreign file: one PerfcapError naming it
    return m


@functools.lru_cache(maxsize=4)
def get_model(path: str | None = None) -> UNet1D:
    """:func:`load_model`, cached for inference (do not train the returned model)."""
    return load_model(path)


CTX = 16  # feature frames of context each side of a chunk: the STFT's half window and the delta windows


def _features(seg: np.ndarray, a0: int, g0: int, g1: int) -> np.ndarray:
    """Features of frames ``[g0, g1)`` from the samples ``seg`` that start at sample ``a0`` (a multiple of
    :data:`HOP`) and hold :data:`CTX` frames of context each side, or reach the file's ends."""
    return mfcc(seg)[g0 - a0 // HOP:g1 - a0 // HOP]


def features_streamed(audio: np.ndarray) -> np.ndarray:
    """:func:`perfcap.speech.features.mfcc` of a long ``[samples]`` 16 kHz signal, in 60 s chunks."""
    n_frames = len(audio) // HOP + 1
    if len(audio) <= FEATURE_CHUNK:
        return mfcc(audio)
    out = np.empty((n_frames, 39), np.float32)
    per = FEATURE_CHUNK // HOP
    for f0 in range(0, n_frames, per):
        f1 = min(n_frames, f0 + per)
        a0, a1 = max(0, (f0 - CTX) * HOP), min(len(audio), (f1 + CTX) * HOP)
        out[f0:f1] = _features(audio[a0:a1], a0, f0, f1)
    return out


def _window(model: UNet1D, x, c0: int, c1: int, g0: int, bf16: bool) -> np.ndarray:
    """The U-Net over the features ``x`` of frames ``g0..``, kept for frames ``[c0, c1)``."""
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        y = model(torch.as_tensor(x)[None])[0].float().numpy()
    return y[c0 - g0:c1 - g0]


def _grid(model: UNet1D, chunk_frames: int, margin: int) -> tuple[int, int]:
    s = model.stride  # windows start on multiples of the stride, so chunked equals whole
    return (chunk_frames + s - 1) // s * s, (margin + s - 1) // s * s


@torch.no_grad()
def predict(feats: np.ndarray, model: UNet1D, chunk_frames: int = 6000, margin: int = 256,
            bf16: bool = False) -> np.ndarray:
    """The U-Net's output at 100 Hz from features ``[frames, 39]``, chunked: ``[frames, n_out + n_cues]``, the
    curves ``[:, :N_CONTROLS]`` then a cue head's logits."""
    T = len(feats)
    chunk_frames, margin = _grid(model, chunk_frames, margin)
    out = np.empty((T, model.cfg.n_out + model.cfg.n_cues), np.float32)
    x = np.ascontiguousarray(feats, dtype=np.float32)
    for c0 in range(0, T, chunk_frames):
        c1 = min(T, c0 + chunk_frames)
        a0, a1 = max(0, c0 - margin), min(T, c1 + margin)
        out[c0:c1] = _window(model, x[a0:a1], c0, c1, a0, bf16)
    return out


@torch.no_grad()
def predict_stream(blocks: Iterable[np.ndarray], model: UNet1D, chunk_frames: int = 6000, margin: int = 256,
                   bf16: bool = False, progress: Callable[[float], None] | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`predict` of :func:`features_streamed`, from consecutive blocks of 16 kHz audio ``[samples]``,
    holding only one chunk of audio and its features at a time; the same curves, frame for frame.

    Returns the output ``[frames, n_out + n_cues]`` at 100 Hz (as :func:`predict`'s) and the energy of each
    160-sample block of the audio (:func:`block_energy`, for the gate). ``progress(seconds)`` is told each
    chunk's audio seconds.
    """
    chunk_frames, margin = _grid(model, chunk_frames, margin)
    buf, buf0, n = np.zeros(0, np.float32), 0, 0  # the audio kept: samples buf0 .. n
    energy, f0 = [], 0
    out = np.zeros((0, model.cfg.n_out + model.cfg.n_cues), np.float32)  # grown by half when full

    def run(final: bool) -> None:
        nonlocal buf, buf0, f0, out
        T = n // HOP + 1
        while f0 < T:
            f1, g0 = min(T, f0 + chunk_frames), max(0, f0 - margin)
            g1 = min(T, f1 + margin)
            if not final and (f1 + margin + CTX) * HOP > n:
                return  # wait for the audio of this chunk's right context
            a0, a1 = max(0, (g0 - CTX) * HOP), min(n, (g1 + CTX) * HOP)
            if f1 > len(out):
                out = np.concatenate([out, np.zeros((max(f1 - len(out), len(out) // 2), out.shape[1]), np.float32)])
            out[f0:f1] = _window(model, _features(buf[a0 - buf0:a1 - buf0], a0, g0, g1), f0, f1, g0, bf16)
            if progress:
                progress((min(f1 * HOP, n) - min(f0 * HOP, n)) / SR)
            f0 = f1
            keep = max(0, (f0 - margin - CTX) * HOP)  # what the next chunk reads from
            buf, buf0 = buf[keep - buf0:], keep

    tail = np.zeros(0, np.float32)
    for b in blocks:
        b = np.asarray(b, np.float32)
        whole = np.concatenate([tail, b])
        k = len(whole) // HOP * HOP
        energy.append(block_energy(whole[:k]))
        tail = whole[k:]
        buf = np.concatenate([buf, b])
        n += len(b)
        run(final=False)
    if n == 0:
        raise PerfcapError("no audio samples")
    energy.append(block_energy(tail))
    run(final=True)
    return out[:f0], np.concatenate(energy)


def block_energy(audio: np.ndarray) -> np.ndarray:
    """Sum of squares of each 160-sample block of ``[samples]`` (the last, partial one zero-padded)."""
    a = np.asarray(audio, np.float32)
    nb = (len(a) + HOP - 1) // HOP
    e = np.zeros(nb, np.float64)
    step = HOP * 4096
    for s0 in range(0, len(a), step):
        seg = a[s0:s0 + step]
        seg = np.concatenate([seg, np.zeros((-len(seg)) % HOP, np.float32)])
        e[s0 // HOP:s0 // HOP + len(seg) // HOP] = (seg.reshape(-1, HOP).astype(np.float64) ** 2).sum(1)
    return e


def _db_of(energy: np.ndarray, n_frames: int) -> np.ndarray:
    nb = len(energy)
    blocks = np.concatenate([energy, [0.0]])
    k = np.arange(n_frames)
    e = (blocks[np.clip(k - 1, 0, nb)] * (k > 0) + blocks[np.clip(k, 0, nb)]) / (2 * HOP)
    return 10 * np.log10(e + 1e-12)


def frame_db(audio: np.ndarray, n_frames: int) -> np.ndarray:
    """RMS level in dBFS of each 100 Hz frame ``[n_frames]``: the 20 ms around the frame centre ``k * 10 ms``.

    Computed per 160-sample block, so memory stays at one float per block.
    """
    return _db_of(block_energy(audio), n_frames)


def _gate_weight(db: np.ndarray, gate_db: float, hold_frames: int = 8) -> np.ndarray:
    """Per-frame weight ``[frames]`` 0..1 of the noise gate: 0 where a frame's neighbourhood is quiet."""
    loud = maximum_filter1d((db > gate_db).astype(np.float32), 2 * hold_frames + 1)
    return np.clip(gaussian_filter1d(loud, 2.0), 0, 1)


def gate(curves: np.ndarray, audio: np.ndarray, gate_db: float = -60.0, hold_frames: int = 8) -> np.ndarray:
    """Noise gate: frames whose neighbourhood (``hold_frames``) is below ``gate_db`` dBFS go to rest."""
    return curves * _gate_weight(frame_db(audio, len(curves)), gate_db, hold_frames)[:, None]


def run_100hz(audio: np.ndarray, model: UNet1D, bf16: bool = False, gate_db: float = -60.0
              ) -> tuple[np.ndarray, np.ndarray | None]:
    """What :func:`animate` computes at 100 Hz from a whole ``[samples]`` signal, by the same streamed path:
    the gated curves ``[frames, N_CONTROLS]`` and, for a model with a cue head, its mouth shapes ``[frames]``
    (else ``None``)."""
    return _run([audio], model, bf16, gate_db)


def _run(blocks: Iterable[np.ndarray], model: UNet1D, bf16: bool, gate_db: float | None,
         progress: Callable[[float], None] | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """:func:`predict_stream`, then the noise gate on the curves (in place: hours of curves are not copied)
    and a cue head's shapes (rest where the gate holds the face): ``(curves [frames, n_out] at 100 Hz,
    shapes [frames] or None)``."""
    c, energy = predict_stream(blocks, model, bf16=bf16, progress=progress)
    n = model.cfg.n_out
    w = _gate_weight(_db_of(energy, len(c)), gate_db) if gate_db is not None and gate_db > -200 else None
    curves = c[:, :n]
    if w is not None:
        np.multiply(curves, w[:, None], out=curves)
    return curves, (head_shapes(c[:, n:], w) if model.cfg.n_cues else None)


def animate(audio: np.ndarray | Iterable[np.ndarray], model: UNet1D | None = None, fps: float = 30.0,
            sharpen: float = 0.0, sharpen_width: float = 2.0, smooth: float = 0.0, gate_db: float = -60.0,
            bf16: bool = False, progress: Callable[[float], None] | None = None) -> Curves:
    """Curves at ``fps`` from mono 16 kHz audio: one array ``[samples]``, or consecutive blocks of it
    (:func:`perfcap.speech.audio.stream`: a file of any length in bounded memory). The shipped model by
    default. Memory beyond one chunk of audio: the curves at 100 Hz and one float per 10 ms. A model with a
    cue head also gives its Rhubarb mouth cues, in ``metadata["mouthCues"]`` (what the exports write)."""
    model = model or get_model()
    if isinstance(audio, np.ndarray):
        if len(audio) == 0:
            raise PerfcapError("no audio samples")
        audio = [audio]
    curves100, shapes = _run(audio, model, bf16, gate_db, progress)
    curves = postprocess(curves100, FPS, fps, sharpen, sharpen_width, smooth)
    if shapes is not None:
        at = np.minimum((np.arange(len(curves.values)) * FPS / fps).round().astype(np.int64), len(shapes) - 1)
        curves.metadata["mouthCues"] = shapes_to_cues(shapes[at], fps)
    return curves


def head_shapes(logits: np.ndarray, weight: np.ndarray | None = None) -> np.ndarray:
    """Mouth shapes ``[frames]`` (``<U1``) from a cue head's logits ``[frames, 9]``: the likeliest, and rest
    (``X``) where the noise gate's ``weight [frames]`` has the face at rest (under one half)."""
    out = np.array(list(CUE_SHAPES))[np.asarray(logits).argmax(1)]
    if weight is not None:
        out[weight < 0.5] = "X"
    return out


def animate_file(path: str | Path, model: UNet1D | None = None, fps: float = 30.0, sharpen: float = 0.0,
                 sharpen_width: float = 2.0, smooth: float = 0.0, gate_db: float = -60.0, bf16: bool = False,
                 progress: bool = False) -> Curves:
    """:func:`animate` of an audio file read block by block (:func:`perfcap.speech.audio.stream`), so an
    hours-long file runs in bounded memory; ``progress``: a bar with the ETA on stderr, in audio seconds.
    What ``perfcap speech animate`` runs."""
    import sys

    from tqdm import tqdm

    from perfcap.speech import audio as audio_mod

    import itertools

    blocks = audio_mod.stream(path)
    blocks = itertools.chain([next(blocks)], blocks)  # a file that cannot be read fails before the bar shows
    total = audio_mod.duration_s(path)
    fmt = "{l_bar}{bar}| {n:.0f}/{total:.0f} s of audio [{elapsed}<{remaining}]" if total else None
    with tqdm(total=total, unit="s", desc="speech animate", file=sys.stderr, disable=not progress,
              bar_format=fmt) as bar:
        # the header's length and the resampled samples may differ by a few: the bar stops at its total
        return animate(blocks, model, fps, sharpen, sharpen_width, smooth, gate_db, bf16,
                       progress=lambda s: bar.update(min(s, bar.total - bar.n) if bar.total else s))


def postprocess(c100: np.ndarray, src_fps: float, fps: float, sharpen: float = 0.0, sharpen_width: float = 2.0,
                smooth: float = 0.0, names: list[str] | None = None) -> Curves:
    """Resample ``[frames, C]`` curves from ``src_fps`` to ``fps`` (anti-aliased), smooth, sharpen, clip."""
    if fps <= 0:
        raise PerfcapError(f"fps must be positive (got {fps})")
    c = np.asarray(c100, np.float32)  # float32 all through: hours of curves at 100 Hz stay small
    if fps < src_fps:
        c = gaussian_filter1d(c, 0.35 * src_fps / fps, axis=0, mode="nearest")
    curves = Curves(names or CONTROLS, c, src_fps).resample(fps)
    v = curves.values
    if smooth > 0:
        v = filters.smooth(v, smooth)
    if sharpen != 0:
        v = filters.sharpen(v, sharpen, sharpen_width)
    curves.values = np.clip(v, 0, 1).astype(np.float32)
    return curves
