"""Audio input: any WAV/FLAC/OGG/AIFF (soundfile) or other container (PyAV), any rate, mono or stereo,
to mono float32 at 16 kHz, read and resampled in blocks so long files stay small in memory.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path
from typing import Iterator

import numpy as np

from perfcap.errors import PerfcapError

SR = 16000
BLOCK = 1 << 20  # frames per read block
# Sample rates a recording can have. A damaged header's 1 Hz would be resampled 16,000 times up: a
# 120 KB file became 960 M samples (11 GB) before this check.
MIN_RATE, MAX_RATE = 1000, 768000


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


def _checked(path: str | os.PathLike) -> Path:
    from perfcap.errors import no_such

    p = Path(path)
    if not p.exists():
        raise no_such(p, hint="an audio file")
    if p.is_dir():
        raise PerfcapError(f"{p} is a folder, not an audio file")
    if p.stat().st_size == 0:
        raise PerfcapError(f"{p}: empty file (0 bytes)")
    _check_wav_truncated(p)
    return p


def stream(path: str | os.PathLike) -> Iterator[np.ndarray]:
    """Read an audio file as consecutive blocks of mono float32 ``[samples]`` at 16 kHz (:data:`SR`), -1..1,
    about :data:`BLOCK` samples of the source each: a file of any length is read holding one block.

    The same clear :class:`PerfcapError` as :func:`load` for a missing, empty, truncated or non-audio file
    (raised by the first ``next``), and for NaN or infinite samples (by the block holding them).
    """
    p = _checked(path)
    import soundfile as sf

    try:
        f = sf.SoundFile(str(p))
    except (RuntimeError, sf.LibsndfileError) as e:
        yield from _checked_blocks(p, _stream_av(p, e))
        return
    with f:
        _check_rate(p, f.samplerate)
        raw = f.blocks(BLOCK, dtype="float32", always_2d=True)
        try:
            yield from _checked_blocks(p, _resampled(raw, f.samplerate))
        except (RuntimeError, sf.LibsndfileError) as e:  # damaged past its header
            raise PerfcapError(f"{p}: damaged audio data ({str(e)[:120]})") from None


def _check_rate(p: Path, rate) -> None:
    if not MIN_RATE <= (rate or 0) <= MAX_RATE:
        raise PerfcapError(f"{p}: sample rate {rate} Hz is outside {MIN_RATE} .. {MAX_RATE} Hz (a damaged header?)")


def duration_s(path: str | os.PathLike) -> float | None:
    """The file's length in seconds, from its header (``None`` where the container does not say)."""
    import soundfile as sf

    try:
        i = sf.info(str(path))
        return i.frames / i.samplerate if i.samplerate > 0 else None
    except (RuntimeError, sf.LibsndfileError):
        return None


def _resampled(blocks, sr_in: int) -> Iterator[np.ndarray]:
    """Downmix ``[n, channels]`` blocks at ``sr_in`` and resample them to 16 kHz as a stream."""
    import soxr

    rs = soxr.ResampleStream(sr_in, SR, 1, dtype="float32", quality="HQ") if sr_in != SR else None
    for b in blocks:
        b = np.asarray(b, dtype=np.float32)
        if b.ndim == 2:
            b = b.mean(axis=1)
        yield rs.resample_chunk(b) if rs is not None else b
    if rs is not None:
        yield rs.resample_chunk(np.zeros(0, np.float32), last=True)


def _checked_blocks(p: Path, blocks) -> Iterator[np.ndarray]:
    n = 0
    for b in blocks:
        if not np.isfinite(b).all():
            raise PerfcapError(f"{p}: audio holds NaN or infinite samples")
        n += len(b)
        if len(b):
            yield b
    if n == 0:
        raise PerfcapError(f"{p}: audio file holds no samples")


def load(path: str | os.PathLike) -> np.ndarray:
    """Read an audio file as mono float32 ``[samples]`` at 16 kHz (:data:`SR`), -1..1.

    Clear :class:`PerfcapError` for a missing, empty, truncated or non-audio file, and for an audio file
    with no samples. Silence is valid input (returns zeros). Long files: :func:`stream`.
    """
    d = duration_s(path) if Path(path).is_file() else None
    # the header's length, so there is usually no regrowth; but no more than the file's bytes could hold
    # (16 samples a byte: 8 kHz 16-bit PCM gives 1, well-compressed FLAC a few): a damaged length is no
    # reason to allocate gigabytes
    cap = 16 * Path(path).stat().st_size + 4096 if d else 0
    out = np.empty(min(int(d * SR) + 4096, cap) if d else 0, np.float32)
    pos = 0
    for b in stream(path):  # into one growing array: no list of blocks beside the result
        if pos + len(b) > len(out):
            out = np.concatenate([out[:pos], np.empty(max(len(b), pos // 2) + 4096, np.float32)])
        out[pos:pos + len(b)] = b
        pos += len(b)
    return out[:pos]


def _stream_av(p: Path, first_error: Exception) -> Iterator[np.ndarray]:
    try:
        import av
    except ImportError:  # pragma: no cover
        raise PerfcapError(f"{p}: not a readable audio file ({first_error})") from None
    try:
        with av.open(str(p)) as c:
            if not c.streams.audio:
                raise PerfcapError(f"{p}: no audio stream in the file")
            st = c.streams.audio[0]
            _check_rate(p, st.rate)
            resampler = av.AudioResampler(format="flt", layout="mono", rate=SR)
            for frame in c.decode(st):
                for fr in resampler.resample(frame):
                    yield fr.to_ndarray().reshape(-1).astype(np.float32)
            for fr in resampler.resample(None):
                yield fr.to_ndarray().reshape(-1).astype(np.float32)
    except PerfcapError:
        raise
    except Exception as e:  # av raises many types for non-media input
        raise PerfcapError(f"{p}: not a readable audio file ({type(e).__name__}: {str(e)[:120]})") from None


def resample(x: np.ndarray, sr_in: int, sr_out: int = SR) -> np.ndarray:
    """Resample mono ``[samples]`` float audio (soxr, high quality)."""
    import soxr

    if sr_in == sr_out:
        return np.asarray(x, np.float32)
    return soxr.resample(np.asarray(x, np.float32), sr_in, sr_out, quality="HQ").astype(np.float32)
