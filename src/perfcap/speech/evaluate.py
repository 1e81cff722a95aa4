"""Evaluation: the model against the rules-based curves from the true phoneme timings, on held-out voices.

Metrics per voice and per language: per-control mean absolute error and Pearson r (frames of all the
voice's utterances concatenated, 100 Hz), mean MAE over controls, and mouth-cue frame accuracy (the
Rhubarb shape of each frame, :func:`perfcap.speech.rules.mouth_shapes`, on both). Targets (issue 4):
jawOpen r >= 0.8 and mean MAE <= 0.1 on held-out English voices, jawOpen r >= 0.7 on Spanish and Portuguese.

Also: digital silence and low noise (the mouth must rest and stay still), a non-speech vocal-like sound
(a voiced buzz with an on/off loudness envelope: jawOpen should follow the envelope), the real recordings
in ``../shared/data/speech`` (no transcripts: jawOpen vs loudness, how much the mouth moves), and bf16
autocast against fp32.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from perfcap.speech import audio as audio_mod
from perfcap.speech import data as data_mod
from perfcap.speech import infer
from perfcap.speech.controls import CONTROLS, INDEX, lip_aperture
from perfcap.speech.features import SR
from perfcap.speech.rules import mouth_shapes
from perfcap.speech.train import pearson

TARGETS = {"en": {"jawOpen_r": 0.8, "mae": 0.1}, "es": {"jawOpen_r": 0.7}, "pt": {"jawOpen_r": 0.7}}


def metrics(pred: np.ndarray, target: np.ndarray) -> dict:
    """Metrics of curves ``[frames, N_CONTROLS]`` against the rule curves ``[frames, N_CONTROLS]``."""
    mae = np.abs(pred - target).mean(0)
    r = [pearson(pred[:, i], target[:, i]) for i in range(pred.shape[1])]
    cue = float((mouth_shapes(pred) == mouth_shapes(target)).mean())
    return {
        "jawOpen_r": round(r[INDEX["jawOpen"]], 4), "mae": round(float(mae.mean()), 4),
        "jawOpen_mae": round(float(mae[INDEX["jawOpen"]]), 4), "cue_accuracy": round(cue, 4),
        "frames": int(len(pred)),
        "per_control": {n: {"mae": round(float(mae[i]), 4), "r": round(float(r[i]), 4)} for i, n in enumerate(CONTROLS)},
    }


def _run_model(model, a: np.ndarray, bf16: bool = False) -> np.ndarray:
    feats = infer.features_streamed(a)
    c = infer.predict(feats, model, bf16=bf16)
    return infer.gate(c, a)


def heldout(folder, model, max_per_voice: int = 40, bf16: bool = False) -> dict:
    utts = data_mod.load_split(folder, "val")
    by_voice: dict[str, list] = {}
    for u in utts:
        key = f'{u["meta"]["language"]}/{u["meta"]["engine"]}:{u["meta"]["voice"]}'
        if len(by_voice.setdefault(key, [])) < max_per_voice:
            by_voice[key].append(u)
    out: dict = {"voices": {}, "languages": {}}
    per_lang: dict[str, list] = {}
    for key, us in sorted(by_voice.items()):
        P, T = [], []
        for u in us:
            a = u["audio"].astype(np.float32) / 32768.0
            p = _run_model(model, a, bf16)
            t = u["curves"].astype(np.float32)
            n = min(len(p), len(t))
            P.append(p[:n])
            T.append(t[:n])
        P, T = np.concatenate(P), np.concatenate(T)
        out["voices"][key] = {"utterances": len(us), **metrics(P, T)}
        per_lang.setdefault(key.split("/")[0], []).append((P, T))
    for lang, pairs in per_lang.items():
        out["languages"][lang] = metrics(np.concatenate([p for p, _ in pairs]), np.concatenate([t for _, t in pairs]))
    return out


def buzz(seconds: float = 3.0, f0: float = 120.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A non-speech vocal-like sound: a glottal-pulse buzz through two formants, with three loud bursts.

    Returns ``(audio [samples] 16 kHz, envelope [samples] 0..1)``.
    """
    from scipy.signal import lfilter

    n = int(seconds * SR)
    t = np.arange(n) / SR
    src = np.zeros(n)
    src[(np.arange(0, n, SR / f0)).astype(int)] = 1.0
    x = src
    for fc, bw in ((700, 130), (1200, 150)):  # an open "ah"-like resonance
        r = np.exp(-np.pi * bw / SR)
        x = lfilter([1 - r], [1, -2 * r * np.cos(2 * np.pi * fc / SR), r * r], x)
    env = np.zeros(n)
    for c in (0.6, 1.5, 2.4):
        env += np.exp(-0.5 * ((t - c) / 0.12) ** 2)
    env = np.clip(env, 0, 1)
    x = x / (np.abs(x).max() + 1e-9) * env * 0.5
    rng = np.random.default_rng(seed)
    return (x + rng.standard_normal(n) * 1e-4).astype(np.float32), env


def nonspeech(model) -> dict:
    out = {}
    for name, a in (("digital_silence_3s", np.zeros(3 * SR, np.float32)),
                    ("noise_-70dBFS_3s", (np.random.default_rng(0).standard_normal(3 * SR) * 10 ** (-70 / 20)).astype(np.float32)),
                    ("noise_-45dBFS_3s", (np.random.default_rng(0).standard_normal(3 * SR) * 10 ** (-45 / 20)).astype(np.float32))):
        c = _run_model(model, a)
        out[name] = {"max_value": round(float(c.max()), 4), "max_frame_to_frame": round(float(np.abs(np.diff(c, axis=0)).max()), 4),
                     "max_lip_aperture": round(float(lip_aperture(c).max()), 4)}
    a, env = buzz()
    c = _run_model(model, a)
    e = env[::160][: len(c)]
    out["voiced_buzz_bursts"] = {"jawOpen_vs_envelope_r": round(pearson(c[: len(e), INDEX["jawOpen"]], e), 4),
                                 "jawOpen_max": round(float(c[:, INDEX["jawOpen"]].max()), 4)}
    return out


