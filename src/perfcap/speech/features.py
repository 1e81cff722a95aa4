"""Audio features for the U-Net: 13 MFCC (c0 replaced by log energy) + deltas + delta-deltas = 39 per frame.

Frames: 25 ms Hann window (400 samples at 16 kHz, FFT 512), **hop 10 ms (160 samples), 100 frames/s**; frame
``k`` is centred at ``k * 10 ms`` (the signal is zero-padded by half a window at both ends), so a file of
``n`` samples has ``n // 160 + 1`` frames. 40 mel bands 20..7600 Hz (Slaney, equal to ``librosa.filters.mel``),
log with a 1e-6 floor, orthonormal DCT-II. Deltas: regression over +-2 frames (HTK). Computed with torch
(STFT as a matmul-free ``torch.stft``), which is faster than librosa on long files and gives the same values
as ``librosa.feature.mfcc`` up to the energy channel and the padding mode.
"""

from __future__ import annotations

import functools

import numpy as np
import torch

SR = 16000
HOP = 160
WIN = 400
N_FFT = 512
N_MELS = 40
N_MFCC = 13
N_FEATURES = 3 * N_MFCC
FPS = SR / HOP  # 100.0


def _hz_to_mel(f: np.ndarray) -> np.ndarray:
    f = np.asarray(f, dtype=np.float64)
    f_sp, min_log_hz, logstep = 200.0 / 3, 1000.0, np.log(6.4) / 27.0
    m = f / f_sp
    return np.where(f >= min_log_hz, min_log_hz / f_sp + np.log(np.maximum(f, 1e-10) / min_log_hz) / logstep, m)


def _mel_to_hz(m: np.ndarray) -> np.ndarray:
    m = np.asarray(m, dtype=np.float64)
    f_sp, min_log_hz, logstep = 200.0 / 3, 1000.0, np.log(6.4) / 27.0
    min_log_mel = min_log_hz / f_sp
    return np.where(m >= min_log_mel, min_log_hz * np.exp(logstep * (m - min_log_mel)), f_sp * m)


def mel_filters(sr: int = SR, n_fft: int = N_FFT, n_mels: int = N_MELS, fmin: float = 20.0,
                fmax: float = 7600.0) -> np.ndarray:
    """Slaney-style mel filterbank ``[n_mels, n_fft // 2 + 1]``, equal to ``librosa.filters.mel`` (default
    ``htk=False, norm="slaney"``), without importing librosa (a second of start-up)."""
    fftfreqs = np.linspace(0, sr / 2, 1 + n_fft // 2)
    mel_f = _mel_to_hz(np.linspace(_hz_to_mel(fmin), _hz_to_mel(fmax), n_mels + 2))
    fdiff = np.diff(mel_f)
    ramps = mel_f[:, None] - fftfreqs[None, :]
    lower = -ramps[:-2] / fdiff[:-1, None]
    upper = ramps[2:] / fdiff[1:, None]
    w = np.maximum(0, np.minimum(lower, upper))
    w *= (2.0 / (mel_f[2:n_mels + 2] - mel_f[:n_mels]))[:, None]
    return w.astype(np.float32)


@functools.lru_cache(maxsize=1)
def _mats() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    from scipy.fft import dct

    mel = torch.from_numpy(mel_filters())
    d = torch.from_numpy(dct(np.eye(N_MELS), type=2, norm="ortho", axis=0)[:N_MFCC]).float()  # [13, 40]
    win = torch.hann_window(WIN, periodic=True)
    return mel, d, win


def _deltas(x: torch.Tensor, n: int = 2) -> torch.Tensor:
    """HTK regression deltas along frames of ``x`` ``[frames, c]`` (edges replicated)."""
    T = x.shape[0]
    xp = torch.cat([x[:1].expand(n, -1), x, x[-1:].expand(n, -1)], 0)
    den = 2 * sum(i * i for i in range(1, n + 1))
    out = torch.zeros_like(x)
    for i in range(1, n + 1):
        out += i * (xp[n + i:n + i + T] - xp[n - i:n - i + T])
    return out / den


def mfcc_frames(audio: np.ndarray | torch.Tensor) -> torch.Tensor:
    """Static coefficients ``[frames, 13]`` of mono 16 kHz audio ``[samples]`` (c0 = log frame energy)."""
    x = torch.as_tensor(np.asarray(audio, dtype=np.float32)) if not torch.is_tensor(audio) else audio.float()
    mel, d, win = _mats()
    x = torch.nn.functional.pad(x, (N_FFT // 2, N_FFT // 2))
    spec = torch.stft(x, N_FFT, HOP, WIN, win, center=False, return_complex=True)  # [257, frames]
    power = spec.real ** 2 + spec.imag ** 2
    logmel = torch.log(mel @ power + 1e-6)  # [40, frames]
    c = (d @ logmel).T  # [frames, 13]
    energy = torch.log(power.sum(0) / N_FFT + 1e-8)
    c[:, 0] = energy
    return c


def mfcc(audio: np.ndarray) -> np.ndarray:
    """Features ``[frames, 39]`` float32 of mono 16 kHz audio ``[samples]``: MFCC, deltas, delta-deltas.

    ``frames = len(audio) // 160 + 1`` (100 per second). Empty audio gives ``[1, 39]`` of silence features.
    """
    with torch.no_grad():
        a = np.asarray(audio, np.float32)
        c = mfcc_frames(a)
        n = len(a) // HOP + 1
        c = c[:n]
        d1 = _deltas(c)
        d2 = _deltas(d1)
        return torch.cat([c, d1, d2], 1).numpy()
