"""Evaluation: what ``perfcap speech animate`` produces against the rules curves of the true phonemes.

``perfcap speech evaluate --data DATA [--split val|test]`` (issue 9). Every utterance of the split runs the
model exactly as ``animate`` does (:func:`_run_model`: streamed MFCC -> U-Net -> noise gate), from the audio
only, and is compared at 100 Hz with the cached reference curves (the rules on the reference phones).
Figures are pooled per voice, per kind (:data:`KINDS`), per language and per kind x language:

- every control's Pearson r and MAE; "driven" controls are those the rules move in the group (reference
  std > :data:`DRIVEN_STD`), and the minimum r over them is reported with its control;
- the **bilabial closure rate**: a p/b/m segment of the reference phones counts as shut when the lip
  aperture (:func:`perfcap.speech.controls.lip_aperture`) reaches under :data:`CLOSURE_FRACTION` x the
  utterance's vowel peak aperture (90th percentile over vowel frames, floored at :data:`PEAK_FLOOR`)
  somewhere on the segment's frames +-1 frame; the same for the reference curves;
- mouth-cue frame accuracy (the model's :func:`perfcap.speech.rules.mouth_shapes` against the reference's
  shapes with ``H`` from the phones) and the share of bilabial frames shown as ``A``.

Also the rules path a user with a transcript gets (English synthetic voices: pocketsphinx alignment of the
known text, then the rules), non-speech sounds (silence, noise, buzz, scream), the shared recordings without
transcripts, and bf16 against fp32. :func:`passes` holds the issue's targets (:data:`TARGETS`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch

from perfcap.errors import PerfcapError
from perfcap.speech import audio as audio_mod
from perfcap.speech import data as data_mod
from perfcap.speech import infer, rules
from perfcap.speech.controls import CONTROLS, INDEX, N_CONTROLS, lip_aperture
from perfcap.speech.features import FPS, SR
from perfcap.speech.phonemes import Phone

CLOSURE_FRACTION = 0.25  # shut: aperture under this share of the utterance's vowel peak aperture
PEAK_FLOOR = 0.05  # vowel peak aperture floor; a mouth whose peak stays under it never counts as shut
DRIVEN_STD = 0.01  # a control is "driven" in a group when its reference std exceeds this
BILABIAL = ("bilabial", "nasal_bilabial")
VOWELS = frozenset(set(rules.TARGETS) - set(rules.DOMINANCE) | {"ə"})  # viseme classes that are vowels
# "real_processed": real recordings through a vocoder (realdata.deepen), a kind of their own in the reports
KINDS = {"espeak": "synthetic", "mbrola": "synthetic", "vocal": "synthetic", "piper": "neural_tts",
         "fsdd": "real", "asterisk": "real", "librispeech": "real", "recording": "real", "librivox": "real",
         "asterisk_deep": "real_processed"}
READ_SPEECH = ("librispeech", "recording", "asterisk", "librivox")  # real read speech: the "real_read" group (a subset of "real")
SPLITS = ("val", "test")
# the issue's targets: (group table, group, metric, minimum, required). Not required = checked when present.
TARGETS = [
    ("kind_languages", "synthetic/en", "min_driven_r", 0.7, True),
    ("kind_languages", "synthetic/es", "min_driven_r", 0.7, True),
    ("kind_languages", "synthetic/pt", "min_driven_r", 0.7, True),
    ("kind_languages", "synthetic/en", "jawOpen_r", 0.8, True),
    ("kind_languages", "synthetic/es", "jawOpen_r", 0.7, True),
    ("kind_languages", "synthetic/pt", "jawOpen_r", 0.7, True),
    ("kinds", "real", "closure_rate", 0.9, True),
    ("kinds", "real_read", "cue_accuracy", 0.75, False),
]


# ------------------------------------------------------------------------------------------ metrics
def pearson(a: np.ndarray, b: np.ndarray) -> float:
    """Pearson r of two ``[frames]`` series; NaN when either is constant."""
    a = np.asarray(a, np.float64) - np.mean(a)
    b = np.asarray(b, np.float64) - np.mean(b)
    d = math.sqrt(float((a * a).sum() * (b * b).sum()))
    return float((a * b).sum() / d) if d > 1e-12 else float("nan")


def _num(x: float, nd: int = 4) -> float | None:
    """A rounded float for JSON; ``None`` for NaN (JSON has no NaN)."""
    return None if x is None or not math.isfinite(x) else round(float(x), nd)


def phones_of(meta: dict) -> list[Phone]:
    """The reference phones of a cached utterance's ``meta``."""
    return [Phone(float(p["start"]), float(p["end"]), p["symbol"]) for p in meta["phones"]]


