"""Forced alignment of a real recording with its transcript: timed phonemes for the rules.

- :func:`align_pocketsphinx` (English): pocketsphinx's en-us acoustic model and CMUdict, word then phone
  alignment (``set_align_text``, ``set_alignment``, ``get_alignment``), 10 ms frames. Words missing from the
  dictionary get a pronunciation from espeak-ng's letter-to-sound rules (IPA mapped to ARPAbet), so any
  English text aligns.
- :func:`align_dtw` (any espeak-ng language, e.g. Spanish, Portuguese): the transcript is synthesized with
  espeak-ng (its phoneme times known), and dynamic time warping of the MFCCs maps those times onto the
  recording.
- :func:`align` picks pocketsphinx for English, DTW otherwise; both reject a transcript that does not fit
  the audio (alignment failure, or a DTW path cost far above that of matching speech).
"""

from __future__ import annotations

import re

import numpy as np

from perfcap.errors import PerfcapError
from perfcap.speech import audio as audio_mod
from perfcap.speech import phonemes as ph
from perfcap.speech.features import FPS, SR, mfcc_frames

# pocketsphinx's filler phones (+UH+, +NSN+, ...) are left out: a dictionary word made of them cannot be added
_IPA_TO_ARPA = {v: k for k, v in ph.ARPABET_TO_IPA.items() if k.isalpha() and k not in (
    "AX", "AXR", "IX", "UX", "EL", "EM", "EN", "NX", "WH", "H", "Q", "DX")}
_IPA_TO_ARPA.update({"ʌ": "AH", "ə": "AH", "ɚ": "ER", "ɐ": "AH", "ɾ": "T", "a": "AA", "o": "OW", "e": "EY", "ɒ": "AA",
                     "ɜ": "ER", "ɪə": "IH R", "eə": "EH R", "ʊə": "UH R", "ɡ": "G", "ᵻ": "IH", "ɑɹ": "AA R",
                     "ɔɹ": "AO R", "ɛɹ": "EH R", "ɪɹ": "IH R", "ʊɹ": "UH R", "aɪə": "AY ER", "iə": "IY AH",
                     "ʔ": "T", "ɬ": "L", "x": "K", "ɫ": "L", "r": "R"})


def words_of(text: str) -> list[str]:
    """Lower-case words of a transcript (punctuation removed, apostrophes kept inside words: a quote mark on
    its own is not a word)."""
    return re.findall(r"[a-z0-9]+(?:'[a-z0-9]+)*", text.lower().replace("’", "'"))


def _espeak_arpabet(word: str, voice: str = "en-us") -> str:
    """A dictionary pronunciation for an unknown word from espeak-ng's phonemes (IPA -> ARPAbet)."""
    _, _, phones = ph.espeak_synth(word, voice)
    out = []
    for p in phones:
        if p.symbol == "sil":
            continue
        s = p.symbol
        if s in _IPA_TO_ARPA:
            out.append(_IPA_TO_ARPA[s])
            continue
        k = 0
        while k < len(s):
            for L in (2, 1):
                if s[k:k + L] in _IPA_TO_ARPA:
                    out.append(_IPA_TO_ARPA[s[k:k + L]])
                    k += L
                    break
            else:
                k += 1
    return " ".join(out)


ALIGN_BEAMS = dict(loglevel="FATAL", bestpath=False, beam=1e-200, pbeam=1e-200, wbeam=1e-200)


def word_decoder(words: list[str], **options):
    """A pocketsphinx decoder for aligning ``words`` (no language model, wide beams): every word is in its
    dictionary, those missing from CMUdict with espeak-ng's pronunciation. ``options`` go to the Decoder."""
    try:
        from pocketsphinx import Decoder
    except ImportError as e:
        raise PerfcapError("pocketsphinx is not installed (pip install pocketsphinx)") from e
    dec = Decoder(lm=None, **{**ALIGN_BEAMS, **options})
    for w in sorted(set(words)):
        if dec.lookup_word(w) is None:
            pron = _espeak_arpabet(w)
            if not pron:
                raise PerfcapError(f"no pronunciation for the word {w!r}")
            try:
                dec.add_word(w, pron, True)
            except RuntimeError:
                raise PerfcapError(f"no pronunciation for the word {w!r} (write numbers and symbols as words)") from None
    return dec


