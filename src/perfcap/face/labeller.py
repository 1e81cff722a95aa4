"""The labeller: mediapipe's face mesh (a maintained tracker from PyPI) plays the existing pipeline that
tracked some frames, producing *training labels only*; perfcap's own tracking never uses it.

mediapipe 0.10.21 pins numpy<2, so it lives in its own environment (``.venv-labeller``, made by
``PERFCAP_FACE_LABELLER=1 bash scripts/setup.d/face.sh``); this module runs ``_mediapipe_worker.py``
with that environment's Python and converts its 468-point mesh to the chosen landmark set.
"""

from __future__ import annotations

import os
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from perfcap.config import REPO_ROOT
from perfcap.errors import PerfcapError
from perfcap.face.labels import Labels, mesh_to_ibug68
from perfcap.face.video import video_info

WORKER = Path(__file__).with_name("_mediapipe_worker.py")


def labeller_python() -> Path:
    """``$PERFCAP_LABELLER_PYTHON`` or ``<repo>/.venv-labeller/bin/python``; a clear error if absent."""
    env = os.environ.get("PERFCAP_LABELLER_PYTHON")
    p = Path(env) if env else REPO_ROOT / ".venv-labeller" / "bin" / "python"
    if not p.exists():
        raise PerfcapError(
            f"labeller environment not found ({p}); create it with "
            "'PERFCAP_FACE_LABELLER=1 bash scripts/setup.d/face.sh' or set PERFCAP_LABELLER_PYTHON")
    return p


def run_labeller(
    video: str | os.PathLike, every: int = 1, static: bool = False, refine: bool = False,
    start: int = 0, stop: int | None = None, points: str = "ibug68",
) -> Labels:
    """Label frames ``start, start+every, ...`` of ``video`` with mediapipe face mesh.

    ``static`` detects in every frame independently (no tracking; the second labeller used for the
    labeller floor); ``points``: ``ibug68`` (68 points, see :mod:`perfcap.face.labels`) or ``mesh``
    (all 468). Returns :class:`Labels` in pixel coordinates; frames without a face have ``found`` false.
    """
    info = video_info(video)
    py = labeller_python()
    with tempfile.TemporaryDirectory() as td:
        out = Path(td) / "mesh.npz"
        cmd = [str(py), str(WORKER), str(video), str(out), "--every", str(every), "--start", str(start),
               "--stop", str(-1 if stop is None else stop)]
        cmd += ["--static"] * static + ["--refine"] * refine
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0 or not out.exists():
            tail = "\n".join((r.stderr or "").strip().splitlines()[-5:])
            raise PerfcapError(f"labeller failed on {video} (exit {r.returncode}): {tail}")
        z = np.load(out)
        mesh, frames, found = z["mesh"], z["frames"], z["found"]
        settings = str(z["settings"])
    if len(frames) == 0:
        raise PerfcapError(f"labeller read no frames from {video}")
    if points == "ibug68":
        pts = mesh_to_ibug68(mesh)
    elif points == "mesh":
        pts = mesh
    else:
        raise PerfcapError(f"unknown landmark set {points!r} (ibug68 or mesh)")
    meta = {"labeller": settings, "landmark_set": points, "video": Path(video).name}
    return Labels(frames, pts, found, None, info.width, info.height, info.fps, meta)