def kind_of(meta: dict) -> str:
    """``"synthetic"``, ``"neural_tts"`` or ``"real"`` from the utterance's engine (``meta["real"]`` wins);
    ``"other"`` for an engine not in :data:`KINDS` (kept out of the targeted groups)."""
    if meta.get("real"):
        return "real"
    return KINDS.get(meta["engine"], "other")


def segment_frames(s0: float, s1: float, n: int, fps: float = FPS, pad: int = 0) -> tuple[int, int]:
    """Frames ``[k0, k1)`` of a segment ``s0..s1`` seconds (frame ``k`` at ``k / fps``), ``pad`` frames each
    side, clipped to ``[0, n)``. A segment shorter than a frame gets the frame nearest its middle."""
    k0, k1 = math.ceil(s0 * fps - 1e-6), math.ceil(s1 * fps - 1e-6)
    if k1 <= k0:
        k0 = int(round((s0 + s1) / 2 * fps))
        k1 = k0 + 1
    return max(0, k0 - pad), min(n, k1 + pad)


def class_segments(phones: list[Phone], classes) -> list[tuple[float, float]]:
    """``(start_s, end_s)`` of the viseme-class segments (:func:`perfcap.speech.rules.segments`, so
    diphthongs and clusters are split as the rules split them) whose class is in ``classes``."""
    return [(s0, s1) for s0, s1, c in rules.segments(phones) if c in classes]


def vowel_peak(curves: np.ndarray, phones: list[Phone], fps: float = FPS) -> float:
    """90th percentile of the lip aperture of ``curves [frames, N_CONTROLS]`` over the vowel frames
    (unfloored; 0 when there are none)."""
    ap = lip_aperture(curves)
    mask = np.zeros(len(ap), bool)
    for s0, s1 in class_segments(phones, VOWELS):
        k0, k1 = segment_frames(s0, s1, len(ap), fps)
        mask[k0:k1] = True
    return float(np.percentile(ap[mask], 90)) if mask.any() else 0.0


def closure_counts(curves: np.ndarray, phones: list[Phone], fps: float = FPS) -> tuple[int, int]:
    """``(shut, total)`` p/b/m segments of ``phones`` on curves ``[frames, N_CONTROLS]``.

    Shut: min lip aperture over the segment's frames +-1 frame < ``CLOSURE_FRACTION`` x the vowel peak
    (floored at ``PEAK_FLOOR``). A mouth whose vowel peak stays under ``PEAK_FLOOR`` shows no closure at
    all (nothing opens around it), so none of its segments count as shut: the floor alone would let a mouth
    that never opens pass, since its aperture is always under ``CLOSURE_FRACTION`` x the floor.
    """
    segs = class_segments(phones, BILABIAL)
    if not segs:
        return 0, 0
    peak = vowel_peak(curves, phones, fps)
    if peak < PEAK_FLOOR:
        return 0, len(segs)
    ap = lip_aperture(curves)
    thr = CLOSURE_FRACTION * peak
    shut = 0
    for s0, s1 in segs:
        k0, k1 = segment_frames(s0, s1, len(ap), fps, pad=1)
        shut += int(k1 > k0 and ap[k0:k1].min() < thr)
    return shut, len(segs)