def asr_hypothesis(a: np.ndarray) -> str:
    """pocketsphinx's English recognition of 16 kHz audio (default LM): a pseudo-transcript."""
    from pocketsphinx import Decoder

    d = Decoder(loglevel="FATAL")
    d.start_utt()
    d.process_raw((np.clip(a, -1, 1) * 32767).astype(np.int16).tobytes(), full_utt=True)
    d.end_utt()
    return d.hyp().hypstr if d.hyp() else ""


def real_recordings(model, english_reference: bool = True) -> dict:
    """Model behaviour on the real recordings. For the English ones a pseudo-reference: pocketsphinx's
    recognised words, forced-aligned, through the rules (not ground truth: recognition errors included)."""
    from perfcap.config import shared_path
    from perfcap.errors import PerfcapError
    from perfcap.speech import align
    from perfcap.speech.rules import curves_from_phones

    folder = shared_path("data", "speech")
    out = {}
    for f in sorted(folder.iterdir()):
        if f.suffix.lower() not in (".wav", ".ogg", ".flac", ".aiff"):
            continue
        a = audio_mod.load(f)
        c = _run_model(model, a)
        db = infer.frame_db(a, len(c))
        jaw = c[:, INDEX["jawOpen"]]
        speech = db > db.max() - 35
        out[f.name] = {
            "seconds": round(len(a) / SR, 2), "jawOpen_mean": round(float(jaw.mean()), 4),
            "jawOpen_p95": round(float(np.percentile(jaw, 95)), 4),
            "jawOpen_vs_loudness_r": round(pearson(jaw, np.clip(db, db.max() - 60, None)), 4),
            "open_fraction_in_loud_frames": round(float((lip_aperture(c)[speech] > 0.1).mean()), 4),
            "closures_per_second": round(float(((lip_aperture(c)[1:] < 0.03) & (lip_aperture(c)[:-1] >= 0.03)).sum() / (len(a) / SR)), 3),
        }
        if english_reference and not f.name.startswith("french"):
            hyp = asr_hypothesis(a)
            try:
                phones = align.align_pocketsphinx(a, hyp)
            except PerfcapError as e:
                out[f.name]["asr_reference"] = {"hypothesis": hyp, "error": str(e)}
                continue
            ref = curves_from_phones(phones, 100.0, len(c) / 100.0)
            m = metrics(c, ref)
            m.pop("per_control")
            out[f.name]["asr_reference"] = {"hypothesis": hyp, **m}
    return out


def bf16_check(folder, model, n: int = 40) -> dict:
    utts = data_mod.load_split(folder, "val")[:: max(1, 280 // n)][:n]
    diffs, t32, t16 = [], 0.0, 0.0
    for u in utts:
        a = u["audio"].astype(np.float32) / 32768.0
        f = infer.features_streamed(a)
        t0 = time.perf_counter()
        p32 = infer.predict(f, model)
        t1 = time.perf_counter()
        p16 = infer.predict(f, model, bf16=True)
        t2 = time.perf_counter()
        t32 += t1 - t0
        t16 += t2 - t1
        diffs.append(np.abs(p32 - p16))
    d = np.concatenate(diffs)
    return {"mean_abs_diff": round(float(d.mean()), 5), "max_abs_diff": round(float(d.max()), 4),
            "fp32_s": round(t32, 3), "bf16_s": round(t16, 3)}


def run(folder, model_path=None, max_per_voice: int = 40, real: bool = True, bf16: bool = False) -> dict:
    torch.set_num_threads(1)
    model = infer.get_model(model_path)
    rep = {"model": str(model_path or infer.DEFAULT_MODEL), "heldout": heldout(folder, model, max_per_voice, bf16),
           "nonspeech": nonspeech(model), "bf16_vs_fp32": bf16_check(folder, model)}
    if real:
        rep["real_recordings"] = real_recordings(model)
    return rep


def passes(rep: dict) -> bool:
    langs = rep["heldout"]["languages"]
    for lang, t in TARGETS.items():
        if lang not in langs:
            return False
        for k, v in t.items():
            if (langs[lang][k] < v) if k.endswith("_r") else (langs[lang][k] > v):
                return False
    return True


def summary(rep: dict) -> str:
    lines = ["held-out voices (model vs rules from true timings, 100 Hz):"]
    for k, m in rep["heldout"]["voices"].items():
        lines.append(f"  {k:28s} jawOpen r {m['jawOpen_r']:.3f}  mean MAE {m['mae']:.4f}  cue acc {m['cue_accuracy']:.3f}")
    for k, m in rep["heldout"]["languages"].items():
        lines.append(f"  language {k:19s} jawOpen r {m['jawOpen_r']:.3f}  mean MAE {m['mae']:.4f}  cue acc {m['cue_accuracy']:.3f}")
    lines.append("non-speech: " + str(rep["nonspeech"]))
    lines.append("bf16 vs fp32: " + str(rep["bf16_vs_fp32"]))
    for k, v in rep.get("real_recordings", {}).items():
        lines.append(f"  real {k}: {v}")
    return "\n".join(lines)
