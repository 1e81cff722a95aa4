"""Image to rig controls: per-frame expression weights (ICT's 53, ARKit names on export) and head pose.

Two methods, one output (:class:`RigResult`):
- ``cnn`` (the talk's "fully automatic capture"): :class:`RigTracker` runs the image-to-rig network on a
  crop of each frame. It tracks by itself, like the landmark tracker (:mod:`perfcap.face.track`, whose loop
  it reuses): the crop of frame ``t`` comes from the landmarks the network gave for frame ``t-1``, a face
  score below ``min_score`` (:data:`MIN_SCORE`) marks the frame lost, and lost frames are searched anew
  over a grid of windows.
  The head rotation comes from the network as the crop shows it, turned back into the camera frame
  (:func:`perfcap.face.pose.head_from_view`); the translation is the least-squares fit of the model's
  landmarks to the network's (:func:`perfcap.face.pose.solve_translation`).
- ``fit`` (the classic path): tracked 2D landmarks to weights and pose by regularised least squares
  (:mod:`perfcap.face.fit`), landmarks from the rig network (any face) or from a per-actor tracker model.

Lost frames have ``found`` 0; their weights and pose hold the last found frame's values (0 before the
first), so a rig that plays the curves holds still rather than snapping, and the ``found`` channel says
which frames to distrust. The camera is assumed (:meth:`Camera.default`: 55 deg across the longer side)
unless given; only the translation depends much on it.
"""

from __future__ import annotations

import functools
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from perfcap.anim.curves import Curves
from perfcap.anim.filters import hold_last, one_euro
from perfcap.anim.rotations import sixd_to_mat
from perfcap.config import REPO_ROOT
from perfcap.errors import PerfcapError
from perfcap.face.augment import normalize, to_gray
from perfcap.face.crop import Crop, crop_from_points, crop_matrix, from_crop, warp
from perfcap.face.pose import POSE_NAMES, Camera, crop_view, head_angles, head_from_view, solve_translation
from perfcap.face.rig_train import MIRROR_6D, dead_zone, load_rig, mirror_controls
from perfcap.face.track import Tracker, _grown
from perfcap.face.train import progress_bar
from perfcap.face.video import iter_frames, video_info
from perfcap.modelfile import inference_net

DEFAULT_RIG = REPO_ROOT / "models" / "face" / "rig.pt"
# face score below which a frame is lost: real faces on franck's validation split all score >= 0.999, and a
# frame of coloured noise reached 0.89
MIN_SCORE = 0.9
PART_BATCH = 32  # frames whose eyes (mouths) a part network reads in one call
INNER = np.arange(17, 68)  # landmarks that do not slide with the head's turn (the jaw contour does)


@dataclass
class RigResult:
    """``frames [N]``, ``weights [N, 53]`` (ICT order, :attr:`names`), ``pose [N, 6]`` (:data:`POSE_NAMES`),
    ``found [N]``, ``points [N, 68, 2]`` px (NaN where lost), ``score [N]``; lost frames hold the last
    found values. ``fps`` of the video, ``fps_processing`` of the whole loop (decode included)."""

    names: list[str]
    frames: np.ndarray
    weights: np.ndarray
    pose: np.ndarray
    found: np.ndarray
    points: np.ndarray
    score: np.ndarray
    fps: float
    width: int
    height: int
    fps_processing: float
    meta: dict = field(default_factory=dict)

    def to_curves(self, names: str = "arkit") -> Curves:
        """Curves: the weights (ARKit names, or ICT's with ``names="ict"``), the 6 pose channels and
        ``found`` (1/0)."""
        w, n = self.weights, list(self.names)
        if names == "arkit":
            from perfcap.speech.controls import to_arkit

            n, w = to_arkit(w, n)
        elif names != "ict":
            raise PerfcapError(f"unknown name set {names!r} (arkit, ict)")
        values = np.concatenate([w, self.pose, self.found[:, None].astype(np.float32)], axis=1)
        meta = dict(self.meta, first_frame=int(self.frames[0]) if len(self.frames) else 0,
                    pose_units="yaw/pitch/roll deg (head axes: Y up, +Z out of the face); x/y/z cm, camera "
                               "frame x right, y down, z forward", found="1 tracked, 0 lost (values held)")
        return Curves(list(n) + POSE_NAMES + ["found"], values, self.fps, meta)