def align_pocketsphinx(audio: np.ndarray, text: str) -> list[ph.Phone]:
    """Phone-level forced alignment of English ``audio`` (16 kHz mono ``[samples]``) with ``text``."""
    words = words_of(text)
    if not words:
        raise PerfcapError("the transcript holds no words")
    dec = word_decoder(words)
    pcm = (np.clip(audio, -1, 1) * 32767).astype(np.int16).tobytes()
    try:
        dec.set_align_text(" ".join(words))
        dec.start_utt()
        dec.process_raw(pcm, full_utt=True)
        dec.end_utt()
    except RuntimeError as e:
        raise PerfcapError(f"forced alignment failed: the transcript does not match the audio ({e})") from None
    segs = [(s.word, s.start_frame, s.end_frame) for s in (dec.seg() or [])]
    if not any(w.split("(")[0] in words for w, _, _ in segs):  # zero(2): an alternative pronunciation
        raise PerfcapError("forced alignment failed: the transcript does not match the audio")
    try:
        dec.set_alignment()
        dec.start_utt()
        dec.process_raw(pcm, full_utt=True)
        dec.end_utt()
        al = dec.get_alignment()
    except RuntimeError:
        al = None
    phones = []
    if al is None:  # phone-level alignment failed: split each aligned word over its dictionary phones
        for w, f0, f1 in segs:
            if w.startswith("<") or w.startswith("["):
                phones.append(ph.Phone(f0 / 100.0, (f1 + 1) / 100.0, "sil"))
                continue
            pron = (dec.lookup_word(w.split("(")[0]) or "").split()
            syms = [ph.normalise(x) for x in pron] or ["ə"]
            wts = np.array([1.6 if ph.normalise(x)[0] in "aeiouɑæʌɔəɛɪʊɝ" else 1.0 for x in syms])
            edges = f0 / 100.0 + np.concatenate([[0], np.cumsum(wts) / wts.sum()]) * (f1 + 1 - f0) / 100.0
            phones += [ph.Phone(edges[i], edges[i + 1], s) for i, s in enumerate(syms)]
        al = []
    for word in al:
        for p in word:
            t0 = p.start / 100.0
            t1 = (p.start + p.duration) / 100.0
            phones.append(ph.Phone(t0, t1, ph.normalise(p.name.upper()) if p.name != "SIL" else "sil"))
    if not phones:
        raise PerfcapError("forced alignment failed: the transcript does not match the audio")
    dur = len(audio) / SR
    if phones[-1].end < dur:
        phones.append(ph.Phone(phones[-1].end, dur, "sil"))
    return ph.merge_silences(phones)


def _cmvn(c: np.ndarray) -> np.ndarray:
    return (c - c.mean(0)) / (c.std(0) + 1e-6)


def dtw(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, float]:
    """Dynamic time warping of ``x`` ``[n, d]`` onto ``y`` ``[m, d]`` (Euclidean, steps (1,1), (1,0), (0,1)).

    Each row of the accumulated cost is one vectorised min-plus scan. Returns the path ``[(i, j), ...]``
    from (0, 0) to (n-1, m-1) and its total cost.
    """
    C = np.sqrt(np.maximum(((x ** 2).sum(1)[:, None] + (y ** 2).sum(1)[None] - 2 * x @ y.T), 0))
    n, m = C.shape
    D = np.empty((n, m))
    D[0] = np.cumsum(C[0])
    for i in range(1, n):
        A = np.minimum(D[i - 1], np.concatenate([[np.inf], D[i - 1][:-1]]))  # from above / diagonal
        S = np.cumsum(C[i])
        Sp = np.concatenate([[0.0], S[:-1]])
        D[i] = S + np.minimum.accumulate(A - Sp)
    # backtrack
    i, j = n - 1, m - 1
    path = [(i, j)]
    while i > 0 or j > 0:
        if i == 0:
            j -= 1
        elif j == 0:
            i -= 1
        else:
            k = int(np.argmin([D[i - 1, j - 1], D[i - 1, j], D[i, j - 1]]))
            i, j = (i - 1, j - 1) if k == 0 else ((i - 1, j) if k == 1 else (i, j - 1))
        path.append((i, j))
    return np.array(path[::-1]), float(D[-1, -1])


