"""How well rig controls are read: on held-out renders (exact truth) and on real faces against a second
system (MediaPipe FaceLandmarker's blendshapes, :mod:`perfcap.face.reference`).

Everything runs the path ``perfcap face rig`` runs: the face found and tracked by the rig network itself,
the assumed camera, the default smoothing. Renders are read as still images (:func:`perfcap.face.rig.rig_image`:
searched for, then re-cropped on the network's own landmarks); a figure with crops from the true landmarks
is an extra, labelled ``oracle crop``.

On real video the figure is Pearson r per control between perfcap's curve and MediaPipe's, over the frames both
found, and blink events matched (a blink: a run of frames where ``eyeBlink`` is above half its own 99.5th
percentile, :func:`blink_threshold`, the same rule for both systems; two match when they overlap after
widening each by ``BLINK_SLACK`` frames). Photos: the smile control (mean of the two sides)
must tell each person's smiling photo from the neutral one (AUC over all 120 photos, MediaPipe's own beside).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from perfcap.config import shared_path
from perfcap.face.pose import rotation_error_deg

BLINK_SLACK = 2
KEY = {"jawOpen": ["jawOpen"], "eyeBlink_L": ["eyeBlink_L"], "eyeBlink_R": ["eyeBlink_R"],
       "smile": ["mouthSmile_L", "mouthSmile_R"]}
BARS = {"jawOpen franck": 0.8, "jawOpen others": 0.7, "eyeBlink": 0.7, "smile": 0.6, "photo AUC": 0.9,
        "renders MAE": 0.05, "renders rotation deg": 3.0}
CLIPS = ["liveportrait_d3", "liveportrait_d6", "liveportrait_d9", "liveportrait_d13",
         "mediapipe_selfie_segmentation_web"]


def pearson(a: np.ndarray, b: np.ndarray) -> float:
    """:func:`perfcap.speech.evaluate.pearson` over the pairs where both are finite (NaN under 3)."""
    from perfcap.speech.evaluate import pearson as r

    ok = np.isfinite(a) & np.isfinite(b)
    return r(a[ok], b[ok]) if ok.sum() >= 3 else float("nan")


def blink_threshold(x: np.ndarray, floor: float = 0.05) -> float:
    """Where a blink curve ``x [N]`` counts as shut: half its own 99.5th percentile (at least ``floor``). The
    same rule for both systems: how high a reading goes on a shut eye is each system's own scale (the rig
    network's peaks at 0.2-0.6 on real faces where MediaPipe's reach 0.9), its timing is what must agree."""
    return max(floor, 0.5 * float(np.nanpercentile(x, 99.5))) if np.isfinite(x).any() else 1.0


def events(x: np.ndarray, threshold: float | None = 0.5) -> list[tuple[int, int]]:
    """Runs ``[start, stop)`` of frames where ``x [N]`` exceeds ``threshold`` (``None``: :func:`blink_threshold`)."""
    if threshold is None:
        threshold = blink_threshold(x)
    on = np.concatenate([[False], np.nan_to_num(x) > threshold, [False]])
    d = np.flatnonzero(np.diff(on.astype(int)))
    return list(zip(d[::2], d[1::2]))


def match_events(pred: list, ref: list, slack: int = BLINK_SLACK) -> dict:
    """Precision, recall, F1 of predicted events against reference events (overlap within ``slack``)."""
    def hit(e, others):
        return any(e[0] - slack < o[1] and o[0] - slack < e[1] for o in others)

    tp_p = sum(hit(e, ref) for e in pred)
    tp_r = sum(hit(e, pred) for e in ref)
    p = tp_p / len(pred) if pred else float("nan")
    r = tp_r / len(ref) if ref else float("nan")
    f = 2 * p * r / (p + r) if pred and ref and p + r > 0 else (0.0 if pred or ref else float("nan"))
    return {"precision": p, "recall": r, "f1": f, "n_pred": len(pred), "n_ref": len(ref)}


def _col(names: list[str], values: np.ndarray, keys: list[str]) -> np.ndarray:
    return np.mean([values[:, names.index(k)] for k in keys], axis=0)


def compare(names: list[str], values: np.ndarray, found: np.ndarray, ref_names: list[str],
            ref_values: np.ndarray, ref_found: np.ndarray) -> dict:
    """Per-control r (ICT names both have), the key controls, blink events; over frames both found."""
    both = found & ref_found
    per = {}
    for n in ref_names:
        if n in names:
            per[n] = pearson(values[both, names.index(n)], ref_values[both, ref_names.index(n)])
    key = {k: pearson(_col(names, values[both], ks), _col(ref_names, ref_values[both], ks)) for k, ks in KEY.items()}
    blinks = {}
    for side in ("L", "R"):
        a = np.where(both, values[:, names.index(f"eyeBlink_{side}")], 0)
        b = np.where(both, ref_values[:, ref_names.index(f"eyeBlink_{side}")], 0)
        blinks[side] = match_events(events(a, None), events(b, None))
    finite = [v for v in per.values() if np.isfinite(v)]
    return {"frames": int(len(found)), "found": int(found.sum()), "both_found": int(both.sum()), "key_r": key,
            "mean_r": float(np.mean(finite)) if finite else float("nan"), "per_control_r": per, "blinks": blinks}


def reference_on(ref_stem: str, frames: np.ndarray) -> tuple[list[str], np.ndarray, np.ndarray]:
    """MediaPipe's shipped reading ``ref_stem`` (:func:`perfcap.face.reference.shipped`) on the video frames
    ``frames [N]``: ``(ICT names, scores [N, C], found [N])``; a frame it has no row for is not found."""
    from perfcap.face.reference import shipped, to_ict_names

    ref = shipped(ref_stem)
    names, scores = to_ict_names(ref.names, ref.scores.astype(np.float32))
    rows = {int(f): k for k, f in enumerate(ref.frames)}
    sel = np.array([rows.get(int(f), -1) for f in frames], np.int64)
    found = (sel >= 0) & np.where(sel >= 0, ref.found[np.maximum(sel, 0)], False)
    return names, scores[np.maximum(sel, 0)], found


def evaluate_video(video: str | os.PathLike, ref_stem: str, model, method: str = "cnn", landmarks=None,
                   threads: int = 1, test_split: bool = False) -> dict:
    """Rig a whole video the CLI's way and compare it with the shipped MediaPipe reading ``ref_stem``;
    ``test_split``: also over the video's last 10 % alone (for the actor whose frames trained the model)."""
    from perfcap.face.rig import rig_video

    res = rig_video(video, model, method=method, threads=threads, landmarks=landmarks)
    rn, rv, ref_found = reference_on(ref_stem, res.frames)
    out = compare(res.names, res.weights, res.found, rn, rv, ref_found)
    out["fps_processing"] = res.fps_processing
    if test_split:
        from perfcap.face.train import time_split

        a, b = time_split(len(res.frames))["test"]
        t = slice(a, b)
        out["test_split"] = compare(res.names, res.weights[t], res.found[t], rn, rv[t], ref_found[t])
        out["test_split"]["frames_range"] = [int(res.frames[a]), int(res.frames[b - 1]) + 1]
    return out


