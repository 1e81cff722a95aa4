"""The speech control set: ARKit-style blendshape curves, 0..1, in the ICT-FaceKit spelling.

``CONTROLS`` is the order of the model's output channels and of the rules' curves. Names follow ICT-FaceKit
(``mouthSmile_L``); :func:`arkit_name` gives ARKit's spelling (``mouthSmileLeft``). ARKit has one ``cheekPuff``:
exports average ``cheekPuff_L``/``cheekPuff_R`` into it.
"""

from __future__ import annotations

import numpy as np

# base controls; "_LR" ones exist as _L and _R with the same value from the rules
BASE = [
    ("jawOpen", False), ("jawForward", False), ("mouthClose", False), ("mouthFunnel", False),
    ("mouthPucker", False), ("mouthSmile", True), ("mouthStretch", True), ("mouthRollLower", False),
    ("mouthRollUpper", False), ("mouthShrugLower", False), ("mouthShrugUpper", False), ("mouthPress", True),
    ("mouthLowerDown", True), ("mouthUpperUp", True), ("mouthDimple", True), ("cheekPuff", True),
]

CONTROLS: list[str] = []
for _name, _sided in BASE:
    CONTROLS += [f"{_name}_L", f"{_name}_R"] if _sided else [_name]
N_CONTROLS = len(CONTROLS)
INDEX = {n: i for i, n in enumerate(CONTROLS)}
BASE_NAMES = [b for b, _ in BASE]


def base_columns(base: str) -> list[int]:
    """Column indices of a base control (one, or the _L and _R pair)."""
    return [i for i, n in enumerate(CONTROLS) if n == base or n in (f"{base}_L", f"{base}_R")]


def arkit_name(name: str) -> str:
    """ICT spelling to ARKit spelling: ``mouthSmile_L`` -> ``mouthSmileLeft``; ``cheekPuff_L`` and
    ``browInnerUp_L`` -> ``cheekPuff``, ``browInnerUp`` (ARKit has one of each)."""
    for single in ("cheekPuff", "browInnerUp"):
        if name.startswith(single):
            return single
    if name.endswith("_L"):
        return name[:-2] + "Left"
    if name.endswith("_R"):
        return name[:-2] + "Right"
    return name


def to_arkit(values: np.ndarray, names: list[str] | None = None) -> tuple[list[str], np.ndarray]:
    """Curves ``[frames, len(names)]`` to ARKit names (duplicates such as cheekPuff averaged)."""
    names = names or CONTROLS
    out_names: list[str] = []
    cols: dict[str, list[int]] = {}
    for i, n in enumerate(names):
        a = arkit_name(n)
        if a not in cols:
            cols[a] = []
            out_names.append(a)
        cols[a].append(i)
    out = np.stack([values[:, cols[a]].mean(axis=1) for a in out_names], axis=1) if len(values) else \
        np.zeros((0, len(out_names)))
    return out_names, out


def lip_aperture(values):
    """A proxy for the lip opening, ``[...]``, from curves ``[..., N_CONTROLS]`` (numpy, or torch for a loss).

    ARKit semantics: ``jawOpen`` opens the lips with the jaw, ``mouthClose`` closes them against it,
    ``mouthLowerDown``/``mouthUpperUp`` pull the lips apart. 0 means the lips meet.
    """
    v = values if hasattr(values, "detach") else np.asarray(values)
    jaw, close = v[..., INDEX["jawOpen"]], v[..., INDEX["mouthClose"]]
    lower = v[..., base_columns("mouthLowerDown")].mean(-1)
    upper = v[..., base_columns("mouthUpperUp")].mean(-1)
    return (jaw - close).clip(min=0) + 0.3 * lower + 0.3 * upper


# Rhubarb Lip Sync mouth shapes
CUE_SHAPES = "ABCDEFGHX"
CUE_DOC = {
    "A": "closed mouth (P, B, M)", "B": "slightly open, clenched teeth (most consonants, EE)",
    "C": "open mouth (EH, AE)", "D": "wide open (AA)", "E": "slightly rounded (AO, ER)",
    "F": "puckered (UW, OW, W)", "G": "upper teeth on lower lip (F, V)", "H": "tongue raised (long L)",
    "X": "idle, rest",
}
