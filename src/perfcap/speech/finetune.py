"""Fine-tuning the speech U-Net on a studio's own recorded lines (audio files with same-named ``.txt`` scripts).

Each line is checked (:func:`transcript_matches`: a script that belongs to another take, or to nothing, must
not become training targets), force-aligned (:func:`perfcap.speech.align.align`) and turned into rules curves
over the alignment (:func:`line_utterance`); :func:`finetune` holds out about 10 % of the lines (whole lines,
so no audio of a validation line is trained on) for ``train``'s checkpoint choice, and trains from the
shipped model (or a given one) with a fine-tuning schedule. Outputs in ``OUT``: ``model.pt`` (the best
checkpoint), ``lines.json`` (accepted and refused lines with reasons, hours of audio), ``lines.npz`` (the
prepared lines, reused by a second run or ``--resume`` when the files have not changed) and ``train``'s own
``ckpt.pt``, ``best.pt``, ``last.pt``, ``history.json``.

The mismatch test, English (pocketsphinx): forced alignment alone accepts almost any text, since optional
silences and fillers absorb the speech the words cannot explain. So three measurements are combined into
one score (:func:`match_score`, accepted at >= :data:`MATCH_THRESHOLD`):

- ``llr``: forced alignment's total score minus a free phone loop's (pocketsphinx ``allphone``, en-us phone
  trigram, language weight 1) per 10 ms frame, in pocketsphinx log units (base 1.0001). The phone loop can
  follow any sounds, so a matching script loses little to it; a wrong one loses a lot;
- ``silenced``: the share of loud frames (within :data:`LOUD_RANGE_DB` of the line's peak) that the
  alignment calls silence or filler, less the share the phone loop does: how much speech the words had to
  throw away;
- ``dtw_ratio``: the script rendered by espeak-ng and warped onto the audio (the DTW aligner's test): path
  cost over that of the time-reversed rendering; about 1 for a wrong script, under 1 for a right one.

Weights and threshold were chosen on 120 right/wrong pairs (FSDD digits, FSDD digit strings, espeak-ng
sentences) and measured on 120 others (``benchmarks/speech_finetune_mismatch.py``; figures in
``docs/speech.md``). Other languages: the DTW aligner's own test (rendering vs reversed rendering).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Callable

import numpy as np

from perfcap.errors import PerfcapError, no_such
from perfcap.speech import align as align_mod
from perfcap.speech import audio as audio_mod
from perfcap.speech import phonemes as ph
from perfcap.speech.features import HOP, SR, mfcc_frames

AUDIO_SUFFIXES = (".wav", ".flac", ".ogg", ".aiff", ".aif", ".mp3")

# the English mismatch score (see the module docstring): llr - SILENCED_WEIGHT * max(silenced, 0)
# - DTW_WEIGHT * (dtw_ratio - 1); lines scoring under MATCH_THRESHOLD are refused
MATCH_THRESHOLD = -12.0
SILENCED_WEIGHT = 20.0
DTW_WEIGHT = 20.0
LOUD_RANGE_DB = 25.0  # frames within this of the line's loudest count as speech for ``silenced``
SCORE_FLOOR = -99.0  # the score of a line that does not align at all (finite, so lines.json stays JSON)
DTW_MAX_CELLS = 4e7  # DTW term skipped (taken as 1, neutral) past about 60 s x 60 s
# other languages: align_dtw's own limits (its defaults)
DTW_MAX_RATIO = 0.92
DTW_MAX_COST = 1.25
MAX_LINE_S = 120.0  # longer lines are refused (split them): alignment and the score degrade past that
VAL_SHARE = 0.1
CACHE_SAVE_S = 300.0  # prepared lines are saved this often (seconds) while preparing
_FILLERS = ("<", "[", "+")  # pocketsphinx filler words: <sil>, <s>, [NOISE], +SPN+ ...


# ------------------------------------------------------------------------------------------ lines
def find_lines(folder: str | os.PathLike) -> list[tuple[Path, Path | None]]:
    """Audio files under ``folder`` (recursively, sorted) with their same-named ``.txt`` transcript:
    ``[(audio_path, text_path or None)]`` (None: no transcript beside the audio)."""
    d = Path(folder)
    if not d.is_dir():
        raise no_such(d, "folder", hint="the lines: audio files with same-named .txt transcripts")
    out = []
    for p in sorted(d.rglob("*")):
        if p.is_file() and p.suffix.lower() in AUDIO_SUFFIXES and not p.name.startswith("."):
            t = p.with_suffix(".txt")
            out.append((p, t if t.is_file() else None))
    if not out:
        raise PerfcapError(f"no audio files ({', '.join(AUDIO_SUFFIXES)}) in {d}")
    return out


def read_transcript(path: Path) -> str:
    """The transcript's text (UTF-8, whitespace collapsed); a clear error when it holds no words."""
    try:
        text = " ".join(path.read_text(encoding="utf-8", errors="replace").split())
    except OSError as e:
        raise PerfcapError(f"{path}: transcript not readable ({e.strerror})") from None
    if not any(c.isalnum() for c in text):
        raise PerfcapError(f"empty transcript {path.name}")
    return text