def reference_shapes(curves: np.ndarray, phones: list[Phone], fps: float = FPS) -> np.ndarray:
    """Per-frame mouth shapes ``[frames]`` (``<U1``) with the phones known: the cues of
    :func:`perfcap.speech.rules.mouth_cues_from_phones` (``H`` on long laterals), expanded to frames.
    ``min_frames=1``: no run merging, so frame k is the shape of frame k."""
    return rules.cue_frames(rules.mouth_cues_from_phones(phones, curves, fps, min_frames=1), len(curves), fps)


def bilabial_mask(phones: list[Phone], n: int, fps: float = FPS) -> np.ndarray:
    """``[n]`` bool: frames inside the p/b/m segments of ``phones``."""
    m = np.zeros(n, bool)
    for s0, s1 in class_segments(phones, BILABIAL):
        k0, k1 = segment_frames(s0, s1, n, fps)
        m[k0:k1] = True
    return m


@dataclass
class Scored:
    """One utterance, scored: curves ``[frames, N_CONTROLS]`` (prediction, reference) and counts."""

    group: dict  # {"voice", "kind", "language", "engine"}
    pred: np.ndarray
    ref: np.ndarray
    closure: tuple[int, int]  # prediction: (shut, total)
    ref_closure: tuple[int, int]
    never_open: bool  # the prediction's vowel peak under PEAK_FLOOR
    cue_hits: int  # frames whose shape matches the reference shape
    bil_frames: int
    bil_A: int  # bilabial frames the prediction shows as "A"
    ref_bil_A: int


def score(pred: np.ndarray, ref: np.ndarray, phones: list[Phone], group: dict,
          pred_phones: list[Phone] | None = None, fps: float = FPS, pred_shapes: np.ndarray | None = None) -> Scored:
    """Score curves ``pred`` against the reference ``ref`` (``[frames, N_CONTROLS]``, ``fps`` Hz) of the
    reference ``phones``. ``pred_phones``: the phones the predicting path knows (the rules path with a
    transcript; its shapes then get ``H`` as ``animate --transcript`` writes them), ``None`` for the model.
    ``pred_shapes [frames]``: the mouth shapes a model's cue head gave (else they are read off ``pred``)."""
    n = min(len(pred), len(ref))
    pred, ref = np.asarray(pred[:n], np.float32), np.asarray(ref[:n], np.float32)
    ref_sh = reference_shapes(ref, phones, fps)
    if pred_shapes is not None:  # a cue head's own shapes
        pred_sh = np.asarray(pred_shapes)[:n]
    else:
        pred_sh = rules.mouth_shapes(pred) if pred_phones is None else reference_shapes(pred, pred_phones, fps)
    bil = bilabial_mask(phones, n, fps)
    return Scored(group=group, pred=pred, ref=ref, closure=closure_counts(pred, phones, fps),
                  ref_closure=closure_counts(ref, phones, fps),
                  never_open=vowel_peak(pred, phones, fps) < PEAK_FLOOR,
                  cue_hits=int((pred_sh == ref_sh).sum()), bil_frames=int(bil.sum()),
                  bil_A=int((pred_sh[bil] == "A").sum()), ref_bil_A=int((ref_sh[bil] == "A").sum()))


def _rate(k: int, n: int) -> float | None:
    return round(k / n, 4) if n else None


