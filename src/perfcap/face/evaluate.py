"""Evaluation on a time split: NME (mean point error / outer inter-ocular distance), failure rate
(NME > 0.08, lost frames counted as failures), jitter on still stretches, speed, the labeller floor
(how far a second labeller is from the labels), bf16 vs fp32 inference, and robustness under strong
changes of conditions (:func:`perfcap.face.augment.condition`), optionally against a second model
(e.g. one trained without augmentation).
"""

from __future__ import annotations

import os
import time

import numpy as np

from perfcap.errors import PerfcapError
from perfcap.face.augment import CONDITIONS, condition
from perfcap.face.labels import Labels, check_against_video, interocular, load_labels
from perfcap.face.track import Tracker, filter_points
from perfcap.face.train import time_split
from perfcap.face.video import read_frames, video_info

FAIL_AT = 0.08


def nme(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Per-frame NME ``[N]`` of ``pred`` vs ``gt`` ``[N, K, 2]`` (NaN where ``pred`` is lost)."""
    return np.linalg.norm(pred - gt, axis=-1).mean(-1) / interocular(gt)


def still_mask(gt: np.ndarray, thresh: float = 0.006, half: int = 2) -> np.ndarray:
    """Frames ``[N]`` (consecutive) inside still stretches: label motion per frame below ``thresh`` x IOD
    for every frame within ``half`` frames."""
    m = np.zeros(len(gt), bool)
    if len(gt) < 2:
        return m
    mot = np.linalg.norm(np.diff(gt, axis=0), axis=-1).mean(-1) / interocular(gt[1:])
    slow = np.concatenate([[False], mot < thresh])
    for t in range(half, len(gt) - half):
        m[t] = slow[t - half + 1 : t + half + 1].all()
    return m


def jitter(pts: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> float:
    """Mean frame-to-frame point motion / IOD over frames ``mask`` (and their predecessor) - NaN-safe."""
    d = np.linalg.norm(np.diff(pts, axis=0), axis=-1).mean(-1) / interocular(gt[1:])
    d = d[mask[1:]]
    d = d[np.isfinite(d)]
    return float(d.mean()) if len(d) else float("nan")


def metrics(pred: np.ndarray, gt: np.ndarray) -> dict:
    e = nme(pred, gt)
    ok = np.isfinite(e)
    return {"nme": float(np.nanmean(e)) if ok.any() else float("nan"),
            "nme_median": float(np.nanmedian(e)) if ok.any() else float("nan"),
            "failure_rate": float(np.mean(~ok | (np.nan_to_num(e, nan=1.0) > FAIL_AT))),
            "lost_rate": float(np.mean(~ok)), "frames": int(len(e))}


def run_tracker(tr: Tracker, frames: list[tuple[int, np.ndarray]], fps: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Track in-memory frames; returns ``(filtered [N, K, 2], raw, frames/s of crop+net)``."""
    k = tr.model.cfg.n_points
    raw = []
    t0, c0 = time.perf_counter(), time.process_time()
    for _, pts, _, _ in tr.track_frames(iter(frames)):
        raw.append(np.full((k, 2), np.nan, np.float32) if pts is None else pts)
    raw_a = np.stack(raw).astype(np.float32)
    found = np.isfinite(raw_a).all(axis=(1, 2))
    out = filter_points(raw_a, found, fps, tr.smooth)
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    run_tracker.last_cpu_fps = len(frames) / max(dc, 1e-9)
    return out, raw_a, len(frames) / dt


def evaluate(
    video: str | os.PathLike, labels: str | os.PathLike, model: str | os.PathLike,
    second_labels: str | os.PathLike | None = None, compare_model: str | os.PathLike | None = None,
    split: str = "test", conditions: bool = True, threads: int = 1, smooth: float = 1.0, bf16: bool = True,
) -> dict:
    """All figures of the evaluation as a dict (see :func:`format_report`)."""
    info = video_info(video)
    lab = load_labels(labels)
    n = info.n_frames or int(lab.frames.max()) + 1
    check_against_video(lab, n, info.width, info.height)
    a, b = time_split(n)[split]
    idx, imgs = read_frames(video, np.arange(a, b))
    row = {int(f): r for r, f in enumerate(lab.frames)}
    have = np.array([int(f) in row and lab.found[row[int(f)]] for f in idx])
    if have.sum() == 0:
        raise PerfcapError(f"{labels}: no labels in the {split} split (frames {a}-{b - 1})")
    gt = np.full((len(idx), lab.n_points, 2), np.nan, np.float32)
    gt[have] = lab.points[[row[int(f)] for f in idx[have]]]
    rep: dict = {"video": str(video), "split": split, "frames": [a, b], "labelled_frames": int(have.sum()),
                 "model": str(model), "smooth": smooth, "threads": threads}

    def score(pred: np.ndarray) -> dict:
        return metrics(pred[have], gt[have])

    tr = Tracker(model, threads=threads, smooth=smooth)
    if tr.model.cfg.n_points != lab.n_points:
        raise PerfcapError(f"model has {tr.model.cfg.n_points} points, labels have {lab.n_points}")
    frames = list(zip(idx.tolist(), imgs))
    filt, raw, fps = run_tracker(tr, frames, info.fps)
    rep["filtered"] = score(filt)
    rep["raw"] = score(raw)
    rep["fps_crop_net"] = fps
    rep["fps_crop_net_cpu"] = run_tracker.last_cpu_fps
    still = still_mask(np.where(have[:, None, None], gt, np.nan)) & have
    rep["still_frames"] = int(still.sum())
    rep["jitter"] = {"labels": jitter(gt, gt, still), "raw": jitter(raw, gt, still), "filtered": jitter(filt, gt, still)}
    rep["iod_px"] = float(np.nanmean(interocular(gt[have])))
    if bf16:
        tr16 = Tracker(model, threads=threads, smooth=smooth, bf16=True)
        f16, _, fps16 = run_tracker(tr16, frames, info.fps)
        rep["bf16_inference"] = {**score(f16), "fps": fps16}
    if second_labels:
        l2 = load_labels(second_labels)
        r2 = {int(f): r for r, f in enumerate(l2.frames)}
        both = np.array([h and int(f) in r2 and l2.found[r2[int(f)]] for f, h in zip(idx, have)])
        if both.sum() == 0:
            raise PerfcapError(f"{second_labels}: no frames in common with the labels in the {split} split")
        p2 = l2.points[[r2[int(f)] for f in idx[both]]]
        e2 = nme(p2, gt[both])
        rep["labeller_floor"] = {"nme": float(e2.mean()), "nme_median": float(np.median(e2)),
                                 "frames": int(both.sum()), "second": l2.meta.get("labeller", str(second_labels)),
                                 "first": lab.meta.get("labeller", str(labels))}
    if conditions:
        models = {"model": tr}
        if compare_model:
            models["compare"] = Tracker(compare_model, threads=threads, smooth=smooth)
            rep["compare_model"] = str(compare_model)
        rob = {}
        for cname in CONDITIONS:
            cf = frames if cname == "none" else [(i, condition(im, cname)) for i, im in frames]
            rob[cname] = {k: score(run_tracker(t, cf, info.fps)[0]) for k, t in models.items()}
        rep["conditions"] = rob
    return rep


def format_report(rep: dict) -> str:
    f = rep["filtered"]
    lines = [
        f"split {rep['split']} frames {rep['frames'][0]}-{rep['frames'][1] - 1} ({rep['labelled_frames']} labelled), "
        f"model {rep['model']}, smooth {rep['smooth']}",
        f"NME {f['nme']:.4f} (median {f['nme_median']:.4f}; unfiltered {rep['raw']['nme']:.4f}), "
        f"failure rate @0.08 {f['failure_rate']:.4f}, lost {f['lost_rate']:.4f}, mean IOD {rep['iod_px']:.1f} px",
        f"jitter on {rep['still_frames']} still frames (frame-to-frame motion / IOD): labels "
        f"{rep['jitter']['labels']:.4f}, raw {rep['jitter']['raw']:.4f}, filtered {rep['jitter']['filtered']:.4f}",
        f"speed (crop + net + filter, frames in memory, {rep.get('threads', 1)} thread): {rep['fps_crop_net']:.0f} "
        f"frames/s wall, {rep['fps_crop_net_cpu']:.0f} per CPU-second",
    ]
    if "bf16_inference" in rep:
        lines[-1] += (f"; bf16 inference: NME {rep['bf16_inference']['nme']:.4f} at "
                      f"{rep['bf16_inference']['fps']:.0f} frames/s")
    if "labeller_floor" in rep:
        lf = rep["labeller_floor"]
        lines.append(f"labeller floor (second labeller vs labels): NME {lf['nme']:.4f} (median {lf['nme_median']:.4f}) "
                     f"on {lf['frames']} frames [{lf['second']}]")
    if "conditions" in rep:
        names = list(next(iter(rep["conditions"].values())).keys())
        lines.append("conditions: " + "  ".join(f"{n}: NME / failure" for n in names))
        for c, d in rep["conditions"].items():
            lines.append(f"  {c:10s} " + "  ".join(f"{d[n]['nme']:.4f} / {d[n]['failure_rate']:.3f}" for n in names))
    return "\n".join(lines)
