"""Exports: named curves (JSON/CSV/TSV, ARKit or ICT spelling) and Rhubarb Lip Sync mouth cues.

Rhubarb JSON: ``{"metadata": {"soundFile": ..., "duration": s}, "mouthCues": [{"start", "end", "value"}]}``;
Rhubarb TSV: one ``start<TAB>shape`` line per cue (seconds, 2 decimals), the last line the end time with ``X``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from perfcap.anim import curves as curves_io
from perfcap.anim.curves import Curves
from perfcap.anim.io import write_text_atomic
from perfcap.errors import PerfcapError, unknown_suffix
from perfcap.speech.controls import to_arkit
from perfcap.speech.rules import mouth_cues

FORMATS = ("json", "csv", "tsv", "rhubarb-json", "rhubarb-tsv", "gltf", "usd", "fbx")


def rhubarb_json(cues: list[dict], duration: float, sound_file: str = "") -> str:
    return json.dumps({"metadata": {"soundFile": sound_file, "duration": round(duration, 2)},
                       "mouthCues": [{"start": round(c["start"], 2), "end": round(c["end"], 2), "value": c["value"]}
                                     for c in cues]}, indent=1)


def rhubarb_tsv(cues: list[dict], duration: float) -> str:
    lines = [f"{c['start']:.2f}\t{c['value']}" for c in cues]
    if not cues or cues[-1]["value"] != "X":
        lines.append(f"{duration:.2f}\tX")
    return "\n".join(lines) + "\n"


def named(curves: Curves, names: str = "arkit") -> Curves:
    """Curves with ARKit (``mouthSmileLeft``, one ``cheekPuff``) or ICT (``mouthSmile_L``) names."""
    if names == "ict":
        return curves
    if names != "arkit":
        raise PerfcapError(f"unknown name set {names!r} (arkit, ict)")
    n, v = to_arkit(curves.values, curves.names)
    return Curves(n, v, curves.fps, dict(curves.metadata))


SUFFIX_FORMATS = {".json": "json", ".csv": "csv", ".tsv": "tsv", ".glb": "gltf", ".gltf": "gltf", ".usda": "usd",
                  ".usdc": "usd", ".usd": "usd", ".fbx": "fbx"}


def write_head(curves: Curves, out: str | os.PathLike, fmt: str = "gltf", inputs=()) -> Path:
    """The ICT-FaceKit head (:mod:`perfcap.face.ict`) with its 53 expressions as glTF morph targets, USD blend
    shapes or FBX shape keys (``fmt``) and ``curves`` (ICT names) as their animated weights, one key per frame;
    expressions the curves lack stay 0."""
    from perfcap.anim import fbx, gltf, usd
    from perfcap.face.ict import FaceModel

    fm = FaceModel()
    verts, tris, deltas = fm.compact()
    w = np.zeros((len(curves.values), len(fm.names)), np.float32)
    for i, n in enumerate(fm.names):
        if n in curves.names:
            w[:, i] = curves[n]
    write = {"gltf": gltf.write_morph_animation, "usd": usd.write_blend_shapes, "fbx": fbx.write_morph_animation}[fmt]
    return write(out, verts, tris, fm.names, deltas, w, curves.fps, inputs)


def write(curves: Curves, out: str | os.PathLike, fmt: str | None = None, names: str = "arkit",
          sound_file: str = "", cues: list[dict] | None = None, inputs=()) -> Path:
    """Write ``curves`` (ICT names, :data:`perfcap.speech.controls.CONTROLS` order) in ``fmt``.

    ``fmt``: ``json`` (curves + mouth cues), ``csv``/``tsv`` (curve table), ``rhubarb-json`` /
    ``rhubarb-tsv`` (cues only), ``gltf``, ``usd``, ``fbx`` (the ICT head animated, :func:`write_head`). Default from the suffix (:data:`SUFFIX_FORMATS`); any other suffix needs
    ``fmt``, so a typo never silently writes one format under another's name.
    """
    out = Path(out)
    if fmt is None:
        fmt = SUFFIX_FORMATS.get(out.suffix.lower())
        if fmt is None:
            raise unknown_suffix(out, SUFFIX_FORMATS, "or give --format")
    if fmt not in FORMATS:
        raise PerfcapError(f"unknown format {fmt!r} (choose from {', '.join(FORMATS)})")
    if cues is None:  # a cue head's own (animate puts them in the metadata), else read off the curves
        cues = curves.metadata.get("mouthCues") or mouth_cues(curves.values, curves.fps)
    if fmt == "rhubarb-json":
        return write_text_atomic(out, rhubarb_json(cues, curves.duration, sound_file), inputs)
    if fmt == "rhubarb-tsv":
        return write_text_atomic(out, rhubarb_tsv(cues, curves.duration), inputs)
    if fmt in ("gltf", "usd", "fbx"):
        return write_head(curves, out, fmt, inputs)
    c = named(curves, names)
    if fmt == "json":
        c.metadata = {**c.metadata, "soundFile": sound_file, "names": names, "mouthCues": cues}
    return curves_io.write(c, out, fmt, inputs)
