"""``perfcap view RESULT -o view.html``: one self-contained page that plays a result in any browser.

RESULT is a glTF perfcap wrote (a solved take, ``-o take.glb``; the talking head, ``speech animate -o
line.glb``) or a BVH (turned into the same glTF). The page holds the glTF (base64) and the viewer script:
three.js and its glTF loader, bundled by esbuild when perfcap is set up (``tools/viewer``,
``scripts/setup.d/viewer.sh``), so it opens offline. It shows the animation with a timeline, play/pause,
frame step and speed; frame k is at k / rate s (glTF time 0 is frame 0). With a sound file (``--audio``)
the sound plays with the animation and is its clock.
"""

from __future__ import annotations

import base64
import html
import json
import os
import tempfile
from pathlib import Path

import numpy as np

from perfcap.anim.io import write_text_atomic
from perfcap.config import REPO_ROOT
from perfcap.errors import PerfcapError, require_file

BUNDLE = REPO_ROOT / "tools" / "viewer" / "dist" / "viewer.js"
VIDEO_BUNDLE = BUNDLE.with_name("video.js")
VIDEOS = {".mp4": "video/mp4", ".webm": "video/webm"}

VIDEO_PAGE = """<!doctype html>
<html><head><meta charset="utf-8"><title>{title}</title>
<style>
 html, body {{ margin: 0; height: 100%; background: #202428; color: #ddd; font: 13px sans-serif; }}
 #stage {{ position: absolute; inset: 0 0 44px 0; display: flex; align-items: center; justify-content: center; }}
 #box {{ position: relative; height: 100%; aspect-ratio: {aspect}; max-width: 100%; }}
 #box video, #box canvas {{ position: absolute; inset: 0; width: 100%; height: 100%; }}
 #bar {{ position: absolute; left: 0; right: 0; bottom: 0; height: 44px; display: flex; gap: 8px;
        align-items: center; padding: 0 10px; background: #15181b; }}
 #frame {{ flex: 1; }}
</style></head>
<body><div id="stage"><div id="box"><video id="video" muted preload="auto" src="data:{mime};base64,{video}"></video>
<canvas id="overlay"></canvas></div></div>
<div id="bar"><button id="play">play</button><button id="prev">&lt;</button><button id="next">&gt;</button>
<input id="frame" type="range" min="0" max="0" step="1" value="0"><span id="label"></span>
<select id="speed"><option>0.25</option><option>0.5</option><option selected>1</option><option>2</option></select>
<span>{title}</span></div>
<script type="application/octet-stream" id="perfcap-landmarks" data-meta="{meta}">{data}</script>
<script>{bundle}</script>
</body></html>
"""


def write_video_view(video: str | os.PathLike, landmarks: str | os.PathLike, out: str | os.PathLike,
                     title: str | None = None) -> Path:
    """The page of a video with its tracked landmarks (``perfcap face track -o L.csv``) drawn over it,
    frame by frame: frame k of the labels over the video at k / fps s."""
    from perfcap.face.labels import load_labels
    from perfcap.face.video import video_info

    v = require_file(video)
    mime = VIDEOS.get(v.suffix.lower())
    if mime is None:
        raise PerfcapError(f"{v}: the page plays {', '.join(VIDEOS)} video")
    if not VIDEO_BUNDLE.exists():
        raise PerfcapError(f"{VIDEO_BUNDLE} is missing: run scripts/setup.sh (it builds the viewer with npm)")
    info, lab = video_info(v), load_labels(landmarks)
    xy = np.where(lab.found[:, None, None], lab.points, np.nan).astype(np.float32)
    meta = {"frames": int(info.n_frames or lab.frames.max() + 1), "fps": float(info.fps), "points": int(lab.n_points),
            "frame_index": [int(f) for f in lab.frames]}
    title = title or v.name
    page = VIDEO_PAGE.format(title=html.escape(title), aspect=f"{info.width} / {info.height}", mime=mime,
                             video=base64.b64encode(v.read_bytes()).decode("ascii"),
                             meta=html.escape(json.dumps(meta)), data=base64.b64encode(xy.tobytes()).decode("ascii"),
                             bundle=VIDEO_BUNDLE.read_text().replace("</script", "<\\/script"))
    return write_text_atomic(out, page, inputs=[v, landmarks])
INPUTS = (".glb", ".gltf", ".bvh", ".bvh.gz")
AUDIO = {".wav": "audio/wav", ".ogg": "audio/ogg", ".flac": "audio/flac", ".mp3": "audio/mpeg"}

PAGE = """<!doctype html>
<html><head><meta charset="utf-8"><title>{title}</title>
<style>
 html, body {{ margin: 0; height: 100%; background: #202428; color: #ddd; font: 13px sans-serif; }}
 #view {{ position: absolute; inset: 0 0 44px 0; }}
 #bar {{ position: absolute; left: 0; right: 0; bottom: 0; height: 44px; display: flex; gap: 8px;
        align-items: center; padding: 0 10px; background: #15181b; }}
 #frame {{ flex: 1; }}
</style></head>
<body><div id="view"></div>
<div id="bar"><button id="play">play</button><button id="prev">&lt;</button><button id="next">&gt;</button>
<input id="frame" type="range" min="0" max="0" step="1" value="0"><span id="label"></span>
<select id="speed"><option>0.25</option><option>0.5</option><option selected>1</option><option>2</option></select>
<span>{title}</span></div>
{audio}{markers}{beside}<script type="application/octet-stream" id="perfcap-data" data-meta="{meta}">{data}</script>
<script>{bundle}</script>
</body></html>
"""


