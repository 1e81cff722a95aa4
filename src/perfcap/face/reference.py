"""A second system's reading of real faces: MediaPipe FaceLandmarker's ARKit blendshape scores.

perfcap's image-to-rig network is judged against it (issue 10): on real video and photos no ground-truth rig
weights exist, so an independent, widely used reader stands in. MediaPipe 0.10.21 pins numpy<2, so it runs in
the labeller environment (``.venv-labeller``, ``PERFCAP_FACE_LABELLER=1 bash scripts/setup.d/face.sh``)
through ``_blendshape_worker.py``, as :mod:`perfcap.face.labeller` does; its readings of the evaluation faces
ship in ``models/face/reference/`` (made by ``benchmarks/face_reference.py``), so tests and evaluation need no
MediaPipe: :func:`load_reference`.

Names: MediaPipe's 52 categories in its order, ``_neutral`` first (not an ARKit shape; kept so the columns are
exactly MediaPipe's output), then 51 ARKit names (its model has no ``tongueOut``). :func:`to_ict_names` gives
the reading under ICT-FaceKit spelling (``mouthSmileLeft`` -> ``mouthSmile_L``).

Left and right: MediaPipe's ``...Left`` is the *subject's* left (ARKit's convention): on an unmirrored picture
the eye or mouth corner at larger image x. So ``eyeBlinkLeft`` -> ICT ``eyeBlink_L`` (ICT ``_L`` is the
subject's left, the +X side) with no swap. Checked on the shipped readings (``benchmarks/face_reference.py
--check-sides``, which measures each eye's lid opening from the same run's 478 landmarks): on all six videos
``eyeBlinkLeft - eyeBlinkRight`` rises as the eye at larger image x closes (correlation +0.28 on franck, +0.46
to +0.87 on the clips), and on the 38 frames where one eye is clearly more closed than the other (|Left -
Right| > 0.3, 28 of them in ``liveportrait_d3``) the eye ``eyeBlinkLeft`` calls closed is the one at larger
image x in every one. MediaPipe's transformation matrix agrees: its canonical face's +X points to larger image
x (``matrix[0, 0] > 0`` in every frame). Whether larger image x is the subject's left depends on the picture not
being mirrored, which a camera's video and these photos are not (a selfie preview would be).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from perfcap.anim.io import atomic_path, read_npz
from perfcap.config import REPO_ROOT, shared_dir
from perfcap.errors import PerfcapError, require_file
from perfcap.face.labeller import labeller_python
from perfcap.speech.controls import arkit_name

WORKER = Path(__file__).with_name("_blendshape_worker.py")
SHIPPED = REPO_ROOT / "models" / "face" / "reference"

# MediaPipe FaceLandmarker's blendshape categories, in its output order (its face_blendshapes.tflite)
MEDIAPIPE_NAMES: tuple[str, ...] = (
    "_neutral", "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft", "browOuterUpRight",
    "cheekPuff", "cheekSquintLeft", "cheekSquintRight", "eyeBlinkLeft", "eyeBlinkRight", "eyeLookDownLeft",
    "eyeLookDownRight", "eyeLookInLeft", "eyeLookInRight", "eyeLookOutLeft", "eyeLookOutRight", "eyeLookUpLeft",
    "eyeLookUpRight", "eyeSquintLeft", "eyeSquintRight", "eyeWideLeft", "eyeWideRight", "jawForward", "jawLeft",
    "jawOpen", "jawRight", "mouthClose", "mouthDimpleLeft", "mouthDimpleRight", "mouthFrownLeft",
    "mouthFrownRight", "mouthFunnel", "mouthLeft", "mouthLowerDownLeft", "mouthLowerDownRight", "mouthPressLeft",
    "mouthPressRight", "mouthPucker", "mouthRight", "mouthRollLower", "mouthRollUpper", "mouthShrugLower",
    "mouthShrugUpper", "mouthSmileLeft", "mouthSmileRight", "mouthStretchLeft", "mouthStretchRight",
    "mouthUpperUpLeft", "mouthUpperUpRight", "noseSneerLeft", "noseSneerRight",
)
WHAT = "a blendshape reference (.npz from perfcap.face.reference)"


@dataclass
class Reference:
    """MediaPipe's reading of N pictures (video frames or still images).

    ``names`` [K] (K = 52, :data:`MEDIAPIPE_NAMES`); ``scores`` [N, K] float32 in 0..1, NaN rows where no face
    was found; ``found`` [N] bool; ``frames`` [N] int64 (0-based decoded-frame index; for images 0..N-1);
    ``fps`` frames per second (0.0 for images); ``source`` the video or image folder (relative to the shared
    folder when under it); ``meta`` strings (``settings``, ``model_sha256``, ``seconds``, ...);
    ``matrix`` [N, 4, 4] float32 MediaPipe's facial transformation matrix (canonical face to camera, cm; NaN
    where no face); ``images`` [N] file names (images only); ``landmarks`` [N, 478, 3] float32 pixels (only
    from :func:`run_blendshapes`, or when saved with ``landmarks=True``).
    """

    names: list[str]
    scores: np.ndarray
    found: np.ndarray
    frames: np.ndarray
    fps: float
    source: str
    meta: dict[str, str] = field(default_factory=dict)
    matrix: np.ndarray | None = None
    images: list[str] | None = None
    landmarks: np.ndarray | None = None

    def column(self, name: str) -> np.ndarray:
        """The scores ``[N]`` of one blendshape (MediaPipe spelling); a clear error for an unknown name."""
        if name not in self.names:
            raise PerfcapError(f"no blendshape {name!r} in the reference (known: {', '.join(self.names)})")
        return self.scores[:, self.names.index(name)]


def _source_name(p: Path) -> str:
    """``p`` relative to the shared folder when under it (so shipped files name no machine's paths)."""
    try:
        return p.resolve().relative_to(shared_dir().resolve()).as_posix()
    except ValueError:
        return p.as_posix()


def run_blendshapes(
    video: str | os.PathLike | None = None, images: Sequence[str | os.PathLike] | None = None,
    every: int = 1, start: int = 0, stop: int | None = None,
) -> Reference:
    """Read blendshapes with MediaPipe FaceLandmarker from ``video`` (frames ``start, start+every, ...`` below
    ``stop``, VIDEO mode: tracked frame to frame) or from still ``images`` (IMAGE mode, each on its own).

    Needs the labeller environment (:func:`perfcap.face.labeller.labeller_python`). Returns a
    :class:`Reference` with the landmarks too.
    """
    from perfcap.face.video import video_info

    if (video is None) == (images is None):
        raise PerfcapError("give a video or a list of images to read blendshapes from, not both or neither")
    if every < 1 or start < 0 or (stop is not None and stop <= start):
        raise PerfcapError(f"bad frame range: every={every} start={start} stop={stop} "
                           "(every >= 1, start >= 0, stop > start)")
    py = labeller_python()
    if video is not None:
        info = video_info(video)  # a clear error for a missing or unreadable video, before the worker starts
        args = ["--video", str(video), "--every", str(every), "--start", str(start),
                "--stop", str(-1 if stop is None else stop)]
        source = what = _source_name(Path(video))
    else:
        if (every, start, stop) != (1, 0, None):
            raise PerfcapError("every/start/stop apply to a video, not to images")
        paths = [require_file(p, "an image") for p in images]
        if not paths:
            raise PerfcapError("no images given")
        args = ["--images", *map(str, paths)]
        folders = {p.parent for p in paths}
        source = _source_name(folders.pop()) if len(folders) == 1 else "(several folders)"
        what = f"{len(paths)} images in {source}"
    with tempfile.TemporaryDirectory() as td:
        out = Path(td) / "blendshapes.npz"
        r = subprocess.run([str(py), str(WORKER), str(out), *args], capture_output=True, text=True)
        if r.returncode != 0 or not out.exists():
            # MediaPipe's own info and warning lines (glog "I0000 ...", "W0000 ...") are noise here
            lines = [ln for ln in (r.stderr or "").strip().splitlines()
                     if not re.match(r"[IW]\d{4} |INFO: |WARNING: All log messages before absl", ln)]
            tail = "\n".join(lines[-5:])
            raise PerfcapError(f"blendshape reader failed on {what} (exit {r.returncode}): {tail}")
        z = dict(np.load(out))
    names = [str(n) for n in z["names"]] or list(MEDIAPIPE_NAMES)
    if names != list(MEDIAPIPE_NAMES):
        raise PerfcapError(f"MediaPipe gave unexpected blendshape names: {names}")
    if len(z["frames"]) == 0:
        raise PerfcapError(f"the blendshape reader read no frames from {video}")
    meta = {"settings": str(z["settings"]), "model_sha256": str(z["model_sha256"]),
            "seconds": f"{float(z['seconds']):.2f}", "reader": "perfcap.face.reference.run_blendshapes"}
    fps = 0.0
    if video is not None:
        fps = info.fps
        meta["video_frames"] = str(info.n_frames)  # the container's count, to compare with len(frames)
        meta["worker_fps"] = f"{float(z['fps']):g}"  # OpenCV's rate, which made VIDEO-mode timestamps
    return Reference(
        names=names, scores=z["scores"].astype(np.float32), found=z["found"].astype(bool),
        frames=z["frames"].astype(np.int64), fps=float(fps), source=source, meta=meta,
        matrix=z["matrix"].astype(np.float32),
        images=None if images is None else [Path(p).name for p in images],
        landmarks=z["landmarks"].astype(np.float32),
    )


def save_reference(ref: Reference, path: str | os.PathLike, landmarks: bool = False) -> Path:
    """Write ``ref`` to an ``.npz`` (scores as float16: 0..1 to about 5e-4, and NaN survives; matrix
    float32); ``landmarks`` too when asked (they are large: 2.9 kB a picture in float16). Atomic."""
    n = len(ref.frames)
    if ref.scores.shape != (n, len(ref.names)) or ref.found.shape != (n,):
        raise PerfcapError(f"inconsistent reference: scores {ref.scores.shape}, found {ref.found.shape}, "
                           f"{n} frames, {len(ref.names)} names")
    arrays: dict[str, np.ndarray] = {
        "names": np.array(ref.names), "scores": ref.scores.astype(np.float16), "found": ref.found.astype(bool),
        "frames": ref.frames.astype(np.int64), "fps": np.float64(ref.fps), "source": np.array(ref.source),
        "meta": np.array(json.dumps(ref.meta, sort_keys=True)),
    }
    if ref.matrix is not None:
        arrays["matrix"] = ref.matrix.astype(np.float32)
    if ref.images is not None:
        arrays["names_of_images"] = np.array(ref.images)
    if landmarks and ref.landmarks is not None:
        arrays["landmarks"] = ref.landmarks.astype(np.float16)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:  # a file object: np.savez would append .npz to the temporary's name
            np.savez_compressed(f, **arrays)
    return Path(path)


def load_reference(path: str | os.PathLike) -> Reference:
    """Read a file :func:`save_reference` wrote (scores back as float32); a clear error for any other file."""
    z = read_npz(path, WHAT)
    missing = [k for k in ("names", "scores", "found", "frames", "fps", "source", "meta") if k not in z]
    if missing:
        raise PerfcapError(f"{path}: not {WHAT} (no {', '.join(missing)})")
    names = [str(n) for n in z["names"]]
    n = len(z["frames"])
    if z["scores"].shape != (n, len(names)) or z["found"].shape != (n,):
        raise PerfcapError(f"{path}: not {WHAT} (scores {z['scores'].shape} for {n} frames, {len(names)} names)")
    try:
        meta = json.loads(str(z["meta"]))
    except ValueError:
        raise PerfcapError(f"{path}: not {WHAT} (its meta is not JSON)") from None
    images = [str(s) for s in z["names_of_images"]] if "names_of_images" in z else None
    return Reference(
        names=names, scores=z["scores"].astype(np.float32), found=z["found"].astype(bool),
        frames=z["frames"].astype(np.int64), fps=float(z["fps"]), source=str(z["source"]), meta=meta,
        matrix=z["matrix"].astype(np.float32) if "matrix" in z else None, images=images,
        landmarks=z["landmarks"].astype(np.float32) if "landmarks" in z else None,
    )


def ict_expression_names() -> list[str]:
    """ICT-FaceKit's 53 expression names, in its order (from the shared ``ict_facekit.npz``, names only)."""
    from perfcap.config import shared_path

    with np.load(shared_path("data", "face", "ict-facekit", "ict_facekit.npz")) as z:  # reads that member only
        return [str(n) for n in z["expression_names"]]


def to_ict_names(
    names: Sequence[str], scores: np.ndarray, ict_names: Sequence[str] | None = None,
) -> tuple[list[str], np.ndarray]:
    """A reading ``scores`` [N, len(names)] under ARKit/MediaPipe ``names`` as ``(ict, values [N, M])``: the
    ICT-FaceKit names (default :func:`ict_expression_names`, in its order) that have a source column.

    ICT's ``mouthSmile_L`` reads ``mouthSmileLeft`` (:func:`perfcap.speech.controls.arkit_name`, the forward
    spelling); ICT splits what ARKit has once, so ``cheekPuff_L`` and ``cheekPuff_R`` both read ``cheekPuff``
    (and ``browInnerUp_L``/``_R`` read ``browInnerUp``). No swap of sides: both say the subject's left (see the
    module docstring). ``_neutral`` has no ICT counterpart and is dropped; an ICT name with no source
    (``tongueOut`` would be one in reverse) is left out.
    """
    ict_names = list(ict_names) if ict_names is not None else ict_expression_names()
    col = {n: i for i, n in enumerate(names)}
    out_names: list[str] = []
    idx: list[int] = []
    for n in ict_names:
        src = arkit_name(n)
        if src in col:
            out_names.append(n)
            idx.append(col[src])
    scores = np.asarray(scores)
    return out_names, scores[:, idx]


def smile(ref: Reference) -> np.ndarray:
    """The smile reading ``[N]``: the mean of ``mouthSmileLeft`` and ``mouthSmileRight`` (NaN where no face)."""
    return 0.5 * (ref.column("mouthSmileLeft") + ref.column("mouthSmileRight"))


def photo_pairs(ref: Reference) -> tuple[list[str], np.ndarray, np.ndarray]:
    """The people photographed both neutral and smiling (``frl_NNN_03_neutral.jpg``, ``frl_NNN_08_smiling.jpg``)
    in a reading of images: ``(people, neutral [P], smiling [P])``, row indices into ``ref``."""
    if ref.images is None:
        raise PerfcapError(f"the reference of {ref.source} is a video, not photos")
    rows: dict[str, dict[str, int]] = {}
    for i, name in enumerate(ref.images):
        m = re.fullmatch(r"(frl_\d+)_\d+_(neutral|smiling)\.\w+", name)
        if m:
            rows.setdefault(m.group(1), {})[m.group(2)] = i
    people = sorted(p for p, d in rows.items() if len(d) == 2)
    if not people:
        raise PerfcapError(f"no neutral/smiling photo pairs among the images of {ref.source}")
    return (people, np.array([rows[p]["neutral"] for p in people], np.int64),
            np.array([rows[p]["smiling"] for p in people], np.int64))


def auc(pos: np.ndarray, neg: np.ndarray) -> float:
    """Area under the ROC curve of a score that should be higher for ``pos`` [P] than for ``neg`` [Q]: the
    chance that a random positive outscores a random negative, ties counting half (Mann-Whitney U / PQ).
    1.0 separates them perfectly, 0.5 is chance. Non-finite values are an error (drop no-face rows first)."""
    pos, neg = np.asarray(pos, np.float64).ravel(), np.asarray(neg, np.float64).ravel()
    if len(pos) == 0 or len(neg) == 0:
        raise PerfcapError("auc needs at least one positive and one negative score")
    if not (np.isfinite(pos).all() and np.isfinite(neg).all()):
        raise PerfcapError("auc got non-finite scores (frames with no face?); drop them first")
    d = pos[:, None] - neg[None, :]  # [P, Q]; P and Q are small here (tens to thousands)
    return float(((d > 0).sum() + 0.5 * (d == 0).sum()) / d.size)


def shipped(stem: str) -> Reference:
    """A shipped reading, ``models/face/reference/STEM.npz`` (``franck_mediapipe``, ``photos_mediapipe``, ...)."""
    return load_reference(require_file(SHIPPED / f"{stem}.npz", "a shipped MediaPipe reading"))
