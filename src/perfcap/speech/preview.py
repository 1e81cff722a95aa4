"""Preview: the ICT-FaceKit face driven by the curves, beside the curve plot, with the audio, as MP4.

CPU renderer: orthographic front view; triangles of the face, mouth socket, gums and teeth (vertex ranges
from the ICT-FaceKit topology table) are back-face culled, sorted far to near and filled with OpenCV
(painter's algorithm), Lambert shaded. The curve plot is drawn once with matplotlib; a cursor moves over it.
Frames are piped to ffmpeg (H.264) with the audio muxed in (AAC).
"""

from __future__ import annotations

import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from perfcap.anim.curves import Curves
from perfcap.anim.io import atomic_path
from perfcap.face.ict import RANGES, FaceModel
from perfcap.errors import PerfcapError
from perfcap.speech.features import SR
from perfcap.speech.rules import cue_frames, mouth_shapes

PLOT = ["jawOpen", "mouthClose", "mouthFunnel", "mouthPucker", "mouthSmile_L", "mouthPress_L", "mouthRollLower"]


def render_face(fm: FaceModel, v: np.ndarray, size: int, view: tuple[float, float, float, float]) -> np.ndarray:
    """BGR image ``[size, size, 3]`` of mesh vertices ``v`` ``[V, 3]`` (orthographic, +z towards the camera)."""
    import cv2

    cx, cy, scale, _ = view
    img = np.full((size, size, 3), 28, np.uint8)
    p = v[fm.tri]  # [F, 3, 3]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    front = n[:, 2] > 0
    n = n[front] / (np.linalg.norm(n[front], axis=1, keepdims=True) + 1e-9)
    light = np.array([0.3, 0.4, 0.87])
    shade = np.clip(n @ light, 0.15, 1.0)
    pts = p[front]
    order = np.argsort(pts[:, :, 2].mean(1))
    xy = np.empty((len(pts), 3, 2), np.int32)
    xy[..., 0] = ((pts[..., 0] - cx) * scale + size / 2) * 16
    xy[..., 1] = (size / 2 - (pts[..., 1] - cy) * scale) * 16
    col = (fm.color[front] * shade[:, None]).astype(np.uint8)
    for k in order:
        cv2.fillConvexPoly(img, xy[k], col[k].tolist(), lineType=cv2.LINE_8, shift=4)
    return img


def curve_panel(curves: Curves, width: int, height: int) -> np.ndarray:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(width / 100, height / 100), dpi=100)
    ax = fig.add_axes([0.07, 0.1, 0.9, 0.85])
    t = np.arange(len(curves.values)) / curves.fps
    for n in PLOT:
        if n in curves.names:
            ax.plot(t, curves[n], label=n, lw=1.2)
    ax.set_xlim(0, max(curves.duration, 1e-3))
    ax.set_ylim(-0.02, 1.0)
    ax.set_xlabel("s")
    ax.legend(loc="upper right", fontsize=7, ncol=2)
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., [2, 1, 0]].copy()
    plt.close(fig)
    return img


def render(audio_path, audio: np.ndarray, curves: Curves, out, size: int = 360) -> Path:
    """Write an MP4 of the face driven by ``curves`` (ICT names) beside the plot, audio ``[samples]`` 16 kHz."""
    import cv2
    import soundfile as sf

    ff = shutil.which("ffmpeg")
    if ff is None:
        raise PerfcapError("ffmpeg not found (run scripts/setup.sh)")
    fm = FaceModel()
    sel = fm.neutral[: RANGES["face"][1]]
    lo, hi = sel.min(0), sel.max(0)
    # frame the lower two thirds of the face (mouth in the middle)
    cy = lo[1] + 0.35 * (hi[1] - lo[1])
    view = (float((lo[0] + hi[0]) / 2), float(cy), size / (1.15 * (hi[0] - lo[0])), 0.0)
    pw = int(size * 1.6)
    plot = curve_panel(curves, pw, size)
    plot = cv2.resize(plot, (pw, size))
    x0, x1 = 0.07 * pw, 0.97 * pw
    W, H = size + pw, size
    W += W % 2
    cues = curves.metadata.get("mouthCues")  # a cue head's, else read off the curves
    shapes = cue_frames(cues, len(curves.values), curves.fps) if cues else mouth_shapes(curves.values)
    with tempfile.TemporaryDirectory() as td, atomic_path(out, inputs=[audio_path]) as tmp:
        wav = Path(td) / "a.wav"
        sf.write(str(wav), audio, SR)
        cmd = [ff, "-loglevel", "error", "-y", "-f", "rawvideo", "-pix_fmt", "bgr24", "-s", f"{W}x{H}",
               "-r", f"{curves.fps:g}", "-i", "-", "-i", str(wav), "-c:v", "libx264", "-preset", "veryfast",
               "-pix_fmt", "yuv420p", "-c:a", "aac", "-shortest", "-f", "mp4", str(tmp)]
        proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stderr=subprocess.PIPE)
        try:
            for k, row in enumerate(curves.values):
                w = {n: float(row[i]) for i, n in enumerate(curves.names)}
                face = render_face(fm, fm.vertices(w), size, view)
                cv2.putText(face, shapes[k], (10, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.9, (255, 255, 255), 2)
                panel = plot.copy()
                xc = int(x0 + (x1 - x0) * k / max(1, len(curves.values)))
                cv2.line(panel, (xc, 0), (xc, size - 1), (0, 0, 255), 1)
                frame = np.zeros((H, W, 3), np.uint8)
                frame[:, :size] = face
                frame[:, size:size + pw] = panel
                proc.stdin.write(frame.tobytes())
            proc.stdin.close()
        except BrokenPipeError:
            pass
        err = proc.stderr.read().decode(errors="replace")
        if proc.wait() != 0:
            raise PerfcapError(f"ffmpeg failed: {err.strip()[:300]}")
    return Path(out)