# ------------------------------------------------------------------------------------------ the match test
def _pcm(audio: np.ndarray) -> bytes:
    return (np.clip(audio, -1, 1) * 32767).astype(np.int16).tobytes()


def _decode(dec, pcm: bytes) -> tuple[float | None, list[tuple[str, int, int]]]:
    """Run one pocketsphinx search over ``pcm``: (total score in log units or None when it failed,
    segments ``[(word, first frame, last frame)]``)."""
    try:
        dec.start_utt()
        dec.process_raw(pcm, full_utt=True)
        dec.end_utt()
    except RuntimeError:
        return None, []
    h = dec.hyp()
    segs = [(s.word, s.start_frame, s.end_frame) for s in (dec.seg() or [])]
    # the binding hands the score back exponentiated: log() recovers it (lines are capped at MAX_LINE_S,
    # far from where exp() would underflow)
    if h is None or not segs or h.score <= 0:
        return None, segs
    return float(dec.get_logmath().log(h.score)), segs


def _silenced(segs: list[tuple[str, int, int]], loud: np.ndarray) -> float:
    """Share of the ``loud`` frames ``[frames]`` that ``segs`` label as silence or filler."""
    m = np.zeros(len(loud), bool)
    for w, f0, f1 in segs:
        if w.startswith(_FILLERS) or w == "SIL":
            m[f0:f1 + 1] = True
    return float((m & loud).sum() / max(int(loud.sum()), 1))


def _espeak_voice(language: str) -> str:
    return "en-us" if language == "en" else language


def dtw_ratio(audio: np.ndarray, text: str, voice: str) -> tuple[float, float]:
    """``(ratio, cost)`` of warping espeak-ng's rendering of ``text`` onto 16 kHz ``audio`` ``[samples]``:
    the path's mean cost over that of the time-reversed rendering's (about 1: no better than scrambled
    sounds), and the mean per-frame distance (as :func:`perfcap.speech.align.align_dtw`). ``(inf, inf)``
    when the lengths differ by more than 3.5x; ``(1, 0)`` (neutral) when the line is too long for DTW."""
    tts, sr, _ = ph.espeak_synth(text, voice, rate=160)
    tts = audio_mod.resample(tts, sr, SR)
    a = align_mod._cmvn(mfcc_frames(audio).numpy()[:, 1:])
    b = align_mod._cmvn(mfcc_frames(tts).numpy()[:, 1:])
    if not 0.3 < len(a) / max(len(b), 1) < 3.5:
        return float("inf"), float("inf")
    if len(a) * len(b) > DTW_MAX_CELLS:
        return 1.0, 0.0
    wp, total = align_mod.dtw(b, a)
    wr, total_r = align_mod.dtw(np.ascontiguousarray(b[::-1]), a)
    return float((total / len(wp)) / (total_r / len(wr))), float(total / len(wp) / np.sqrt(a.shape[1]))


