"""``perfcap view RESULT -o view.html``: one self-contained page that plays a result in any browser.

RESULT is a glTF perfcap wrote (a solved take, ``body solve -o take.glb``; the talking head, ``speech animate
-o line.glb``) or a BVH (turned into the same glTF), or a video with the landmarks ``face track`` wrote. The
page holds its data (base64) and the viewer script, bundled by esbuild when perfcap is set up
(``tools/viewer``, ``scripts/setup.d/viewer.sh``: three.js and its glTF loader for a result, a small canvas
overlay for a video), so it opens offline. Timeline, play/pause, frame step, speed; frame k is at k / rate s
(glTF time 0 is frame 0). With a sound file (``--audio``) the sound plays with the animation and is its clock.

A stage-spanning module (body takes, speech heads, face landmarks), so it sits beside the stages, not in
``anim``.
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

DIST = REPO_ROOT / "tools" / "viewer" / "dist"
INPUTS = (".glb", ".gltf", ".bvh", ".bvh.gz")
AUDIO = {".wav": "audio/wav", ".ogg": "audio/ogg", ".flac": "audio/flac", ".mp3": "audio/mpeg"}
VIDEOS = {".mp4": "video/mp4", ".webm": "video/webm"}

PAGE = """<!doctype html>
<html><head><meta charset="utf-8"><title>{title}</title>
<style>
 html, body {{ margin: 0; height: 100%; background: #202428; color: #ddd; font: 13px sans-serif; }}
 #view, #stage {{ position: absolute; inset: 0 0 44px 0; }}
 #stage {{ display: flex; align-items: center; justify-content: center; }}
 #box {{ position: relative; height: 100%; aspect-ratio: {aspect}; max-width: 100%; }}
 #box video, #box canvas {{ position: absolute; inset: 0; width: 100%; height: 100%; }}
 #bar {{ position: absolute; left: 0; right: 0; bottom: 0; height: 44px; display: flex; gap: 8px;
        align-items: center; padding: 0 10px; background: #15181b; }}
 #frame {{ flex: 1; }}
</style></head>
<body>{body}
<div id="bar"><button id="play">play</button><button id="prev">&lt;</button><button id="next">&gt;</button>
<input id="frame" type="range" min="0" max="0" step="1" value="0"><span id="label"></span>
<select id="speed"><option>0.25</option><option>0.5</option><option selected>1</option><option>2</option></select>
<span>{title}</span></div>
{data}<script>{bundle}</script>
</body></html>
"""


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def _data(element_id: str, data: bytes, **attrs) -> str:
    """Bytes in the page: a script element of base64 the viewer decodes, ``attrs`` as its data-* (JSON)."""
    extra = "".join(f' data-{k}="{html.escape(v if isinstance(v, str) else json.dumps(v))}"' for k, v in attrs.items())
    return f'<script type="application/octet-stream" id="{element_id}"{extra}>{_b64(data)}</script>\n'


def _page(out, title: str, body: str, data: str, bundle: str, inputs: list, aspect: str = "1") -> Path:
    script = DIST / bundle
    if not script.exists():
        raise PerfcapError(f"{script} is missing: run scripts/setup.sh (it builds the viewer with npm)")
    page = PAGE.format(title=html.escape(title), body=body, data=data, aspect=aspect,
                       bundle=script.read_text().replace("</script", "<\\/script"))
    return write_text_atomic(out, page, inputs=inputs)


def _result(path: str | os.PathLike) -> tuple[Path, bytes, int, float]:
    """A result as glTF binary bytes, with its frames and rate (Hz): the first animation's keys, one per
    frame from time 0."""
    import pygltflib

    p = require_file(path)
    name = p.name.lower()
    if not name.endswith(INPUTS):
        raise PerfcapError(f"{p}: perfcap view plays {', '.join(INPUTS)} files")
    if name.endswith(".glb"):
        glb = p.read_bytes()
    elif name.endswith(".gltf"):
        glb = b"".join(pygltflib.GLTF2.load(str(p)).save_to_bytes())
    else:
        from perfcap.anim import gltf
        from perfcap.anim.bvh import read_bvh

        bvh = read_bvh(p)
        with tempfile.TemporaryDirectory() as d:
            glb = gltf.write_skeleton(Path(d) / "take.glb", bvh.skeleton, *bvh.local_pose(), bvh.fps).read_bytes()
    g = pygltflib.GLTF2.load_from_bytes(glb)
    if not g.animations:
        return p, glb, 1, 30.0
    acc = g.accessors[g.animations[0].samplers[0].input]
    n, end = int(acc.count), float(acc.max[0]) if acc.max else 0.0
    return p, glb, n, (n - 1) / end if n > 1 and end > 0 else 30.0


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
    p, glb, frames, fps = _result(result)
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
    data = ""
    if audio is not None:  # the file as it is: browsers play these four themselves
        a = require_file(audio)
        mime = AUDIO.get(a.suffix.lower())
        if mime is None:
            raise PerfcapError(f"{a}: the page plays {', '.join(AUDIO)} sound files")
        data += f'<audio id="audio" preload="auto" src="data:{mime};base64,{_b64(a.read_bytes())}"></audio>\n'
    if markers is not None:
        names, xyz = markers
        if len(xyz) != frames:
            raise PerfcapError(f"the markers have {len(xyz)} frames, {p} has {frames}: give the take it was solved from")
        data += _data("perfcap-markers", (np.asarray(xyz, np.float32) * 0.01).tobytes(),  # cm -> the page's m
                      meta={"markers": len(names), "names": list(names)})
    if beside is not None:
        b, glb2, frames2, _ = _result(beside)
        if frames2 != frames:
            raise PerfcapError(f"{b} has {frames2} frames, {p} has {frames}: give two results of one take")
        data += _data("perfcap-beside", glb2, offset="1.0")
    data += _data("perfcap-data", glb, meta=meta)
    return _page(out, title, '<div id="view"></div>', data, "viewer.js", [p] + [q for q in (audio, beside, report) if q])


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
    info, lab = video_info(v), load_labels(landmarks)
    xy = np.where(lab.found[:, None, None], lab.points, np.nan).astype(np.float32)
    meta = {"frames": int(info.n_frames or lab.frames.max() + 1), "fps": float(info.fps), "points": int(lab.n_points),
            "frame_index": [int(f) for f in lab.frames]}
    body = (f'<div id="stage"><div id="box"><video id="video" muted preload="auto" '
            f'src="data:{mime};base64,{_b64(v.read_bytes())}"></video><canvas id="overlay"></canvas></div></div>')
    return _page(out, title or v.name, body, _data("perfcap-landmarks", xy.tobytes(), meta=meta), "video.js",
                 [v, landmarks], aspect=f"{info.width} / {info.height}")