def _glb_bytes(path: Path) -> bytes:
    import pygltflib

    if path.suffix.lower() == ".glb":
        return path.read_bytes()
    if path.suffix.lower() == ".gltf":
        return b"".join(pygltflib.GLTF2.load(str(path)).save_to_bytes())
    from perfcap.anim import gltf
    from perfcap.anim.bvh import read_bvh

    bvh = read_bvh(path)
    rot, pos = bvh.local_pose()
    with tempfile.TemporaryDirectory() as d:
        return gltf.write_skeleton(Path(d) / "take.glb", bvh.skeleton, rot, pos, bvh.fps).read_bytes()


def _timing(glb: bytes) -> tuple[int, float]:
    """Frames and rate (Hz) of the first animation: its keys are one per frame from time 0."""
    import pygltflib

    g = pygltflib.GLTF2.load_from_bytes(glb)
    if not g.animations:
        return 1, 30.0
    acc = g.accessors[g.animations[0].samplers[0].input]
    n, end = int(acc.count), float(acc.max[0]) if acc.max else 0.0
    return n, (n - 1) / end if n > 1 and end > 0 else 30.0


def write_view(result: str | os.PathLike, out: str | os.PathLike, title: str | None = None,
               audio: str | os.PathLike | None = None, markers: tuple[list[str], np.ndarray] | None = None,
               beside: str | os.PathLike | None = None, report: str | os.PathLike | None = None) -> Path:
    """Write the page for ``result`` (module docstring) to ``out`` (``.html``), atomically. ``audio``: a
    sound file played with it (a talking head's line: WAV, Ogg, FLAC or MP3, embedded as it is).
    ``markers``: the observed markers drawn with a solved take, ``(names, [F, M, 3] cm, Y up, NaN where
    missing)``, one row per frame of the result. ``beside``: a second result of the same take (a baseline's
    solve), drawn 1 m to the side in another colour, on the same timeline. ``report``: a ``perfcap body
    evaluate --report`` JSON; each joint of its ``per_joint`` gets a sphere coloured by its mean position
    error (green 10 mm or less, red 50 mm or more)."""
    p = require_file(result)
    if not p.name.lower().endswith(INPUTS):
        raise PerfcapError(f"{p}: perfcap view plays {', '.join(INPUTS)} files")
    if not BUNDLE.exists():
        raise PerfcapError(f"{BUNDLE} is missing: run scripts/setup.sh (it builds the viewer with npm)")
    glb = _glb_bytes(p)
    frames, fps = _timing(glb)
    title = title or p.name
    meta = {"frames": frames, "fps": fps, "title": title}
    if report is not None:
        from perfcap.anim.io import read_document

        per_joint = read_document(report, "a perfcap body evaluate report", "json").get("per_joint")
        try:
            meta["joint_error_mm"] = {str(j): float(v["position_mm"]["mean"]) for j, v in per_joint.items()}
        except (AttributeError, KeyError, TypeError, ValueError):
            raise PerfcapError(f"{report}: no per-joint position errors (a 'perfcap body evaluate --report' file "
                               "has them)") from None
    sound = ""
    if audio is not None:  # the file as it is: browsers play these four themselves
        a = require_file(audio)
        mime = AUDIO.get(a.suffix.lower())
        if mime is None:
            raise PerfcapError(f"{a}: the page plays {', '.join(AUDIO)} sound files")
        sound = f'<audio id="audio" preload="auto" src="data:{mime};base64,{base64.b64encode(a.read_bytes()).decode()}"></audio>\n'
    points = ""
    if markers is not None:
        names, xyz = markers
        if len(xyz) != frames:
            raise PerfcapError(f"the markers have {len(xyz)} frames, {p} has {frames}: give the take it was solved from")
        data = (np.asarray(xyz, np.float32) * 0.01).tobytes()  # cm -> the page's metres
        info = html.escape(json.dumps({"markers": len(names), "names": list(names)}))
        points = (f'<script type="application/octet-stream" id="perfcap-markers" data-meta="{info}">'
                  f'{base64.b64encode(data).decode("ascii")}</script>\n')
    second = ""
    if beside is not None:
        b = require_file(beside)
        if not b.name.lower().endswith(INPUTS):
            raise PerfcapError(f"{b}: perfcap view plays {', '.join(INPUTS)} files")
        glb2 = _glb_bytes(b)
        if _timing(glb2)[0] != frames:
            raise PerfcapError(f"{b} has {_timing(glb2)[0]} frames, {p} has {frames}: give two results of one take")
        second = (f'<script type="application/octet-stream" id="perfcap-beside" data-offset="1.0">'
                  f'{base64.b64encode(glb2).decode("ascii")}</script>\n')
    page = PAGE.format(title=html.escape(title), meta=html.escape(json.dumps(meta)), audio=sound, markers=points,
                       beside=second,
                       data=base64.b64encode(glb).decode("ascii"), bundle=BUNDLE.read_text().replace("</script", "<\\/script"))
    return write_text_atomic(out, page, inputs=[p] + [q for q in (audio, beside, report) if q])
