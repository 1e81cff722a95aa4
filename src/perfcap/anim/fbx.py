"""FBX out, through Blender's exporter (no maintained FBX writer exists outside Blender).

perfcap writes the take as glTF (:mod:`perfcap.anim.gltf`), Blender imports it and exports FBX 7.4 with
the animation baked at the take's rate, one key per frame, frame 0 first (``blender_fbx.py``, run by
Blender's own Python). Blender is PyPI ``bpy`` 5.0 in its own environment, ``.venv-blender`` (made by
``scripts/setup.sh``; ``PERFCAP_BLENDER_PYTHON`` names another). Axes and units are Blender's FBX
defaults: Y up, -Z forward, centimetres in the file (FBX's unit), which Blender, Maya and engines import
as they exported.
"""

from __future__ import annotations

import os
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from perfcap.anim import gltf
from perfcap.anim.io import atomic_path
from perfcap.anim.skeleton import Skeleton
from perfcap.config import REPO_ROOT
from perfcap.errors import PerfcapError

SUFFIXES = (".fbx",)


def blender_python() -> Path:
    """The Python that has Blender (``bpy``): ``PERFCAP_BLENDER_PYTHON`` or ``.venv-blender``."""
    p = Path(os.environ.get("PERFCAP_BLENDER_PYTHON") or REPO_ROOT / ".venv-blender" / "bin" / "python")
    if not p.exists():
        raise PerfcapError(f"FBX is written by Blender, and {p} is missing: run scripts/setup.sh (it makes "
                           ".venv-blender) or set PERFCAP_BLENDER_PYTHON to a Python with bpy")
    return p


def _through_blender(p: Path, write_gltf, frames: int, fps: float, inputs=()) -> Path:
    """``write_gltf(path)`` writes a glTF; Blender turns it into ``p`` (``.fbx``), atomically."""
    if p.suffix.lower() not in SUFFIXES:
        raise PerfcapError(f"{p}: unknown FBX suffix (use .fbx)")
    py = blender_python()
    with tempfile.TemporaryDirectory() as d, atomic_path(p, inputs) as tmp:
        src = write_gltf(Path(d) / "take.glb")
        r = subprocess.run([str(py), str(Path(__file__).with_name("blender_fbx.py")), str(src), str(tmp), str(fps),
                            str(frames)], capture_output=True, text=True)
        if r.returncode != 0 or not tmp.stat().st_size:
            raise PerfcapError(f"Blender could not write {p}: {(r.stderr or r.stdout).strip()[-500:]}")
    return p


def write_skeleton(path: str | os.PathLike, skeleton: Skeleton, local_rot: np.ndarray, local_pos: np.ndarray,
                   fps: float, inputs=()) -> Path:
    """:func:`perfcap.anim.gltf.write_skeleton`'s take as ``.fbx``, exported by Blender (module docstring)."""
    return _through_blender(Path(path), lambda g: gltf.write_skeleton(g, skeleton, local_rot, local_pos, fps),
                            len(local_rot), fps, inputs)


def write_morph_animation(path: str | os.PathLike, vertices: np.ndarray, triangles: np.ndarray, names: list[str],
                          deltas: np.ndarray, weights: np.ndarray, fps: float, inputs=()) -> Path:
    """:func:`perfcap.anim.gltf.write_morph_animation`'s mesh as ``.fbx`` (shape keys, their weights baked)."""
    return _through_blender(Path(path), lambda g: gltf.write_morph_animation(g, vertices, triangles, names, deltas,
                                                                            weights, fps), len(weights), fps, inputs)