def photo_list() -> list[Path]:
    return sorted(shared_path("data", "face", "more", "images").glob("frl_*.jpg"))


def evaluate_photos(model, method: str = "cnn") -> dict:
    """Smile AUC on the neutral/smiling photo pairs (each photo read as a still image), MediaPipe's beside."""
    import cv2

    from perfcap.face.reference import auc, photo_pairs, shipped, smile
    from perfcap.face.rig import RigTracker, rig_image

    tr = RigTracker(model)
    names = tr.names
    s, found = {}, {}
    for p in photo_list():
        rgb = cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB)
        if method == "fit":
            w, _, ok = _fit_still(rgb, tr)
        else:
            w, _, ok = rig_image(rgb, tr)
        s[p.name] = float(np.mean([w[names.index("mouthSmile_L")], w[names.index("mouthSmile_R")]]))
        found[p.name] = ok
    ref = shipped("photos_mediapipe")
    people, neutral, smiling = photo_pairs(ref)
    ref_smile = smile(ref)
    ours_n = np.array([s[ref.images[i]] for i in neutral])
    ours_s = np.array([s[ref.images[i]] for i in smiling])
    return {"photos": len(s), "found": int(sum(found.values())), "auc": auc(ours_s, ours_n),
            "pairs_ordered": float(np.mean(ours_s > ours_n)), "mediapipe_auc": auc(ref_smile[smiling], ref_smile[neutral])}


