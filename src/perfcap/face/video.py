"""Frame-accurate video reading (PyAV), plus a small writer for overlays.

Frames are numbered 0, 1, 2, ... in presentation order from the start of the file; frame ``i`` is the
``i``-th decoded picture (reading from a later frame seeks and numbers frames by their timestamps, which
agrees for constant-frame-rate video; the tests check it on franck). Images are ``uint8`` arrays
``[height, width, 3]`` in RGB order.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from perfcap.errors import PerfcapError, no_such


@dataclass(frozen=True)
class VideoInfo:
    """``fps`` frames per second, ``n_frames`` (from the container; may be 0 when unknown), size in pixels."""

    path: str
    fps: float
    n_frames: int
    width: int
    height: int


def _open(path: str | os.PathLike):
    import av

    p = Path(path)
    if not p.exists():
        raise no_such(p, hint="a video")
    try:
        c = av.open(str(p))
    except Exception as e:  # av raises many types (InvalidDataError, ...)
        raise PerfcapError(f"cannot read video {p}: {e}") from None
    if not c.streams.video:
        c.close()
        raise PerfcapError(f"no video stream in {p}")
    return c


def video_info(path: str | os.PathLike) -> VideoInfo:
    """Basic facts about a video file; a clear error for a missing or unreadable one."""
    c = _open(path)
    try:
        s = c.streams.video[0]
        cc = s.codec_context
        if cc is None or not (0 < cc.width < 1 << 15 and 0 < cc.height < 1 << 15):
            raise PerfcapError(f"cannot read video {path}: no picture size in its video stream (damaged header?)")
        fps = float(s.average_rate or s.guessed_rate or 0)
        fps = fps if 0 < fps < 1e4 else 24.0  # a damaged or missing rate: the film default
        return VideoInfo(str(path), fps, max(int(s.frames or 0), 0), int(cc.width), int(cc.height))
    finally:
        c.close()


def iter_frames(
    path: str | os.PathLike, start: int = 0, stop: int | None = None, step: int = 1, gray: bool = False,
    seek: bool = True,
) -> Iterator[tuple[int, np.ndarray]]:
    """Yield ``(index, image)`` for frames ``start, start+step, ...`` below ``stop``.

    With ``seek`` and ``start`` > 0 it jumps to the keyframe before ``start`` and numbers frames by their
    timestamps (``round((pts - first_pts) * time_base * fps)``), which is exact for constant-rate video;
    otherwise (or when timestamps are missing) it decodes from the first frame and counts. ``image`` is
    ``[H, W, 3]`` RGB ``uint8``, or ``[H, W]`` when ``gray``. A decode error in the middle of a file raises
    ``PerfcapError`` naming the frame.
    """
    import av

    c = _open(path)
    fmt = "gray" if gray else "rgb24"
    i = -1
    try:
        s = c.streams.video[0]
        s.thread_type = "AUTO"
        fps = float(s.average_rate or 0)
        tb = float(s.time_base) if s.time_base else 0.0
        first = s.start_time if s.start_time is not None else 0
        use_pts = seek and start > 0 and fps > 0 and tb > 0
        if use_pts:
            try:
                c.seek(int(first + (start - 1) / fps / tb), backward=True, any_frame=False, stream=s)
            except (av.error.FFmpegError, OverflowError):  # a damaged index or timestamps: count from the start
                yield from iter_frames(path, start, stop, step, gray, seek=False)
                return
        try:
            for frame in c.decode(s):
                if use_pts and frame.pts is not None:
                    prev, i = i, int(round((frame.pts - first) * tb * fps))
                    if prev >= 0 and i <= prev:  # pictures come in presentation order: damaged timestamps
                        raise PerfcapError(f"{path}: frame timestamps do not increase after frame {prev} "
                                           "(a damaged file)")
                else:
                    if use_pts:  # no timestamps after all: start over and count
                        yield from iter_frames(path, start, stop, step, gray, seek=False)
                        return
                    i += 1
                if stop is not None and i >= stop:
                    break
                if i < start or (i - start) % step:
                    continue
                yield i, frame.to_ndarray(format=fmt)
        except PerfcapError:
            raise
        except Exception as e:
            raise PerfcapError(f"cannot decode {path} after frame {i}: {e}") from None
    finally:
        c.close()
    if i < 0:
        raise PerfcapError(f"no frames could be decoded from {path}")


def read_frames(
    path: str | os.PathLike, frames: np.ndarray | list[int] | None = None, gray: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Read the given frame indices (all frames when ``None``) into memory.

    Returns ``(indices [N] int64, images [N, H, W, 3] uint8)`` (``[N, H, W]`` when ``gray``). Raises
    ``PerfcapError`` when an index is past the end of the video.
    """
    want = None if frames is None else np.unique(np.asarray(frames, dtype=np.int64))
    if want is not None and len(want) == 0:
        raise PerfcapError("no frames requested")
    stop = None if want is None else int(want[-1]) + 1
    wanted = None if want is None else set(want.tolist())
    idx, imgs = [], []
    first = 0 if want is None else int(want[0])
    for i, img in iter_frames(path, first, stop, 1, gray=gray):
        if wanted is None or i in wanted:
            idx.append(i)
            imgs.append(img)
    if want is not None and len(idx) != len(want):
        n = (idx[-1] + 1) if idx else 0
        raise PerfcapError(f"{path} has {n} decodable frames; asked for frame {int(want[-1])}")
    return np.asarray(idx, np.int64), np.stack(imgs)


class VideoWriter:
    """Write RGB ``uint8`` frames ``[H, W, 3]`` to an H.264 (or MPEG-4 fallback) file with PyAV."""

    def __init__(self, path: str | os.PathLike, fps: float, width: int, height: int):
        import av
        from fractions import Fraction

        self.c = av.open(str(path), "w")
        rate = Fraction(fps).limit_denominator(1001)
        try:
            self.s = self.c.add_stream("libx264", rate=rate)
            self.s.options = {"crf": "20", "preset": "veryfast"}
        except Exception:
            self.s = self.c.add_stream("mpeg4", rate=rate)
        self.s.width, self.s.height = width + (width % 2), height + (height % 2)
        self.s.pix_fmt = "yuv420p"

    def write(self, rgb: np.ndarray) -> None:
        import av

        h, w = self.s.height, self.s.width
        if rgb.shape[0] != h or rgb.shape[1] != w:
            pad = np.zeros((h, w, 3), np.uint8)
            pad[: rgb.shape[0], : rgb.shape[1]] = rgb
            rgb = pad
        for pkt in self.s.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")):
            self.c.mux(pkt)

    def close(self) -> None:
        for pkt in self.s.encode():
            self.c.mux(pkt)
        self.c.close()

    def __enter__(self) -> "VideoWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