def align_dtw(audio: np.ndarray, text: str, voice: str, max_cost: float = 1.25,
              max_ratio: float = 0.92) -> list[ph.Phone]:
    """Align ``text`` (any espeak-ng language) to 16 kHz ``audio`` by DTW against espeak-ng's rendering.

    Mismatch test: the path cost is compared with the cost of warping the time-reversed rendering (same
    sounds, wrong order). A matching transcript costs clearly less (ratio 0.2..0.85 measured on espeak-ng and
    MBROLA voices); a wrong one costs the same (ratio about 1.0). Rejected when the ratio exceeds
    ``max_ratio`` or the mean per-frame distance exceeds ``max_cost``.
    """
    tts, sr, tph = ph.espeak_synth(text, voice, rate=160)
    tts = audio_mod.resample(tts, sr, SR)
    a = _cmvn(mfcc_frames(audio).numpy()[:, 1:])
    b = _cmvn(mfcc_frames(tts).numpy()[:, 1:])
    ratio = len(a) / max(len(b), 1)
    if not 0.3 < ratio < 3.5:
        raise PerfcapError(f"the transcript does not match the audio (the audio is {ratio:.1f}x the spoken text's length)")
    if len(a) * len(b) > 4e7:
        raise PerfcapError("line too long for DTW alignment (over about 60 s): split it")
    wp, total = dtw(b, a)
    cost = total / len(wp) / np.sqrt(a.shape[1])
    wp_r, total_r = dtw(np.ascontiguousarray(b[::-1]), a)
    ratio = (total / len(wp)) / (total_r / len(wp_r))
    if cost > max_cost or ratio > max_ratio:
        raise PerfcapError(f"the transcript does not match the audio (alignment cost {cost:.2f}, "
                           f"{ratio:.2f} of a scrambled alignment's)")
    # map TTS frame -> recording frame (mean over the path)
    m = np.zeros(len(b))
    cnt = np.zeros(len(b))
    np.add.at(m, wp[:, 0], wp[:, 1])
    np.add.at(cnt, wp[:, 0], 1)
    m = m / np.maximum(cnt, 1)
    tf = np.arange(len(b)) / FPS

    def warp(t: float) -> float:
        return float(np.interp(t, tf, m)) / FPS

    out = [ph.Phone(warp(p.start), warp(p.end), p.symbol) for p in tph]
    out[0].start = 0.0
    out[-1].end = len(audio) / SR
    return ph.merge_silences(out)


def align(audio: np.ndarray, text: str, language: str = "en", method: str = "auto") -> list[ph.Phone]:
    """Timed phonemes of a recording with its transcript. ``language``: an espeak-ng voice/language."""
    if not text.strip():
        raise PerfcapError("empty transcript")
    if float(np.sqrt(np.mean(np.square(audio)))) < 1e-4:
        raise PerfcapError("the audio is silent: nothing to align the transcript to")
    if method == "auto":
        method = "pocketsphinx" if language.split("-")[0] == "en" else "dtw"
    if method == "pocketsphinx":
        return align_pocketsphinx(audio, text)
    if method == "dtw":
        return align_dtw(audio, text, language)
    raise PerfcapError(f"unknown alignment method {method!r} (auto, pocketsphinx, dtw)")