def group_metrics(items: list[Scored]) -> dict:
    """Pooled figures of scored utterances (frames concatenated for r and MAE; counts summed).

    Keys: ``utterances``, ``frames``, ``jawOpen_r``, ``jawOpen_mae``, ``mae`` (mean over controls),
    ``min_driven_r`` and ``min_driven_control`` (driven control with the lowest r; an undefined r counts
    as 0), ``driven_controls``, ``per_control`` {name: {``r``, ``mae``, ``ref_std``, ``driven``}},
    ``closure_shut``/``closure_total``/``closure_rate``, ``never_open_utterances``,
    ``reference_closure_shut``/``_total``/``_rate``, ``cue_accuracy``, ``bilabial_frames``,
    ``bilabial_as_A``, ``reference_bilabial_as_A``.
    """
    P = np.concatenate([s.pred for s in items]).astype(np.float64)
    T = np.concatenate([s.ref for s in items]).astype(np.float64)
    mae = np.abs(P - T).mean(0)
    std = T.std(0)
    r = [pearson(P[:, i], T[:, i]) for i in range(N_CONTROLS)]
    driven = [i for i in range(N_CONTROLS) if std[i] > DRIVEN_STD]
    rd = [(r[i] if math.isfinite(r[i]) else 0.0, CONTROLS[i]) for i in driven]
    worst = min(rd) if rd else (float("nan"), None)
    sh, tot = sum(s.closure[0] for s in items), sum(s.closure[1] for s in items)
    rsh, rtot = sum(s.ref_closure[0] for s in items), sum(s.ref_closure[1] for s in items)
    bf = sum(s.bil_frames for s in items)
    return {
        "utterances": len(items), "frames": int(len(P)),
        "jawOpen_r": _num(r[INDEX["jawOpen"]]), "jawOpen_mae": _num(mae[INDEX["jawOpen"]]),
        "mae": _num(mae.mean()), "min_driven_r": _num(worst[0]), "min_driven_control": worst[1],
        "driven_controls": [CONTROLS[i] for i in driven],
        "closure_shut": sh, "closure_total": tot, "closure_rate": _rate(sh, tot),
        "never_open_utterances": sum(s.never_open for s in items),
        "reference_closure_shut": rsh, "reference_closure_total": rtot, "reference_closure_rate": _rate(rsh, rtot),
        "cue_accuracy": _rate(sum(s.cue_hits for s in items), len(P)),
        "bilabial_frames": bf, "bilabial_as_A": _rate(sum(s.bil_A for s in items), bf),
        "reference_bilabial_as_A": _rate(sum(s.ref_bil_A for s in items), bf),
        "per_control": {n: {"r": _num(r[i]), "mae": _num(mae[i]), "ref_std": _num(std[i]),
                            "driven": bool(std[i] > DRIVEN_STD)} for i, n in enumerate(CONTROLS)},
    }


def grouped(items: list[Scored]) -> dict:
    """:func:`group_metrics` per ``voices``, ``kinds`` (plus ``real_read``), ``languages``, ``kind_languages``."""
    tables: dict[str, dict[str, list[Scored]]] = {"voices": {}, "kinds": {}, "languages": {}, "kind_languages": {}}
    for s in items:
        g = s.group
        tables["voices"].setdefault(g["voice"], []).append(s)
        tables["kinds"].setdefault(g["kind"], []).append(s)
        if g["engine"] in READ_SPEECH:
            tables["kinds"].setdefault("real_read", []).append(s)
        tables["languages"].setdefault(g["language"], []).append(s)
        tables["kind_languages"].setdefault(f'{g["kind"]}/{g["language"]}', []).append(s)
    return {t: {k: group_metrics(v) for k, v in sorted(d.items())} for t, d in tables.items()}


# ------------------------------------------------------------------------------------------ model path
def _run_model(model, a: np.ndarray, bf16: bool = False) -> np.ndarray:
    """What ``perfcap speech animate`` computes at 100 Hz: ``[frames, N_CONTROLS]`` from 16 kHz audio."""
    return infer.run_100hz(a, model, bf16)[0]


def group_of(meta: dict) -> dict:
    """The groups an utterance belongs to: voice key ``lang/engine:voice``, kind, language, engine."""
    return {"voice": f'{meta["language"]}/{meta["engine"]}:{meta["voice"]}', "kind": kind_of(meta),
            "language": meta["language"], "engine": meta["engine"]}