def _fit_still(rgb: np.ndarray, tr) -> tuple[np.ndarray, np.ndarray, bool]:
    """The fitting path on one image: the rig network's landmarks, fitted."""
    from perfcap.face.fit import fit_video

    p, _ = tr.find_still(rgb)
    if p is None:
        return np.zeros(53, np.float32), np.zeros(6, np.float32), False
    fr = fit_video(p[None], np.array([True]), rgb.shape[1], rgb.shape[0], 30.0)
    return np.nan_to_num(fr.weights[0]), np.nan_to_num(fr.pose[0]), bool(fr.found[0])


def oracle_weights(tr, r) -> np.ndarray:
    """``[N, C]`` weights of renders ``r`` from crops of their true landmarks: the plain face network's (no
    mirror reading, floors applied), each part network of ``tr`` read on the true landmarks and mixed in as
    at run time."""
    from perfcap.face.rig_train import dead_zone, true_crop_weights

    w = true_crop_weights(tr.model, r)
    w = w if tr.floor is None else dead_zone(w, tr.floor)
    for rd in tr.readers.values():
        for i0 in range(0, len(r), 64):
            ids = range(i0, min(len(r), i0 + 64))
            x = np.stack([rd.inputs(r.images[i], r.landmarks[i]) for i in ids])
            w[i0:i0 + len(ids), rd.index] = rd.blend(w[i0:i0 + len(ids), rd.index], rd.read_inputs(x))
    return w


def evaluate_renders(model, render_dir: str | os.PathLike, limit: int | None = None) -> dict:
    """Held-out renders: per-control MAE and head rotation error (deg), each render read as a still image
    (the user path); the same with crops from the true landmarks as the labelled extra."""
    from perfcap.face.rig import RigTracker, rig_image
    from perfcap.face.rig_train import load_renders, validate
    from perfcap.face.pose import Camera

    r = load_renders([render_dir])
    n = len(r) if limit is None else min(limit, len(r))
    tr = RigTracker(model)
    err, rot, found = [], [], []
    for i in range(n):
        cam = Camera(float(r.camera[i, 0]), float(r.camera[i, 1]), float(r.camera[i, 2]), r.images.shape[2],
                     r.images.shape[1])
        w, pose, ok = rig_image(r.images[i], tr, camera=cam)
        found.append(ok)
        err.append(np.abs(w - r.weights[i]))
        rot.append(float(rotation_error_deg(pose[:3], r.pose[i, :3])))
    err_a, rot_a, f = np.array(err), np.array(rot), np.array(found)
    oracle = validate(tr.model, r.head(n), floor=tr.floor)
    oracle["weights_mae_with_parts"] = float(np.abs(oracle_weights(tr, r.head(n)) - r.weights[:n]).mean())
    return {"renders": n, "found": int(f.sum()), "weights_mae": float(err_a[f].mean()) if f.any() else float("nan"),
            "per_control_mae": dict(zip(r.names, err_a[f].mean(0).tolist())) if f.any() else {},
            "rotation_deg": float(rot_a[f].mean()) if f.any() else float("nan"),
            "rotation_deg_median": float(np.median(rot_a[f])) if f.any() else float("nan"),
            "oracle_crop": oracle}