def hold_lost(values: np.ndarray, found: np.ndarray) -> np.ndarray:
    """``[N, C]`` with each lost row replaced by the last found one (0 before the first)."""
    return hold_last(values, found, before="zero").astype(np.float32)


def smooth_rig(weights: np.ndarray, pose: np.ndarray, found: np.ndarray, fps: float,
               strength: float) -> tuple[np.ndarray, np.ndarray]:
    """One-euro filter (restarted after each loss) of weights ``[N, 53]`` and pose ``[N, 6]``. ``strength``
    ``S``: cutoff ``8/S`` Hz at rest; speed coefficients 2/S per (1/s) for weights and 0.02/S per (deg/s or
    cm/s) for pose, so a blink (a weight crossing 0..1 in 0.1 s) opens the filter fully. 0: off."""
    if strength <= 0 or len(weights) == 0:
        return weights, pose
    mc = 8.0 / strength
    w = one_euro(weights, fps, mc, 2.0 / strength, 1.0, valid=found)
    p = one_euro(pose, fps, mc, 0.02 / strength, 1.0, valid=found)
    return np.clip(w, 0, 1).astype(np.float32), p.astype(np.float32)


class MirrorAverage(torch.nn.Module):
    """A :class:`perfcap.face.model.RigNet` that reads each crop twice, as it is and mirrored (one batch of
    two), and gives the mean of the two readings of the weights and the head rotation, the mirror's mapped
    back (left and right controls swapped, the rotation ``S R S``); landmarks and face score are the plain
    crop's, so the tracking follows the network alone. On the validation renders (seed 101) the head
    rotation error of v2's file fell from 3.37 to 3.02 deg mean, for 0.6 ms a frame."""

    def __init__(self, net: torch.nn.Module, names: list[str]):
        super().__init__()
        self.net = net
        self.register_buffer("controls", torch.from_numpy(mirror_controls(names)))
        self.register_buffer("mirror_6d", torch.from_numpy(MIRROR_6D))

    def forward(self, x: torch.Tensor):
        n = x.shape[0]
        p, logit, w, r = self.net(torch.cat([x, torch.flip(x, dims=[-1])]))
        return p[:n], logit[:n], (w[:n] + w[n:, self.controls]) / 2, (r[:n] + r[n:] * self.mirror_6d) / 2