def select(utts: list[dict], max_per_voice: int) -> list[dict]:
    """The first ``max_per_voice`` utterances of each voice, in the split's order."""
    count: dict[str, int] = {}
    out = []
    for u in utts:
        k = group_of(u["meta"])["voice"]
        if count.get(k, 0) < max_per_voice:
            count[k] = count.get(k, 0) + 1
            out.append(u)
    return out


def _audio(u: dict) -> np.ndarray:
    return u["audio"].astype(np.float32) / 32768.0


def heldout(utts: list[dict], model, bf16: bool = False) -> dict:
    """The model path on the utterances, grouped (:func:`grouped`)."""
    items = []
    for u in utts:
        p, shapes = infer.run_100hz(_audio(u), model, bf16)
        items.append(score(p, u["curves"], phones_of(u["meta"]), group_of(u["meta"]), pred_shapes=shapes))
    return grouped(items)


def rules_aligned(utts: list[dict], max_per_voice: int = 30) -> dict:
    """The rules path with a transcript on English synthetic voices: pocketsphinx alignment of the known
    text (:func:`perfcap.speech.align.align_pocketsphinx`), rules curves, against the true-timing reference.
    At most ``max_per_voice`` utterances per voice (alignment is the slow part of the evaluation)."""
    from perfcap.speech import align

    eng = [u for u in utts if u["meta"]["language"] == "en" and kind_of(u["meta"]) == "synthetic"]
    eng = select(eng, max_per_voice)
    items: list[Scored] = []
    failed: dict[str, int] = {}
    errors: dict[str, int] = {}
    for u in eng:
        try:
            ph = align.align_pocketsphinx(_audio(u), u["meta"]["text"])
        except (PerfcapError, RuntimeError) as e:  # RuntimeError: pocketsphinx refusing a pronunciation
            v = group_of(u["meta"])["voice"]
            failed[v] = failed.get(v, 0) + 1
            msg = f"{type(e).__name__}: {str(e)[:60]}"
            errors[msg] = errors.get(msg, 0) + 1
            continue
        c = rules.curves_from_phones(ph, FPS, len(u["curves"]) / FPS)
        items.append(score(c, u["curves"], phones_of(u["meta"]), group_of(u["meta"]), pred_phones=ph))
    # failed alignments are left out of the figures (a user gets an error, not curves): read them with these
    return {"tried": len(eng), "failed": sum(failed.values()), "failed_by_voice": failed,
            "errors": dict(sorted(errors.items(), key=lambda kv: -kv[1])), **(grouped(items) if items else {})}