def evaluate_rig(model, render_dir: str | os.PathLike | None = None, methods=("cnn", "fit"),
                 clips: list[str] | None = None, tracker_model: str | os.PathLike | None = None,
                 photos: bool = True, render_limit: int | None = None, max_frames: int | None = None) -> dict:
    """The whole report: renders, franck and the other clips per method, photos per method."""
    rep: dict = {"model": str(model), "methods": list(methods)}
    if render_dir is not None:
        rep["renders"] = evaluate_renders(model, render_dir, render_limit)
    vids = {"franck": (shared_path("data", "face", "franck.mp4"), "franck_mediapipe")}
    for c in CLIPS if clips is None else clips:
        vids[c] = (shared_path("data", "face", "more", "videos", c + ".mp4"), f"more_{c}_mediapipe")
    rep["video"] = {}
    for name, (path, stem) in vids.items():
        for m in methods:
            r = evaluate_video(path, stem, model, m, test_split=name == "franck")
            rep["video"][f"{name} {m}"] = r
            if "test_split" in r:
                rep["video"][f"{name} {m}, test split (last 10 %)"] = r.pop("test_split")
        if name == "franck" and tracker_model is not None and "fit" in methods:
            from perfcap.face.track import Tracker

            lab = Tracker(tracker_model).track_video(path).labels()
            r = evaluate_video(path, stem, model, "fit", landmarks=lab, test_split=True)
            rep["video"]["franck fit, franck tracker's landmarks"] = r
            rep["video"]["franck fit, franck tracker's landmarks, test split"] = r.pop("test_split")
    if photos:
        rep["photos"] = {m: evaluate_photos(model, m) for m in methods}
    return rep


def format_report(rep: dict) -> str:
    """The report as the text table the closing notes quote."""
    lines = []
    if "renders" in rep:
        r = rep["renders"]
        o = r["oracle_crop"]
        lines += [f"held-out renders ({r['renders']}, read as still images): found {r['found']}, weights MAE "
                  f"{r['weights_mae']:.4f} (bar <= 0.05), head rotation {r['rotation_deg']:.2f} deg mean, "
                  f"{r['rotation_deg_median']:.2f} median (bar <= 3)",
                  f"  oracle crop (true landmarks, the plain network): weights MAE {o['weights_mae']:.4f} the face "
                  f"network alone, {o.get('weights_mae_with_parts', float('nan')):.4f} with the part networks; "
                  f"rotation {o['rotation_deg']:.2f} deg", ""]
    lines.append("real video against MediaPipe's blendshapes (Pearson r over frames both found)")
    lines.append(f"{'video / method':44s} {'found':>11s} {'jawOpen':>8s} {'blinkL':>7s} {'blinkR':>7s} {'smile':>6s} "
                 f"{'mean r':>7s} {'blink F1 L/R':>13s}")
    for k, v in rep.get("video", {}).items():
        kr = v["key_r"]
        b = v["blinks"]
        lines.append(f"{k:44s} {v['found']:>5d}/{v['frames']:<5d} {kr['jawOpen']:8.3f} {kr['eyeBlink_L']:7.3f} "
                     f"{kr['eyeBlink_R']:7.3f} {kr['smile']:6.3f} {v['mean_r']:7.3f} "
                     f"{b['L']['f1']:6.2f}/{b['R']['f1']:<6.2f}")
    if "photos" in rep:
        lines.append("")
        for m, p in rep["photos"].items():
            lines.append(f"photos, {m}: smile AUC {p['auc']:.3f} (bar >= 0.9; MediaPipe {p['mediapipe_auc']:.3f}), "
                         f"pairs ordered {p['pairs_ordered']:.2f}, found {p['found']}/{p['photos']}")
    return "\n".join(lines)
