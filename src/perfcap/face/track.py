"""Track landmarks through a video with a trained model.

Per frame: the crop comes from the previous frame's landmarks (smoothed by :class:`CropStabilizer`);
the network gives landmarks and a face score; a score below ``min_score`` (or a landmark box that no
longer fits the crop) marks the frame *lost* - its points are NaN, never invented - and the next frame
is searched anew (also on the first frame): a grid of windows scored by the network's own face score,
the best re-centred on their predictions (:meth:`Tracker.acquire`); no external detector.
After tracking, a one-euro filter (:func:`perfcap.anim.filters.one_euro`, restarted at every loss) removes
jitter; ``smooth`` sets its strength (0: off).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from perfcap.anim.filters import one_euro
from perfcap.errors import PerfcapError, check_suffix
from perfcap.face.augment import normalize, to_gray
from perfcap.face.crop import Crop, CropStabilizer, crop_from_points, crop_matrix, from_crop, search_windows, warp
from perfcap.face.labels import Labels, save_labels
from perfcap.face.train import load_model, progress_bar
from perfcap.face.video import VideoWriter, iter_frames, video_info
from perfcap.modelfile import inference_net


def smooth_params(strength: float) -> tuple[float, float]:
    """One-euro ``(min_cutoff_hz, beta)`` for a strength ``S`` > 0: cutoff ``8/S`` Hz at rest, and a speed
    coefficient ``0.2/S`` (per px/s) that opens the filter in fast motion. ``S = 1`` (the default) is light:
    on franck's validation split it cuts still-face jitter by 12 % for +0.001 NME; ``S = 4`` is strong
    (cutoff 2 Hz; lags a talking mouth: +0.008 NME)."""
    return 8.0 / strength, 0.2 / strength


def filter_points(points: np.ndarray, found: np.ndarray, fps: float, strength: float) -> np.ndarray:
    """One-euro filter of ``points`` ``[N, K, 2]`` (frames consecutive) restarted after lost frames."""
    if strength <= 0 or len(points) == 0:
        return points.copy()
    mc, beta = smooth_params(strength)
    n, k, _ = points.shape
    out = one_euro(points.reshape(n, -1), fps, mc, beta, 1.0, valid=found).reshape(n, k, 2)
    out[~found] = np.nan
    return out.astype(np.float32)


@dataclass
class TrackResult:
    """``frames`` [N], ``points`` [N, K, 2] filtered px (NaN where lost), ``raw`` unfiltered, ``found`` [N],
    ``score`` [N] face probability, ``crops`` [N, 4] (cx, cy, size, angle) used, ``fps`` of the video,
    ``fps_processing`` frames per second of the whole loop (decode included)."""

    frames: np.ndarray
    points: np.ndarray
    raw: np.ndarray
    found: np.ndarray
    score: np.ndarray
    crops: np.ndarray
    fps: float
    width: int
    height: int
    fps_processing: float
    meta: dict = field(default_factory=dict)

    def labels(self, raw: bool = False) -> Labels:
        return Labels(self.frames, self.raw if raw else self.points, self.found, self.score, self.width,
                      self.height, self.fps, dict(self.meta))


class Tracker:
    """A loaded model plus tracking state. ``infer(rgb, crop)`` runs one crop; ``track_video`` a file."""

    def __init__(self, model_path: str | os.PathLike, threads: int = 1, smooth: float = 1.0,
                 min_score: float = 0.5, bf16: bool = False):
        torch.set_num_threads(threads)
        self.model, self.pkg = load_model(model_path)
        self.model_path = str(model_path)
        self.size = self.model.cfg.size
        self.smooth, self.min_score, self.bf16 = smooth, min_score, bf16
        self.net = inference_net(self.model, torch.zeros(1, 1, self.size, self.size)) if not bf16 else self.model

    def infer(self, rgb: np.ndarray, crop: Crop) -> tuple[np.ndarray, float]:
        """Landmarks ``[K, 2]`` in source pixels and face probability for one crop of ``rgb``."""
        m = crop_matrix(crop, self.size)
        x = torch.from_numpy(normalize(cv2.cvtColor(warp(rgb, m, self.size), cv2.COLOR_RGB2GRAY)))[None, None]
        with torch.inference_mode():
            if self.bf16:
                with torch.autocast("cpu", dtype=torch.bfloat16):
                    p, logit = self.net(x)
            else:
                p, logit = self.net(x)
        q = (p[0].float().numpy() + 1) * (0.5 * (self.size - 1))
        return from_crop(q, m), 1.0 / (1.0 + float(np.exp(-float(logit[0]))))

    def infer_batch(self, rgb: np.ndarray, crops: list[Crop]) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`infer` for many crops of one frame: ``([C, K, 2] px, [C] probability)``."""
        ms = [crop_matrix(c, self.size) for c in crops]
        g = to_gray(rgb)
        x = np.stack([normalize(warp(g, m, self.size)) for m in ms])
        with torch.inference_mode():
            p, logit = self.model(torch.from_numpy(x)[:, None])
        q = (p.numpy() + 1) / 2 * (self.size - 1)
        return np.stack([from_crop(q[j], m) for j, m in enumerate(ms)]), torch.sigmoid(logit).numpy()

    def acquire(self, rgb: np.ndarray) -> tuple[Crop | None, np.ndarray | None, float]:
        """Find the face anew (first frame, after a loss): score a grid of windows with the network,
        then re-centre the best three on their own predictions three times; keep the best."""
        wins = search_windows(rgb.shape[1], rgb.shape[0])
        _, sc = self.infer_batch(rgb, wins)
        best = (None, None, 0.0)
        for j in np.argsort(-sc)[:3]:
            c = wins[j]
            for _ in range(3):
                pts, s = self.infer(rgb, c)
                if not np.isfinite(pts).all():
                    break
                c = crop_from_points(pts)
            if s > best[2] and self.plausible(pts, c):
                best = (c, pts, s)
        return best

    def plausible(self, pts: np.ndarray, crop: Crop) -> bool:
        r = crop_from_points(pts).size / crop.size
        return bool(np.isfinite(pts).all() and 0.6 < r < 1.6)

    def track_frames(self, frames, n_points: int | None = None):
        """Generator over ``(index, rgb)`` pairs yielding ``(index, raw_points or None, score, crop)``."""
        stab = CropStabilizer()
        crop: Crop | None = None
        for i, rgb in frames:
            if crop is None:
                c0, pts, sc = self.acquire(rgb)
                if c0 is None or sc < self.min_score:
                    yield i, None, sc, None
                    continue
                stab.reset()
                crop = stab.update(c0)
            used = crop
            pts, sc = self.infer(rgb, crop)
            if sc < self.min_score or not self.plausible(pts, crop):
                crop = None
                yield i, None, sc, used
                continue
            crop = stab.update(crop_from_points(pts))
            yield i, pts, sc, used

    def track_video(self, video: str | os.PathLike, start: int = 0, stop: int | None = None,
                    progress: bool = False, overlay: str | os.PathLike | None = None) -> TrackResult:
        """Track frames ``start .. stop-1`` of ``video``; optionally write an overlay video."""
        info = video_info(video)
        k = self.model.cfg.n_points
        # one row per frame in arrays that grow by half when full: an hour of video is a few arrays, not
        # a list of objects per frame
        cap = max(16, (stop or info.n_frames or 0) - start)
        idx, score = np.zeros(cap, np.int64), np.zeros(cap, np.float32)
        raw, crops = np.full((cap, k, 2), np.nan, np.float32), np.full((cap, 4), np.nan)
        n = 0
        bar = progress_bar(max((stop or info.n_frames or 0) - start, 0) or None, "face track") if progress else None
        t0 = time.time()
        for i, pts, sc, c in self.track_frames(iter_frames(video, start, stop)):
            if n == len(idx):
                idx, score, raw, crops = _grown(idx), _grown(score), _grown(raw), _grown(crops)
            idx[n], score[n] = i, sc
            if pts is not None:
                raw[n] = pts
            if c is not None:
                crops[n] = c.as_array()
            n += 1
            if bar is not None:
                bar.update(1)
        dt = time.time() - t0
        if bar is not None:
            bar.close()
        if not n:
            raise PerfcapError(f"{video}: no frames in the range {start}..{stop}")
        raw_a = raw[:n]
        found = np.isfinite(raw_a).all(axis=(1, 2))
        pts_f = filter_points(raw_a, found, info.fps, self.smooth)
        res = TrackResult(idx[:n], pts_f, raw_a, found, score[:n], crops[:n],
                          info.fps, info.width, info.height, n / max(dt, 1e-9),
                          {"model": Path(self.model_path).name, "video": Path(video).name, "smooth": self.smooth,
                           "landmark_set": self.pkg.get("meta", {}).get("labels_meta", {}).get("landmark_set")})
        if overlay:
            write_overlay(video, res, overlay)
        return res