def match_parts(audio: np.ndarray, text: str) -> dict:
    """The English score's parts for 16 kHz ``audio`` ``[samples]`` and ``text``: ``llr`` (per frame, None
    when the forced alignment fails), ``silenced`` (share of loud frames), ``dtw_ratio``."""
    import pocketsphinx
    from pocketsphinx import Decoder

    from perfcap.speech.infer import frame_db

    words = align_mod.words_of(text)
    if not words:
        raise PerfcapError("the transcript holds no words")
    dec = align_mod.word_decoder(words)
    pcm = _pcm(audio)
    dec.set_align_text(" ".join(words))
    s_align, segs_align = _decode(dec, pcm)
    if s_align is None:  # the words cannot be aligned at all
        return {"llr": None, "silenced": 1.0, "dtw_ratio": float("nan")}
    ratio, _ = dtw_ratio(audio, text, "en-us")
    phone_lm = os.path.join(os.path.dirname(pocketsphinx.__file__), "model", "en-us", "en-us-phone.lm.bin")
    s_loop, segs_loop = _decode(Decoder(lm=None, allphone=phone_lm, lw=1.0, **align_mod.ALIGN_BEAMS), pcm)
    if s_loop is None:
        raise PerfcapError("the phone recogniser failed on this audio")
    n = max(1, len(audio) // HOP)
    db = frame_db(audio, n + 1)
    loud = db > db.max() - LOUD_RANGE_DB
    return {"llr": (s_align - s_loop) / n,
            "silenced": _silenced(segs_align, loud) - _silenced(segs_loop, loud), "dtw_ratio": ratio}


def match_score(parts: dict) -> float:
    """The English mismatch score from :func:`match_parts` (higher: a better match), floored at
    :data:`SCORE_FLOOR`."""
    if parts["llr"] is None or not np.isfinite(parts["dtw_ratio"]):
        return SCORE_FLOOR
    s = parts["llr"] - SILENCED_WEIGHT * max(parts["silenced"], 0.0) - DTW_WEIGHT * (parts["dtw_ratio"] - 1.0)
    return float(max(s, SCORE_FLOOR))


def transcript_matches(audio: np.ndarray, text: str, language: str = "en") -> tuple[bool, float]:
    """Whether ``text`` is what 16 kHz ``audio`` ``[samples]`` says: ``(ok, score)``.

    English: :func:`match_score`, ok at >= :data:`MATCH_THRESHOLD`. Other languages: the DTW aligner's test,
    score = 1 - the DTW ratio (ok when the ratio is <= :data:`DTW_MAX_RATIO` and the per-frame cost
    <= :data:`DTW_MAX_COST`). Raises :class:`PerfcapError` for a transcript without words or with a word
    that has no pronunciation.
    """
    if language.split("-")[0] == "en":
        s = match_score(match_parts(audio, text))
        return s >= MATCH_THRESHOLD, round(s, 3)
    ratio, cost = dtw_ratio(audio, text, _espeak_voice(language))
    if not np.isfinite(ratio):
        return False, SCORE_FLOOR
    return bool(ratio <= DTW_MAX_RATIO and cost <= DTW_MAX_COST), round(1.0 - ratio, 4)


def line_utterance(audio_path: Path, text_path: Path, language: str = "en") -> dict:
    """One checked, aligned line as a training utterance: ``{"audio": int16 [samples] 16 kHz, "curves":
    float16 [frames, 23] 100 Hz (frames = samples // 160 + 1), "meta": {...}}`` (as
    :func:`perfcap.speech.data.load_split`). Raises :class:`PerfcapError` with the reason to refuse it."""
    from perfcap.speech.data import target_curves

    x = audio_mod.load(audio_path)
    text = read_transcript(text_path)
    seconds = len(x) / SR
    if seconds > MAX_LINE_S:
        raise PerfcapError(f"line too long ({seconds:.0f} s, at most {MAX_LINE_S:.0f} s): split it")
    if float(np.sqrt(np.mean(np.square(x)))) < 1e-4:
        raise PerfcapError("the audio is silent")
    ok, score = transcript_matches(x, text, language)
    if not ok:
        if score <= SCORE_FLOOR:
            raise PerfcapError("the transcript does not match the audio (its words do not align to it at all)")
        limit = MATCH_THRESHOLD if language.split("-")[0] == "en" else 1 - DTW_MAX_RATIO
        raise PerfcapError(f"the transcript does not match the audio (match score {score:.2f}, "
                           f"accepted from {limit:.2f})")
    phones = align_mod.align(x, text, language)
    curves = target_curves(phones, len(x))
    return {"audio": np.clip(np.round(x * 32767), -32768, 32767).astype(np.int16),
            "curves": curves.astype(np.float16),
            "meta": {"language": language, "engine": "lines", "voice": "", "text": text,
                     "phones": [p.to_dict() for p in phones], "real": True, "file": str(audio_path),
                     "match_score": score, "duration": round(seconds, 3)}}


# ------------------------------------------------------------------------------------------ preparing
def _line_key(audio_path: Path, text_path: Path, language: str) -> str:
    """What a prepared line depends on: the files' sizes and times, the text, the language, the test."""
    st, tt = audio_path.stat(), text_path.stat()
    h = hashlib.sha1(text_path.read_bytes()).hexdigest()[:16]
    return f"{st.st_size}:{st.st_mtime_ns}:{tt.st_mtime_ns}:{h}:{language}:{MATCH_THRESHOLD}"


def _load_cache(path: Path) -> dict[str, dict]:
    """Prepared lines of an earlier run: ``{file: {"key", "utt" or "reason"}}`` (empty when none)."""
    if not path.is_file():
        return {}
    try:
        with np.load(path) as z:
            meta = json.loads(str(z["meta"]))
            ao, co, audio, curves = z["audio_off"], z["curve_off"], z["audio"], z["curves"]
    except Exception:  # an unreadable cache is only lost time: prepare again
        return {}
    out = {}
    for m in meta:
        e = {"key": m["key"]}
        if "reason" in m:
            e["reason"] = m["reason"]
        else:
            i = m["index"]
            e["utt"] = {"audio": audio[ao[i]:ao[i + 1]], "curves": curves[co[i]:co[i + 1]], "meta": m["meta"]}
        out[m["file"]] = e
    return out


def _save_cache(path: Path, entries: dict[str, dict]) -> None:
    from perfcap.speech.data import write_packed

    utts, meta = [], []
    for f, e in entries.items():
        if "utt" in e:
            meta.append({"file": f, "key": e["key"], "index": len(utts), "meta": e["utt"]["meta"]})
            utts.append(e["utt"])
        else:
            meta.append({"file": f, "key": e["key"], "reason": e["reason"]})
    write_packed(path, [u["audio"] for u in utts], [u["curves"] for u in utts], meta)


def warn_stderr(file: str, reason: str) -> None:
    """``perfcap: warning: FILE: reason`` on stderr, on its own line above a running progress bar."""
    from tqdm import tqdm

    tqdm.write(f"perfcap: warning: {file}: {reason}", file=sys.stderr)


def _reason(e: PerfcapError, audio_path: Path) -> str:
    """The error's message without a leading ``FILE: `` (the warning names the file already)."""
    msg = str(e)
    for prefix in (f"{audio_path}: ", f"{audio_path.name}: "):
        if msg.startswith(prefix):
            return msg[len(prefix):]
    return msg


def prepare_lines(folder: str | os.PathLike, language: str = "en", cache: Path | None = None,
                  warn: Callable[[str, str], None] = warn_stderr,
                  progress: bool = True) -> tuple[list[dict], list[dict]]:
    """Check, align and label every line of ``folder``: ``(accepted utterances, refused [{"file",
    "reason"}])``; each refusal is also passed to ``warn(file, reason)``. ``cache``: an ``.npz`` of
    prepared lines, read and rewritten (unchanged files are not aligned again)."""
    from tqdm import tqdm

    found = find_lines(folder)
    old = _load_cache(cache) if cache else {}
    entries: dict[str, dict] = {}
    accepted, refused = [], []
    last_save = time.monotonic()
    for audio_path, text_path in tqdm(found, desc="speech lines", unit="line", disable=not progress):
        f = str(audio_path)
        if text_path is None:
            reason = f"no transcript (expected {audio_path.with_suffix('.txt').name} beside it)"
            refused.append({"file": f, "reason": reason})
            warn(f, reason)
            continue
        key = _line_key(audio_path, text_path, language)
        e = old.get(f)
        if e is None or e["key"] != key:
            try:
                e = {"key": key, "utt": line_utterance(audio_path, text_path, language)}
            except PerfcapError as err:
                e = {"key": key, "reason": _reason(err, audio_path)}
            except (RuntimeError, ValueError, OSError) as err:  # a decoder's failure: lose the line, not the run
                e = {"key": key, "reason": f"could not be prepared ({type(err).__name__}: {str(err)[:120]})"}
        entries[f] = e
        if cache and time.monotonic() - last_save > CACHE_SAVE_S:  # hours of lines: keep the work done
            _save_cache(cache, entries)
            last_save = time.monotonic()
        if "utt" in e:
            accepted.append(e["utt"])
        else:
            refused.append({"file": f, "reason": e["reason"]})
            warn(f, e["reason"])
    if cache:
        _save_cache(cache, entries)
    return accepted, refused


def _draw(name: str, seed: int) -> float:
    """A line's fixed draw in 0..1 from its file name and ``seed``."""
    return int(hashlib.sha1(f"{seed}:{name}".encode()).hexdigest()[:12], 16) / 16 ** 12


def split_lines(utts: list[dict], seed: int = 0, share: float = VAL_SHARE) -> tuple[list[dict], list[dict]]:
    """Whole lines into ``(train, val)``: the lines whose draw (:func:`_draw` of the file name) is under
    ``share`` are held out, at least one (the lowest draw). Each line's side depends on its own name only,
    so lines added for a later run (or ``--resume``) do not move a validation line into training. A single
    line serves as both (nothing else to validate on)."""
    if len(utts) == 1:
        return utts, utts
    draws = [_draw(Path(u["meta"]["file"]).name, seed) for u in utts]
    val = {i for i, d in enumerate(draws) if d < share} or {int(np.argmin(draws))}
    return [u for i, u in enumerate(utts) if i not in val], [u for i, u in enumerate(utts) if i in val]


# ------------------------------------------------------------------------------------------ fine-tuning
def load_base(path: str | os.PathLike | None = None):
    """A fresh (not the cached inference) copy of the base model, its normalisation buffers and config."""
    from perfcap.speech.infer import DEFAULT_MODEL, load_model

    p = Path(path) if path else DEFAULT_MODEL
    return load_model(p), p


def finetune_config(out: str | os.PathLike, model, steps: int = 600, lr: float = 3e-4, batch: int = 16,
                    threads: int = 1, seed: int = 0, data: str = ""):
    """:class:`perfcap.speech.train.TrainConfig` for fine-tuning: a tenth of training's learning rate, a
    short warm-up, the base model's widths and normalisation (recorded in the checkpoints), augmentation on."""
    from perfcap.speech.train import TrainConfig

    every = max(1, min(100, steps))
    return TrainConfig(data=data, out=str(out), steps=steps, batch=batch, crop_s=4.0, lr=lr,
                       warmup=min(30, max(1, steps // 10)), ckpt_every=every, eval_every=every, seed=seed,
                       threads=threads, widths=tuple(model.cfg.widths), norm=model.cfg.norm, aug=True)


def _hours(utts: list[dict]) -> float:
    return round(sum(len(u["audio"]) for u in utts) / SR / 3600, 4)


def finetune(lines: str | os.PathLike, out: str | os.PathLike, base_model: str | os.PathLike | None = None,
             steps: int = 600, lr: float = 3e-4, language: str = "en", resume: bool = False, threads: int = 1,
             batch: int = 16, seed: int = 0, progress: bool = True,
             warn: Callable[[str, str], None] = warn_stderr) -> dict:
    """Fine-tune the speech model on the lines in ``lines``; writes ``out/model.pt`` and ``out/lines.json``
    (see the module docstring) and returns the ``lines.json`` summary."""
    import torch

    from perfcap.anim.io import atomic_path, write_text_atomic
    from perfcap.speech.train import train

    out = Path(out)
    if resume and not (out / "ckpt.pt").is_file():
        raise no_such(out / "ckpt.pt", hint="nothing to resume")
    if steps < 1:
        raise PerfcapError(f"--steps must be at least 1 (got {steps})")
    model, base_path = load_base(base_model)
    out.mkdir(parents=True, exist_ok=True)
    accepted, refused = prepare_lines(lines, language, out / "lines.npz", warn, progress)
    if not accepted:
        raise PerfcapError(f"no usable line in {lines} ({len(refused)} refused: see the warnings above)")
    if len(accepted) == 1:
        warn(accepted[0]["meta"]["file"], "the only usable line: it serves as the validation line too")
    train_utts, val_utts = split_lines(accepted, seed)
    val_files = {u["meta"]["file"] for u in val_utts}
    summary = {
        "lines": str(lines), "language": language, "base_model": str(base_path),
        "match_threshold": MATCH_THRESHOLD if language.split("-")[0] == "en" else 1 - DTW_MAX_RATIO,
        "hours": {"accepted": _hours(accepted), "train": _hours(train_utts), "val": _hours(val_utts),
                  "refused_lines": len(refused)},
        "accepted": [{"file": u["meta"]["file"], "seconds": u["meta"]["duration"],
                      "match_score": u["meta"]["match_score"], "words": len(u["meta"]["text"].split()),
                      "split": "val" if u["meta"]["file"] in val_files else "train"} for u in accepted],
        "refused": refused,
    }
    write_text_atomic(out / "lines.json", json.dumps(summary, indent=1, ensure_ascii=False) + "\n")
    cfg = finetune_config(out, model, steps, lr, batch, threads, seed, data=str(lines))
    best = train(cfg, resume=resume, progress=progress, train_utts=train_utts, val_utts=val_utts, init=model)
    src = best if best.is_file() else out / "last.pt"  # no score ever beat -1 (NaN metrics): the last one
    with atomic_path(out / "model.pt") as tmp:  # a temporary name beside it, renamed when complete
        shutil.copyfile(src, tmp)
    ck = torch.load(out / "ckpt.pt", weights_only=True)
    summary.update(model=str(out / "model.pt"), model_from=src.name, step=int(ck["step"]),
                   train_config={k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()})
    write_text_atomic(out / "lines.json", json.dumps(summary, indent=1, ensure_ascii=False) + "\n")
    return summary