class RigTracker(Tracker):
    """The rig network plus tracking state. :meth:`infer` (one crop) returns landmarks and face score like
    the landmark tracker's, and leaves that crop's weights and view rotation in :attr:`last`."""

    def __init__(self, model_path: str | os.PathLike = DEFAULT_RIG, threads: int = 1, min_score: float = MIN_SCORE,
                 eyes: bool = True, mirror: bool = True, defer_parts: bool = False, mouth: bool = True):
        torch.set_num_threads(threads)
        self.model, self.pkg = load_rig(model_path)
        self.model_path = str(model_path)
        self.size = self.model.cfg.size
        self.smooth, self.min_score, self.bf16 = 0.0, min_score, False
        meta = self.pkg.get("meta", {})
        self.names = [str(n) for n in meta.get("names", [])] or None
        dz = meta.get("dead_zone")
        self.floor = np.asarray(dz, np.float32) if dz is not None and len(dz) == self.model.cfg.n_controls else None
        # ``mirror``: weights and head rotation read from the crop and its mirror image (MirrorAverage)
        net = MirrorAverage(self.model, self.names) if mirror and self.names else self.model
        self.net = inference_net(net, torch.zeros(1, 1, self.size, self.size))
        # the part networks of the model file (perfcap.face.parts): the eyes and the mouth read from crops of
        # their own; ``eyes=False`` / ``mouth=False`` read them from the face network. With ``defer_parts``
        # :meth:`infer` leaves each part network's input in ``part_inputs`` for the caller to read with other
        # frames' (see rig_video)
        self.readers: dict[str, "PartReader"] = {}
        self.defer_parts, self.part_inputs = defer_parts, {}
        if self.names:
            from perfcap.face.parts import PARTS, PartReader

            use = {"eyes": eyes, "mouth": mouth}
            for key, part in PARTS.items():
                if use[key] and key in self.pkg:
                    self.readers[key] = PartReader(part, self.pkg[key], self.names, Path(model_path), PART_BATCH)
        self.last: tuple[np.ndarray, np.ndarray, Crop] | None = None

    @property
    def eyes(self):
        """The eye network's reader, or None (the face network reads the eyes)."""
        return self.readers.get("eyes")

    def infer(self, rgb: np.ndarray, crop: Crop) -> tuple[np.ndarray, float]:
        m = crop_matrix(crop, self.size)
        x = torch.from_numpy(normalize(cv2.cvtColor(warp(rgb, m, self.size), cv2.COLOR_RGB2GRAY)))[None, None]
        with torch.inference_mode():
            p, logit, wl, rot = self.net(x)
        q = from_crop((p[0].numpy() + 1) * (0.5 * (self.size - 1)), m)
        w = torch.sigmoid(wl[0]).numpy()
        w = w if self.floor is None else dead_zone(w, self.floor)
        for key, r in self.readers.items():
            if self.defer_parts:
                self.part_inputs[key] = r.inputs(rgb, q)
            else:
                w[r.index] = r.blend(w[r.index], r.read(rgb, q))
        self.last = (w, rot[0].numpy(), crop)
        return q, 1.0 / (1.0 + float(np.exp(-float(logit[0]))))

    def acquire(self, rgb: np.ndarray) -> tuple[Crop | None, np.ndarray | None, float]:
        """The landmark tracker's search, then a check that the face stays a face when its crop moves: the
        worst score over four shifted and rescaled crops is the score. Real faces keep their score (all >=
        0.999 on franck's validation split); a high score on noise or texture rarely survives the move."""
        crop, pts, sc = super().acquire(rgb)
        if crop is None:
            return crop, pts, sc
        d, s = 0.06 * crop.size, crop.size
        moved = [Crop(crop.cx + dx, crop.cy + dy, s * f, crop.angle)
                 for dx, dy, f in ((d, 0, 1.08), (-d, 0, 0.92), (0, d, 0.92), (0, -d, 1.08))]
        _, scores = self.infer_batch(rgb, moved)
        return crop, pts, float(min(sc, scores.min()))

    def find_still(self, rgb: np.ndarray, refine: int = 2) -> tuple[np.ndarray | None, float]:
        """A still image's face: searched for (no previous frame), then the crop re-centred on the
        network's own landmarks ``refine`` times; ``(points [68, 2] px, score)``, or ``(None, score)``
        when no face scores ``min_score``. :attr:`last` then holds the final crop's reading."""
        crop, p, sc = self.acquire(rgb)
        if crop is None or sc < self.min_score:
            return None, sc
        for _ in range(refine):
            p, sc = self.infer(rgb, crop_from_points(p))
        return p, sc

    def infer_batch(self, rgb: np.ndarray, crops: list[Crop]) -> tuple[np.ndarray, np.ndarray]:
        ms = [crop_matrix(c, self.size) for c in crops]
        g = to_gray(rgb)
        x = np.stack([normalize(warp(g, m, self.size)) for m in ms])
        with torch.inference_mode():
            p, logit, _, _ = self.model(torch.from_numpy(x)[:, None])
        q = (p.numpy() + 1) / 2 * (self.size - 1)
        return np.stack([from_crop(q[j], m) for j, m in enumerate(ms)]), torch.sigmoid(logit).numpy()


@functools.lru_cache(maxsize=1)
def _basis():
    from perfcap.face.fit import landmark_basis

    return landmark_basis(identity=0)


def model_landmarks(weights: np.ndarray) -> np.ndarray:
    """ICT's 68 landmark vertices ``[68, 3]`` cm for weights ``[53]`` (mean identity): the translation
    solve's model."""
    b = _basis()
    return b.neutral + np.tensordot(np.asarray(weights, float), b.expressions, 1)


