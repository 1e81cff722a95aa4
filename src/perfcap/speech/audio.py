"""Audio input: any WAV/FLAC/OGG/AIFF (soundfile) or other container (PyAV), any rate, mono or stereo,
to mono float32 at 16 kHz, read and resampled in blocks so long files stay small in memory.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np

from perfcap.errors import PerfcapError

SR = 16000
BLOCK = 1 << 20  # frames per read block


def _check_wav_truncated(p: Path) -> None:
    """A RIFF/WAVE file whose data chunk declares more bytes than the file holds is truncated."""
    with open(p, "rb") as f:
        head = f.read(12)
        if len(head) < 12 or head[:4] not in (b"RIFF", b"RF64") or head[8:12] != b"WAVE":
            return
        size = os.path.getsize(p)
        pos = 12
        while True:
            ch = f.read(8)
            if len(ch) < 8:
                return
            cid, clen = ch[:4], struct.unpack("<I", ch[4:])[0]
            pos += 8
            if cid == b"data":
                if head[:4] == b"RIFF" and clen != 0xFFFFFFFF and pos + clen > size + 1:
                    raise PerfcapError(
                        f"{p}: truncated WAV file (data chunk declares {clen} bytes, file holds {size - pos})"
                    )
                return
            pos += clen + (clen & 1)
            f.seek(pos)


def _resample_blocks(blocks, sr_in: int, n_in: int) -> np.ndarray:
    """Downmix and resample blocks into one preallocated 16 kHz array (no second full-length copy)."""
    import soxr

    cap = int(n_in * SR / sr_in) + 4096
    out = np.empty(cap, np.float32)
    pos = 0
    rs = soxr.ResampleStream(sr_in, SR, 1, dtype="float32", quality="HQ") if sr_in != SR else None

    def put(y: np.ndarray) -> None:
        nonlocal out, pos
        if pos + len(y) > len(out):
            out = np.concatenate([out[:pos], np.empty(len(y) + 4096, np.float32)])
        out[pos:pos + len(y)] = y
        pos += len(y)

    for b in blocks:
        b = np.asarray(b, dtype=np.float32)
        if b.ndim == 2:
            b = b.mean(axis=1)
        put(rs.resample_chunk(b) if rs is not None else b)
    if rs is not None:
        put(rs.resample_chunk(np.zeros(0, np.float32), last=True))
    return out[:pos]


def load(path: str | os.PathLike) -> np.ndarray:
    """Read an audio file as mono float32 ``[samples]`` at 16 kHz (:data:`SR`), -1..1.

    Clear :class:`PerfcapError` for a missing, empty, truncated or non-audio file, and for an audio file
    with no samples. Silence is valid input (returns zeros).
    """
    p = Path(path)
    if not p.exists():
        raise PerfcapError(f"audio file not found: {p}")
    if p.is_dir():
        raise PerfcapError(f"{p} is a folder, not an audio file")
    if p.stat().st_size == 0:
        raise PerfcapError(f"{p}: empty file (0 bytes)")
    _check_wav_truncated(p)
    import soundfile as sf

    try:
        with sf.SoundFile(str(p)) as f:
            sr = f.samplerate
            x = _resample_blocks(f.blocks(BLOCK, dtype="float32", always_2d=True), sr, f.frames)
    except (RuntimeError, sf.LibsndfileError) as e:
        x = _load_av(p, e)
    if len(x) == 0:
        raise PerfcapError(f"{p}: audio file holds no samples")
    if not np.isfinite(x).all():
        raise PerfcapError(f"{p}: audio holds NaN or infinite samples")
    return x


def _load_av(p: Path, first_error: Exception) -> np.ndarray:
    try:
        import av
    except ImportError:  # pragma: no cover
        raise PerfcapError(f"{p}: not a readable audio file ({first_error})") from None
    try:
        with av.open(str(p)) as c:
            if not c.streams.audio:
                raise PerfcapError(f"{p}: no audio stream in the file")
            st = c.streams.audio[0]
            resampler = av.AudioResampler(format="flt", layout="mono", rate=SR)
            chunks = []
            for frame in c.decode(st):
                for fr in resampler.resample(frame):
                    chunks.append(fr.to_ndarray().reshape(-1))
            for fr in resampler.resample(None):
                chunks.append(fr.to_ndarray().reshape(-1))
    except PerfcapError:
        raise
    except Exception as e:  # av raises many types for non-media input
        raise PerfcapError(f"{p}: not a readable audio file ({type(e).__name__}: {str(e)[:120]})") from None
    return np.concatenate(chunks).astype(np.float32) if chunks else np.zeros(0, np.float32)


def resample(x: np.ndarray, sr_in: int, sr_out: int = SR) -> np.ndarray:
    """Resample mono ``[samples]`` float audio (soxr, high quality)."""
    import soxr

    if sr_in == sr_out:
        return np.asarray(x, np.float32)
    return soxr.resample(np.asarray(x, np.float32), sr_in, sr_out, quality="HQ").astype(np.float32)