# ------------------------------------------------------------------------------------------ non-speech
def buzz(seconds: float = 3.0, f0: float | tuple[float, float] = 120.0, formants=((700, 130), (1200, 150)),
         centres=(0.6, 1.5, 2.4), width: float = 0.12, level: float = 0.5,
         seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A non-speech vocal-like sound: a glottal-pulse buzz through resonances, under Gaussian bursts.

    ``f0``: Hz, or ``(start, end)`` for a linear glide; ``formants``: ``(Hz, bandwidth Hz)`` pairs;
    ``centres``/``width``: burst centres and sigma in seconds; ``level``: peak amplitude.
    Returns ``(audio [samples] 16 kHz float32, envelope [samples] 0..1)``.
    """
    from scipy.signal import lfilter

    n = int(seconds * SR)
    t = np.arange(n) / SR
    f = np.linspace(*f0, n) if isinstance(f0, tuple) else np.full(n, float(f0))
    phase = np.cumsum(f / SR)
    src = np.zeros(n)
    src[1:][np.diff(np.floor(phase)) > 0] = 1.0  # one pulse per glottal period
    x = src
    for fc, bw in formants:
        r = np.exp(-np.pi * bw / SR)
        x = lfilter([1 - r], [1, -2 * r * np.cos(2 * np.pi * fc / SR), r * r], x)
    env = np.zeros(n)
    for c in centres:
        env += np.exp(-0.5 * ((t - c) / width) ** 2)
    env = np.clip(env, 0, 1)
    x = x * env
    x = x / (np.abs(x).max() + 1e-9) * level  # after the envelope, so the peak is exactly ``level``
    rng = np.random.default_rng(seed)
    return (x + rng.standard_normal(n) * 1e-4).astype(np.float32), env


def scream(seconds: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """A scream-like sound: loud (peak 0.9), pitch rising 250 -> 550 Hz, wide-open formants F1 900 Hz and
    F2 1400 Hz, one swell peaking at 1.5 s. Returns ``(audio [samples] 16 kHz, envelope [samples] 0..1)``."""
    return buzz(seconds, (250.0, 550.0), ((900, 160), (1400, 200), (2600, 300)), centres=(1.5,),
                width=0.45, level=0.9, seed=1)


def nonspeech(model) -> dict:
    """The model on sounds that are not speech: silence and noise (the mouth must rest), a voiced buzz in
    bursts and a scream (jawOpen must follow the loudness; the scream must open the jaw past 0.3)."""
    out = {}
    def noise(dbfs: float) -> np.ndarray:  # 3 s of white noise at ``dbfs`` RMS, the same draw for each level
        return (np.random.default_rng(0).standard_normal(3 * SR) * 10 ** (dbfs / 20)).astype(np.float32)

    for name, a in (("digital_silence_3s", np.zeros(3 * SR, np.float32)),
                    ("noise_-70dBFS_3s", noise(-70)), ("noise_-45dBFS_3s", noise(-45))):
        c = _run_model(model, a)
        out[name] = {"max_value": _num(c.max()), "max_frame_to_frame": _num(np.abs(np.diff(c, axis=0)).max()),
                     "max_lip_aperture": _num(lip_aperture(c).max())}
    for name, (a, env) in (("voiced_buzz_bursts", buzz()), ("scream", scream())):
        c = _run_model(model, a)
        e = env[::160][: len(c)]
        jaw = c[: len(e), INDEX["jawOpen"]]
        out[name] = {"jawOpen_vs_envelope_r": _num(pearson(jaw, e)), "jawOpen_max": _num(jaw.max()),
                     "jawOpen_at_peak": _num(jaw[e >= 0.9 * e.max()].max())}
    s = out["scream"]
    # the scream check: open past 0.3 at the peak and follow the swell (r >= 0.5, a loose bar: a scream is
    # not speech and the rules give no reference)
    s["ok"] = bool((s["jawOpen_at_peak"] or 0) > 0.3 and (s["jawOpen_vs_envelope_r"] or 0) >= 0.5)
    return out


# ------------------------------------------------------------------------------------------ recordings
def asr_hypothesis(a: np.ndarray) -> str:
    """pocketsphinx's English recognition of 16 kHz audio (default LM): a pseudo-transcript."""
    from pocketsphinx import Decoder

    d = Decoder(loglevel="FATAL")
    d.start_utt()
    d.process_raw((np.clip(a, -1, 1) * 32767).astype(np.int16).tobytes(), full_utt=True)
    d.end_utt()
    return d.hyp().hypstr if d.hyp() else ""


def real_recordings(model, english_reference: bool = True) -> dict:
    """Model behaviour on the recordings in ``../shared/data/speech`` (no transcripts): jawOpen vs loudness,
    how much the mouth moves. English ones also get a pseudo-reference: pocketsphinx's recognised words,
    aligned, through the rules (not ground truth: recognition errors included)."""
    from perfcap.config import shared_path
    from perfcap.speech import align

    folder = shared_path("data", "speech")
    out = {}
    for f in sorted(folder.iterdir()):
        if f.suffix.lower() not in (".wav", ".ogg", ".flac", ".aiff"):
            continue
        a = audio_mod.load(f)
        c = _run_model(model, a)
        db = infer.frame_db(a, len(c))
        jaw, ap = c[:, INDEX["jawOpen"]], lip_aperture(c)
        speech = db > db.max() - 35
        out[f.name] = {
            "seconds": round(len(a) / SR, 2), "jawOpen_mean": _num(jaw.mean()),
            "jawOpen_p95": _num(np.percentile(jaw, 95)),
            "jawOpen_vs_loudness_r": _num(pearson(jaw, np.clip(db, db.max() - 60, None))),
            "open_fraction_in_loud_frames": _num((ap[speech] > 0.1).mean()),
            "closures_per_second": round(float(((ap[1:] < 0.03) & (ap[:-1] >= 0.03)).sum() / (len(a) / SR)), 3),
        }
        if english_reference and not f.name.startswith("french"):
            hyp = asr_hypothesis(a)
            try:
                phones = align.align_pocketsphinx(a, hyp)
            except PerfcapError as e:
                out[f.name]["asr_reference"] = {"hypothesis": hyp, "error": str(e)}
                continue
            ref = rules.curves_from_phones(phones, FPS, len(c) / FPS)
            g = group_metrics([score(c, ref, phones, {})])
            keep = ("jawOpen_r", "mae", "min_driven_r", "min_driven_control", "closure_shut", "closure_total",
                    "closure_rate", "cue_accuracy", "bilabial_as_A")
            out[f.name]["asr_reference"] = {"hypothesis": hyp, **{k: g[k] for k in keep}}
    return out


def bf16_check(utts: list[dict], model, n: int = 40) -> dict:
    """bf16 autocast against fp32 on ``n`` utterances spread over the list: curve differences, model time."""
    sub = utts[:: max(1, len(utts) // n)][:n]
    diffs, t32, t16 = [], 0.0, 0.0
    for u in sub:
        f = infer.features_streamed(_audio(u))
        t0 = time.perf_counter()
        p32 = infer.predict(f, model)
        t1 = time.perf_counter()
        p16 = infer.predict(f, model, bf16=True)
        t2 = time.perf_counter()
        t32 += t1 - t0
        t16 += t2 - t1
        diffs.append(np.abs(p32 - p16)[:, :model.cfg.n_out])  # the curves (a cue head's logits are no curve)
    d = np.concatenate(diffs)
    return {"utterances": len(sub), "mean_abs_diff": round(float(d.mean()), 5), "max_abs_diff": _num(d.max()),
            "fp32_s": round(t32, 3), "bf16_s": round(t16, 3)}


# ------------------------------------------------------------------------------------------ report
def run(folder, model_path=None, split: str = "test", max_per_voice: int = 40, max_align_per_voice: int = 30,
        real: bool = True, bf16: bool = False, compare_bf16: bool = True) -> dict:
    """The whole evaluation of a model (default the shipped one) on a split of the data cache ``folder``.

    ``max_per_voice``: utterances per voice for the model path; ``max_align_per_voice``: for the rules path
    through alignment (0 skips it); ``real``: also the recordings in ``../shared/data/speech``; ``bf16``: the
    model path in bf16 autocast (animate runs fp32); ``compare_bf16``: also ``bf16_vs_fp32``.
    """
    if split not in SPLITS:
        raise PerfcapError(f"unknown split {split!r} (val, test)")
    if max_per_voice < 1:
        raise PerfcapError(f"--max-per-voice must be at least 1 (got {max_per_voice})")
    t0 = time.perf_counter()
    torch.set_num_threads(1)
    model = infer.get_model(str(model_path) if model_path else None)
    utts = select(data_mod.load_split(folder, split), max_per_voice)
    rep: dict = {"model": str(model_path or infer.DEFAULT_MODEL), "data": str(folder), "split": split,
                 "max_per_voice": max_per_voice, "closure_fraction": CLOSURE_FRACTION, "peak_floor": PEAK_FLOOR,
                 "driven_std": DRIVEN_STD, "heldout": heldout(utts, model, bf16)}
    if max_align_per_voice > 0:
        rep["rules_aligned"] = {"max_per_voice": max_align_per_voice, **rules_aligned(utts, max_align_per_voice)}
    rep["nonspeech"] = nonspeech(model)
    if compare_bf16:
        rep["bf16_vs_fp32"] = bf16_check(utts, model)
    if real:
        rep["real_recordings"] = real_recordings(model)
    rep["targets"] = targets(rep)
    rep["passes"] = all(t["ok"] for t in rep["targets"])
    rep["seconds"] = round(time.perf_counter() - t0, 1)
    return rep


def targets(rep: dict) -> list[dict]:
    """The issue's targets on the model path: ``[{"group", "metric", "min", "value", "ok"}]``. A required
    target whose group is missing from the split fails (``value`` None); an optional one is left out."""
    out = []
    for table, group, metric, minimum, required in TARGETS:
        g = rep["heldout"].get(table, {}).get(group)
        if g is None and not required:
            continue
        v = None if g is None else g[metric]
        out.append({"group": f"{table}/{group}", "metric": metric, "min": minimum, "value": v,
                    "ok": v is not None and v >= minimum})
    return out


def passes(rep: dict) -> bool:
    """True when every target of :func:`targets` holds."""
    return all(t["ok"] for t in targets(rep))


def _row(name: str, m: dict) -> str:
    f = lambda x, w=5: f"{x:.3f}".rjust(w) if x is not None else "  -  ".rjust(w)  # noqa: E731
    worst = f'{f(m["min_driven_r"])} {(m["min_driven_control"] or "-"):15s}'
    clo = f'{m["closure_shut"]:4d}/{m["closure_total"]:<4d} {f(m["closure_rate"])}'
    ref = f(m["reference_closure_rate"])
    return (f"  {name:34s} {f(m['jawOpen_r'])}  {worst} {clo}  {ref}  {f(m['cue_accuracy'])}"
            f"  {f(m['bilabial_as_A'])}")


def summary(rep: dict) -> str:
    """A compact table: per group jawOpen r, min driven r (control), closure shut/total and rate (and the
    reference's rate), cue accuracy, share of bilabial frames shown as A; then non-speech and targets."""
    head = (f"  {'group':34s} {'jaw r':>5s}  {'min driven r':>5s}{'':10s} {'closure shut/total':>16s}  "
            f"{'ref':>5s}  {'cue':>5s}  {'bil=A':>5s}")
    lines = [f"{rep['model']} on {rep['split']} (model vs rules from the reference phones, 100 Hz; "
             f"shut: aperture < {rep['closure_fraction']} x vowel peak)", head]
    for table in ("voices", "kinds", "kind_languages", "languages"):
        for k, m in rep["heldout"].get(table, {}).items():
            lines.append(_row(f"{table[:-1] if table != 'kind_languages' else 'kind/lang'} {k}", m))
    ra = rep.get("rules_aligned")
    if ra:
        lines.append(f"rules path via pocketsphinx alignment ({ra['tried']} tried, {ra['failed']} failed):")
        for k, m in ra.get("voices", {}).items():
            lines.append(_row(f"voice {k}", m) + f"  ({ra['failed_by_voice'].get(k, 0)} failed)")
    ns = rep["nonspeech"]
    lines.append("non-speech: " + "; ".join(
        f"{k} max {v['max_value']}" for k, v in ns.items() if "max_value" in v)
        + f"; buzz jaw~env r {ns['voiced_buzz_bursts']['jawOpen_vs_envelope_r']}"
        + f"; scream jaw at peak {ns['scream']['jawOpen_at_peak']} r {ns['scream']['jawOpen_vs_envelope_r']}"
        + f" ({'ok' if ns['scream']['ok'] else 'NOT ok'})")
    for t in rep["targets"]:
        lines.append(f"  target {t['group']} {t['metric']} >= {t['min']}: {t['value']} "
                     f"{'ok' if t['ok'] else 'FAIL'}")
    return "\n".join(lines)