def rig_video(video: str | os.PathLike, model: str | os.PathLike = DEFAULT_RIG, method: str = "cnn",
              smooth: float = 1.0, camera: Camera | None = None, start: int = 0, stop: int | None = None,
              threads: int = 1, landmarks=None, progress: bool = False, min_score: float = MIN_SCORE,
              eyes: bool = True, mirror: bool = True, mouth: bool = True) -> RigResult:
    """Rig controls for frames ``start .. stop-1`` of ``video`` (see the module docstring).

    ``landmarks``: for ``method="fit"``, a :class:`perfcap.face.labels.Labels` of the video (e.g. from
    ``perfcap face track``) to fit instead of the rig network's own landmarks. ``eyes``, ``mouth``: read
    them with the model file's part networks, if it has them (the fit never uses them: it sees only landmarks).
    ``mirror``: read the weights and head rotation from each crop and its mirror image (:class:`MirrorAverage`)."""
    if method not in ("cnn", "fit"):
        raise PerfcapError(f"unknown rig method {method!r} (cnn, fit)")
    if landmarks is not None and landmarks.points.shape[1] != 68:
        raise PerfcapError(f"the fitting path needs the 68 iBUG landmarks; the landmarks given have "
                           f"{landmarks.points.shape[1]}")
    info = video_info(video)
    cam = camera or Camera.default(info.width, info.height)
    # the fit sees only landmarks, which are the plain crop's: it needs neither the eyes nor the mirror reading
    cnn = method == "cnn"
    tr = RigTracker(model, threads=threads, min_score=min_score, eyes=eyes and cnn, mirror=mirror and cnn,
                    defer_parts=True, mouth=mouth and cnn)
    names = tr.names or _basis().names
    cap = max(16, (stop or info.n_frames or 0) - start)
    idx, score, found = np.zeros(cap, np.int64), np.zeros(cap, np.float32), np.zeros(cap, bool)
    pts = np.full((cap, 68, 2), np.nan, np.float32)
    w_all, pose = np.zeros((cap, len(names)), np.float32), np.zeros((cap, 6), np.float32)
    bar = progress_bar(max((stop or info.n_frames or 0) - start, 0) or None, "face rig") if progress else None
    t0 = time.time()
    n = 0
    # given landmarks are fitted as they are: the frames are only counted, the network is not run
    given = method == "fit" and landmarks is not None
    frames = ((i, None, 0.0, None) for i, _ in iter_frames(video, start, stop)) if given \
        else tr.track_frames(iter_frames(video, start, stop))
    # found rows waiting for the part networks (read PART_BATCH frames at a time) and then their head pose,
    # whose translation fit uses the eyelid and lip landmarks of the weights
    pending: list[tuple[int, np.ndarray, Crop]] = []
    part_x: dict[str, list[np.ndarray]] = {key: [] for key in tr.readers}

    def settle() -> None:
        rows = [k for k, _, _ in pending]
        for key, r in tr.readers.items():
            if rows:
                cells = np.ix_(rows, r.index)
                w_all[cells] = r.blend(w_all[cells], r.read_inputs(np.stack(part_x[key])))
            part_x[key].clear()
        for k, rot6, crop in pending:
            pose[k] = head_pose((w_all[k], rot6, crop), pts[k], cam)
        pending.clear()

    for i, p, sc, _ in frames:
        if n == len(idx):
            idx, score, found, pts, w_all, pose = (_grown(a) for a in (idx, score, found, pts, w_all, pose))
        idx[n], score[n] = i, sc
        if p is not None and tr.last is not None:
            found[n], pts[n], w_all[n] = True, p, tr.last[0]
            pending.append((n, tr.last[1], tr.last[2]))
            for key in tr.readers:
                part_x[key].append(tr.part_inputs[key])
            if len(pending) == PART_BATCH:
                settle()
        n += 1
        if bar is not None:
            bar.update(1)
    settle()
    dt = time.time() - t0
    if bar is not None:
        bar.close()
    if not n:
        raise PerfcapError(f"{video}: no frames in the range {start}..{stop}")
    idx, score, found, pts, w_all, pose = idx[:n], score[:n], found[:n], pts[:n], w_all[:n], pose[:n]
    meta = {"method": method, "model": Path(model).name, "video": Path(video).name, "smooth": smooth,
            "camera": {"f_px": cam.f_px, "cx": cam.cx, "cy": cam.cy}}
    if method == "fit":
        from perfcap.face.fit import fit_video

        if given:
            rows = {int(f): k for k, f in enumerate(landmarks.frames)}
            sel = [rows.get(int(f)) for f in idx]
            pts = np.stack([landmarks.points[k] if k is not None else np.full((68, 2), np.nan) for k in sel])
            found = np.array([k is not None and bool(landmarks.found[k]) for k in sel]) & np.isfinite(pts).all((1, 2))
            meta["landmarks"] = landmarks.meta.get("model") or "given"
        fr = fit_video(pts, found, info.width, info.height, info.fps, camera=cam)
        w_all, pose, found = np.nan_to_num(fr.weights), np.nan_to_num(fr.pose), fr.found.astype(bool)
        meta["fit_residual_px"] = float(np.nanmean(fr.residual_px[found])) if found.any() else None
        dt = time.time() - t0
    w_all, pose = smooth_rig(w_all, pose, found, info.fps, smooth)
    w_all, pose = hold_lost(w_all, found), hold_lost(pose, found)
    return RigResult(list(names), idx, w_all, pose, found, pts, score, info.fps, info.width, info.height,
                     n / max(dt, 1e-9), meta)