def _grown(a: np.ndarray) -> np.ndarray:
    """``a`` with half as many rows again, the new ones 0 (integers) or NaN."""
    more = np.full((len(a) // 2 + 16,) + a.shape[1:], 0 if a.dtype.kind in "iu" else np.nan, a.dtype)
    return np.concatenate([a, more])


def draw(rgb: np.ndarray, pts: np.ndarray | None, found: bool, frame: int) -> np.ndarray:
    """Frame with landmarks drawn (green), or a red LOST tag."""
    img = np.ascontiguousarray(rgb.copy())
    if found and pts is not None:
        for x, y in pts:
            cv2.circle(img, (int(round(x)), int(round(y))), 1, (0, 255, 0), -1, cv2.LINE_AA)
    else:
        cv2.putText(img, "LOST", (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 0, 0), 2)
    cv2.putText(img, str(frame), (8, img.shape[0] - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1)
    return img


def write_overlay(video: str | os.PathLike, res: TrackResult, out: str | os.PathLike) -> Path:
    from perfcap.anim.io import atomic_path

    row = {int(f): r for r, f in enumerate(res.frames)}
    with atomic_path(out, [video]) as tmp:
        with VideoWriter(tmp, res.fps, res.width, res.height) as w:
            for i, rgb in iter_frames(video, int(res.frames[0]), int(res.frames[-1]) + 1):
                r = row[i]
                w.write(draw(rgb, res.points[r], bool(res.found[r]), i))
    return Path(out)


def write_outputs(res: TrackResult, out: str | os.PathLike, inputs=()) -> list[Path]:
    """Write ``out`` (.csv or .json) and its sibling of the other format. Returns both paths."""
    p = Path(out)
    check_suffix(p, (".csv", ".json"))
    other = p.with_suffix(".json" if p.suffix.lower() == ".csv" else ".csv")
    lab = res.labels()
    for q in (p, other):
        save_labels(lab, q, inputs=list(inputs))
    return [p, other]
