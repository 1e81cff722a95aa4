"""The rules-based system: timed phonemes -> viseme targets -> curves with coarticulation.

1. Each phoneme maps to a viseme class (:data:`PHONEME_CLASS`, normalised IPA; ARPAbet and SAMPA go through
   :func:`perfcap.speech.phonemes.normalise`), each class to a target in control space (:data:`TARGETS`).
   Diphthongs (``aɪ``, ``oʊ``, ``ɐʊ``...) split into two targets (60 % / 40 % of the duration).
2. Coarticulation by dominance blending (Cohen & Massaro 1993): a segment's dominance is its class weight on
   the segment and decays exponentially before it (anticipation, ``tau_ant``) and after it (carry-over,
   ``tau_carry``); each control is the dominance-weighted mean of the targets. Lingual and glottal consonants
   have low dominance on the lip-shape controls, so vowel rounding spreads across them ("strew").
3. Closures: in the middle of every p/b/m the lips are forced shut (``mouthClose`` = ``jawOpen``, lip
   raisers 0), faded in and out over ``closure_ramp`` seconds, after the final light smoothing.

Language differences live in the phoneme inventories that espeak-ng/MBROLA/pocketsphinx emit for English,
Spanish and Portuguese (e.g. Spanish ``β ð ɣ`` approximants, Portuguese nasal vowels and ``ɐ``); every symbol
they emit for those languages is in the table (unknown symbols fall back to a neutral, weak target).
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter1d

from perfcap.speech.controls import INDEX, N_CONTROLS, base_columns, lip_aperture
from perfcap.speech.phonemes import Phone, normalise

# ------------------------------------------------------------------------------------- viseme targets
# values on base controls (sided ones set on both sides); unspecified = 0
TARGETS: dict[str, dict[str, float]] = {
    "sil": {},
    "bilabial": {"jawOpen": 0.06, "mouthClose": 0.06, "mouthPress": 0.35, "mouthRollLower": 0.1,
                 "mouthRollUpper": 0.08},
    "nasal_bilabial": {"jawOpen": 0.05, "mouthClose": 0.05, "mouthPress": 0.2, "mouthRollLower": 0.05},
    "labiodental": {"jawOpen": 0.08, "mouthClose": 0.02, "mouthRollLower": 0.5, "mouthUpperUp": 0.25,
                    "mouthShrugUpper": 0.1},
    "dental": {"jawOpen": 0.15, "mouthLowerDown": 0.15, "mouthUpperUp": 0.05, "mouthStretch": 0.1},
    "alveolar": {"jawOpen": 0.13, "mouthLowerDown": 0.1, "mouthStretch": 0.08},
    "sibilant": {"jawOpen": 0.06, "mouthStretch": 0.25, "mouthSmile": 0.15, "mouthLowerDown": 0.2,
                 "mouthUpperUp": 0.15},
    "lateral": {"jawOpen": 0.22, "mouthLowerDown": 0.1, "mouthStretch": 0.05},
    "rhotic_tap": {"jawOpen": 0.16, "mouthLowerDown": 0.08},
    "rhotic_en": {"jawOpen": 0.1, "mouthFunnel": 0.3, "mouthPucker": 0.25, "mouthShrugUpper": 0.1},
    "uvular": {"jawOpen": 0.22, "mouthLowerDown": 0.05},
    "postalveolar": {"jawOpen": 0.08, "mouthFunnel": 0.45, "mouthPucker": 0.15, "mouthShrugUpper": 0.2,
                     "mouthUpperUp": 0.2, "mouthLowerDown": 0.2},
    "palatal": {"jawOpen": 0.1, "mouthSmile": 0.25, "mouthStretch": 0.15},
    "velar": {"jawOpen": 0.18, "mouthLowerDown": 0.05},
    "glottal": {"jawOpen": 0.2},
    "w": {"jawOpen": 0.05, "mouthPucker": 0.75, "mouthFunnel": 0.2},
    # vowels
    "i": {"jawOpen": 0.12, "mouthSmile": 0.45, "mouthStretch": 0.3, "mouthUpperUp": 0.1, "mouthLowerDown": 0.15},
    "ɪ": {"jawOpen": 0.2, "mouthSmile": 0.3, "mouthStretch": 0.2, "mouthLowerDown": 0.15},
    "y": {"jawOpen": 0.1, "mouthPucker": 0.6, "mouthFunnel": 0.2},
    "e": {"jawOpen": 0.3, "mouthSmile": 0.35, "mouthStretch": 0.2, "mouthLowerDown": 0.2},
    "ɛ": {"jawOpen": 0.42, "mouthSmile": 0.2, "mouthLowerDown": 0.3, "mouthStretch": 0.1},
    "æ": {"jawOpen": 0.55, "mouthStretch": 0.3, "mouthLowerDown": 0.35, "mouthUpperUp": 0.15},
    "a": {"jawOpen": 0.65, "mouthLowerDown": 0.25, "mouthUpperUp": 0.05},
    "ɑ": {"jawOpen": 0.7, "mouthLowerDown": 0.2},
    "ʌ": {"jawOpen": 0.45, "mouthLowerDown": 0.15},
    "ɐ": {"jawOpen": 0.38, "mouthLowerDown": 0.12},
    "ə": {"jawOpen": 0.28, "mouthLowerDown": 0.08},
    "ɔ": {"jawOpen": 0.5, "mouthFunnel": 0.4, "mouthPucker": 0.1},
    "o": {"jawOpen": 0.33, "mouthFunnel": 0.45, "mouthPucker": 0.35},
    "ʊ": {"jawOpen": 0.2, "mouthPucker": 0.45, "mouthFunnel": 0.25},
    "u": {"jawOpen": 0.12, "mouthPucker": 0.8, "mouthFunnel": 0.3},
    "ɝ": {"jawOpen": 0.25, "mouthFunnel": 0.35, "mouthPucker": 0.2},
    "ø": {"jawOpen": 0.28, "mouthPucker": 0.5, "mouthFunnel": 0.3},
    "œ": {"jawOpen": 0.4, "mouthPucker": 0.35, "mouthFunnel": 0.35},
    "ɨ": {"jawOpen": 0.18, "mouthStretch": 0.1},
}

# class weight (dominance) on the segment; lip_weight: dominance on lip-shape controls relative to it
DOMINANCE: dict[str, tuple[float, float]] = {
    "sil": (0.5, 1.0), "bilabial": (1.0, 1.0), "nasal_bilabial": (1.0, 1.0), "labiodental": (1.0, 1.0),
    "dental": (0.6, 0.4), "alveolar": (0.5, 0.25), "sibilant": (0.7, 0.6), "lateral": (0.5, 0.3),
    "rhotic_tap": (0.4, 0.25), "rhotic_en": (0.7, 0.8), "uvular": (0.4, 0.25), "postalveolar": (0.8, 0.9),
    "palatal": (0.5, 0.5), "velar": (0.35, 0.25), "glottal": (0.1, 0.1), "w": (0.9, 1.0), "ə": (0.35, 0.5),
}
VOWEL_DOMINANCE = (0.7, 1.0)
LIP_SHAPE = ("mouthFunnel", "mouthPucker", "mouthSmile", "mouthStretch", "mouthDimple")

PHONEME_CLASS: dict[str, str] = {}
for _c, _syms in {
    "bilabial": "p b ɓ ʙ", "nasal_bilabial": "m", "labiodental": "f v ɱ ʋ", "dental": "θ ð",
    "alveolar": "t d n ɗ ʈ ɖ ɳ", "sibilant": "s z ts dz ɕ ʑ ʂ ʐ",
    "lateral": "l ɫ ɭ ɬ ɮ ʟ", "rhotic_tap": "ɾ r ɽ", "rhotic_en": "ɹ ɻ", "uvular": "ʁ ʀ χ ɢ q",
    "postalveolar": "ʃ ʒ tʃ dʒ", "palatal": "j ɲ ʎ ʝ c ɟ ç", "velar": "k ɡ ŋ x ɣ ɰ",
    "glottal": "h ɦ ʔ ħ ʕ", "w": "w ʍ ɥ β",
    "i": "i", "ɪ": "ɪ ɪə", "y": "y ʏ", "e": "e eə", "ɛ": "ɛ", "æ": "æ", "a": "a ä ɶ", "ɑ": "ɑ ɒ",
    "ʌ": "ʌ ɜ", "ɐ": "ɐ ᵻ", "ə": "ə ɘ ɵ", "ɔ": "ɔ", "o": "o ɤ", "ʊ": "ʊ ʊə", "u": "u ɯ ʉ",
    "ɝ": "ɝ ɚ", "ø": "ø", "œ": "œ", "ɨ": "ɨ", "sil": "sil",
}.items():
    for _s in _syms.split():
        PHONEME_CLASS[_s] = _c


def _target_vector(cls: str) -> np.ndarray:
    v = np.zeros(N_CONTROLS)
    for base, val in TARGETS[cls].items():
        v[base_columns(base)] = val
    return v


_TARGET_VEC = {c: _target_vector(c) for c in TARGETS}
_LIP_COLS = np.array([i for b in LIP_SHAPE for i in base_columns(b)])


def classify(symbol: str) -> list[str]:
    """Viseme classes of one normalised phoneme: one, or two for a diphthong/cluster (``aɪ`` -> a, ɪ)."""
    s = normalise(symbol)
    if s in PHONEME_CLASS:
        return [PHONEME_CLASS[s]]
    # greedy decomposition into known symbols (longest first)
    out, k = [], 0
    while k < len(s):
        for L in (2, 1):
            if s[k:k + L] in PHONEME_CLASS:
                out.append(PHONEME_CLASS[s[k:k + L]])
                k += L
                break
        else:
            k += 1  # unknown character (diacritic): skip
    return out or ["ə"]


def segments(phones: list[Phone]) -> list[tuple[float, float, str]]:
    """Timed phonemes to timed viseme-class segments ``(start_s, end_s, class)``."""
    segs = []
    for p in phones:
        cls = classify(p.symbol)
        if len(cls) == 1:
            segs.append((p.start, p.end, cls[0]))
        else:
            cuts = [p.start] + [p.start + (p.end - p.start) * (0.6 if len(cls) == 2 else (i + 1) / len(cls))
                                for i in range(len(cls) - 1)] + [p.end]
            segs += [(cuts[i], cuts[i + 1], c) for i, c in enumerate(cls)]
    return segs


def curves_from_phones(
    phones: list[Phone],
    fps: float = 100.0,
    duration: float | None = None,
    tau_ant: float = 0.07,
    tau_carry: float = 0.05,
    smooth_s: float = 0.012,
    closure_ramp: float = 0.02,
    strength: float = 1.0,
) -> np.ndarray:
    """Rules-based curves from timed phonemes.

    ``phones``: timed phonemes (seconds). ``fps``: curve rate in Hz; frame ``k`` is at time ``k / fps``.
    ``duration``: seconds (default: the last phone's end). ``tau_ant``/``tau_carry``: dominance decay in
    seconds before/after a segment. ``smooth_s``: Gaussian smoothing (seconds). ``strength`` scales the
    targets (articulation effort). Returns ``[frames, N_CONTROLS]`` float32 in 0..1, order ``CONTROLS``.
    """
    if duration is None:
        duration = phones[-1].end if phones else 0.0
    n = int(round(duration * fps))
    out = np.zeros((n, N_CONTROLS), np.float32)
    if n == 0 or not phones:
        return out
    t = np.arange(n) / fps
    segs = segments(phones)
    num = np.zeros((n, N_CONTROLS))
    den = np.full((n, N_CONTROLS), 1e-6)
    closures = []
    for s0, s1, cls in segs:
        w, lipw = DOMINANCE.get(cls, VOWEL_DOMINANCE)
        d = np.where(t < s0, (s0 - t) / tau_ant, np.where(t > s1, (t - s1) / tau_carry, 0.0))
        m = d < 8
        if not m.any():
            continue
        dom = w * np.exp(-d[m])
        domc = np.repeat(dom[:, None], N_CONTROLS, axis=1)
        domc[:, _LIP_COLS] *= lipw
        num[m] += domc * _TARGET_VEC[cls] * strength
        den[m] += domc
        if cls in ("bilabial", "nasal_bilabial"):
            closures.append((s0, s1))
    out = num / den
    if smooth_s > 0:
        out = gaussian_filter1d(out, smooth_s * fps, axis=0, mode="nearest")
    # closures: lips shut in the middle of every p/b/m
    jaw, close = INDEX["jawOpen"], INDEX["mouthClose"]
    open_cols = base_columns("mouthLowerDown") + base_columns("mouthUpperUp")
    for s0, s1 in closures:
        c, half = (s0 + s1) / 2, max((s1 - s0) * 0.3, 0.5 / fps)
        dist = np.maximum(np.abs(t - c) - half, 0)
        wgt = np.clip(1 - dist / closure_ramp, 0, 1)
        mk = wgt > 0
        if not mk.any():
            continue
        wk = wgt[mk][:, None]
        seg = out[mk]
        seg[:, jaw] = (1 - wk[:, 0]) * seg[:, jaw] + wk[:, 0] * np.minimum(seg[:, jaw], 0.12)
        seg[:, close] = (1 - wk[:, 0]) * seg[:, close] + wk[:, 0] * seg[:, jaw]
        seg[:, open_cols] *= 1 - wk
        for b in ("mouthFunnel",):
            cols = base_columns(b)
            seg[:, cols] = np.minimum(seg[:, cols], (1 - wk) * 1 + wk * 0.15)
        out[mk] = seg
    return np.clip(out, 0, 1).astype(np.float32)


# ------------------------------------------------------------------------------------- mouth cues
def mouth_shapes(values: np.ndarray) -> np.ndarray:
    """Per-frame Rhubarb shape letters ``[frames]`` (dtype ``<U1``) from curves ``[frames, N_CONTROLS]``.

    Decision list on the controls (works the same on rule and model curves):
    lips together (:func:`lip_aperture` < 0.04): ``A`` when pressed/closed against the jaw, else ``X`` (rest);
    ``mouthRollLower`` > 0.3: ``G``; ``mouthPucker`` > 0.45: ``F``; ``mouthFunnel`` > 0.3 or pucker > 0.25: ``E``;
    ``jawOpen`` > 0.55: ``D``; > 0.3: ``C``; otherwise ``B``. ``H`` (long L) needs the phonemes: see
    :func:`mouth_cues_from_phones`.
    """
    v = np.asarray(values, dtype=np.float64)
    if len(v) == 0:
        return np.zeros(0, "<U1")
    g = lambda b: v[:, base_columns(b)].mean(axis=1)  # noqa: E731
    ap = lip_aperture(v)
    jaw, press, close = g("jawOpen"), g("mouthPress"), g("mouthClose")
    out = np.full(len(v), "B", "<U1")
    out[jaw > 0.3] = "C"
    out[jaw > 0.55] = "D"
    out[(g("mouthFunnel") > 0.3) | (g("mouthPucker") > 0.25)] = "E"
    out[g("mouthPucker") > 0.45] = "F"
    out[g("mouthRollLower") > 0.3] = "G"
    closed = ap < 0.04
    out[closed] = np.where((press > 0.1) | (close > 0.03), "A", "X")[closed]
    return out


def mouth_cues(values: np.ndarray, fps: float, min_frames: int = 2) -> list[dict]:
    """Rhubarb-style cues ``[{"start": s, "end": s, "value": "A".."H"|"X"}]`` from curves at ``fps`` Hz.

    Runs shorter than ``min_frames`` are merged into the previous cue, except closures (``A``).
    """
    return shapes_to_cues(mouth_shapes(values), fps, min_frames)


def shapes_to_cues(shapes: np.ndarray, fps: float, min_frames: int = 2) -> list[dict]:
    """Per-frame shape letters to merged cues (see :func:`mouth_cues`)."""
    cues: list[list] = []
    for k, s in enumerate(shapes):
        if cues and cues[-1][2] == s:
            cues[-1][1] = k + 1
        else:
            cues.append([k, k + 1, str(s)])
    merged: list[list] = []
    for c in cues:
        if merged and ((c[1] - c[0] < min_frames and c[2] != "A") or merged[-1][2] == c[2]):
            merged[-1][1] = c[1]
        else:
            merged.append(c)
    return [{"start": round(a / fps, 3), "end": round(b / fps, 3), "value": s} for a, b, s in merged]


def cue_frames(cues: list[dict], n_frames: int, fps: float) -> np.ndarray:
    """Cues (:func:`mouth_cues`) back to one shape letter per frame ``[n_frames]`` at ``fps`` (``X`` where
    no cue covers a frame)."""
    out = np.full(n_frames, "X", "<U1")
    for c in cues:
        out[int(round(c["start"] * fps)):int(round(c["end"] * fps))] = c["value"]
    return out


def mouth_cues_from_phones(phones: list[Phone], values: np.ndarray, fps: float, min_frames: int = 2) -> list[dict]:
    """Cues from curves, with ``H`` where a lateral (l) lasts longer than 80 ms (Rhubarb's extended shape)."""
    shapes = mouth_shapes(values)
    for p in phones:
        if p.end - p.start > 0.08 and PHONEME_CLASS.get(normalise(p.symbol)) == "lateral":
            a, b = int(round(p.start * fps)), int(round(p.end * fps))
            shapes[a:b] = "H"
    return shapes_to_cues(shapes, fps, min_frames)