def rig_image(rgb: np.ndarray, tracker: RigTracker, camera: Camera | None = None,
              refine: int = 2) -> tuple[np.ndarray, np.ndarray, bool]:
    """One still image: ``(weights [53], pose [6], found)``; the face is searched for (no previous frame)
    and the crop re-centred on the network's landmarks ``refine`` times."""
    cam = camera or Camera.default(rgb.shape[1], rgb.shape[0])
    p, sc = tracker.find_still(rgb, refine)
    if p is None:
        return np.zeros(tracker.model.cfg.n_controls, np.float32), np.zeros(6, np.float32), False
    return tracker.last[0], head_pose(tracker.last, p, cam).astype(np.float32), bool(sc >= tracker.min_score)


def head_pose(last: tuple[np.ndarray, np.ndarray, Crop], points: np.ndarray, cam: Camera) -> np.ndarray:
    """``[6]`` pose (:data:`POSE_NAMES`) from one crop's reading ``last`` (weights, rotation 6D, crop; as
    :attr:`RigTracker.last`) and its landmarks ``points [68, 2]`` px: the rotation turned from the crop's
    view into the camera frame, the translation fitted to the inner landmarks."""
    w, rot6, crop = last
    r = head_from_view(sixd_to_mat(rot6.astype(np.float64)), crop_view(cam, crop.cx, crop.cy, crop.angle))
    return np.concatenate([head_angles(r), solve_translation(model_landmarks(w)[INNER], r, points[INNER], cam)])



def write_preview(video: str | os.PathLike, res: RigResult, out: str | os.PathLike) -> Path:
    """The video beside the ICT head driven by ``res`` (its weights and head rotation; the head kept
    centred), with a LOST tag on lost frames."""
    from perfcap.anim.io import atomic_path
    from perfcap.face.render import HeadMesh, Lighting, Posed, Renderer, vertex_normals
    from perfcap.face.video import VideoWriter
    from perfcap.face.pose import head_matrix, to_camera

    mesh = HeadMesh(n_identity=0)
    side = res.height + (res.height % 2)
    ren = Renderer(side, side, mesh.triangles)
    cam = Camera(side * 1.9, (side - 1) / 2, (side - 1) / 2 + side * 0.03, side, side)
    alb = mesh.albedo((0.62, 0.45, 0.37), (0.12, 0.08, 0.06), (0.55, 0.3, 0.3), (0.2, 0.12, 0.06),
                      hair_rgb=(0.1, 0.07, 0.05))
    col = {n: k for k, n in enumerate(res.names)}
    order = [col[n] for n in mesh.names]
    row = {int(f): r for r, f in enumerate(res.frames)}
    light = Lighting()
    with atomic_path(out, [video]) as tmp:
        with VideoWriter(tmp, res.fps, res.width + side, res.height) as wr:
            for i, rgb in iter_frames(video, int(res.frames[0]), int(res.frames[-1]) + 1):
                r = row[i]
                v = to_camera(mesh.vertices(res.weights[r, order]), head_matrix(res.pose[r, :3]),
                              np.array([0.0, 0.0, 62.0])).astype(np.float32)
                img, _ = ren.draw(Posed(v, vertex_normals(v, mesh.triangles), alb), cam, light)
                frame = np.zeros((res.height, res.width + side, 3), np.uint8)
                frame[:, : res.width] = rgb
                frame[:, res.width:] = img[: res.height]
                if not res.found[r]:
                    cv2.putText(frame, "LOST", (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 0, 0), 2)
                cv2.putText(frame, str(i), (8, res.height - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1)
                wr.write(frame)
    ren.release()
    return Path(out)
