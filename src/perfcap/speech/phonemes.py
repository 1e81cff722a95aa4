"""Timed phonemes: ``list[Phone]`` with start/end in seconds and a normalised symbol.

Sources:

- :func:`espeak_synth`: espeak-ng through ``libespeak-ng`` (ctypes), phoneme events in IPA with their
  audio position, plus the synthesized audio. Many languages and voice variants.
- :func:`mbrola_synth`: espeak-ng writes an MBROLA ``.pho`` (exact durations), ``mbrola`` renders it.
- :func:`flite_synth`: ``flite -psdur`` phone end times (English).
- :func:`festival_synth`: festival's ``utt.save.segs`` segment end times (English, the kal diphone voice).
- :func:`perfcap.speech.align.align` (pocketsphinx): forced alignment of a real recording.

Symbols are normalised to a small IPA-based alphabet by :func:`normalise` (stress, length and tone marks
stripped); ARPAbet (flite, festival, CMUdict) and espeak/MBROLA SAMPA-like names go through tables to IPA.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import re
import shutil
import subprocess
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from perfcap.errors import PerfcapError


@dataclass
class Phone:
    """One timed phoneme. ``start``/``end`` in seconds; ``symbol`` normalised IPA (``"sil"`` for pauses)."""

    start: float
    end: float
    symbol: str

    def to_dict(self) -> dict:
        return {"start": round(self.start, 4), "end": round(self.end, 4), "symbol": self.symbol}


# --------------------------------------------------------------------------------------------- symbols
ARPABET_TO_IPA = {
    "AA": "ɑ", "AE": "æ", "AH": "ʌ", "AO": "ɔ", "AW": "aʊ", "AX": "ə", "AXR": "ɚ", "AY": "aɪ", "EH": "ɛ",
    "ER": "ɝ", "EY": "eɪ", "IH": "ɪ", "IX": "ɨ", "IY": "i", "OW": "oʊ", "OY": "ɔɪ", "UH": "ʊ", "UW": "u",
    "UX": "ʉ", "B": "b", "CH": "tʃ", "D": "d", "DH": "ð", "DX": "ɾ", "EL": "l", "EM": "m", "EN": "n",
    "F": "f", "G": "ɡ", "HH": "h", "H": "h", "JH": "dʒ", "K": "k", "L": "l", "M": "m", "N": "n", "NG": "ŋ",
    "NX": "ŋ", "P": "p", "Q": "ʔ", "R": "ɹ", "S": "s", "SH": "ʃ", "T": "t", "TH": "θ", "V": "v", "W": "w",
    "WH": "w", "Y": "j", "Z": "z", "ZH": "ʒ", "SIL": "sil", "PAU": "sil", "SP": "sil", "SIL_": "sil",
    "+NSN+": "sil", "+SPN+": "sil", "+BREATH+": "sil", "+COUGH+": "sil", "+SMACK+": "sil", "+UM+": "ʌm",
    "+UH+": "ʌ", "NOISE": "sil",
}

# espeak-ng / MBROLA phoneme names (SAMPA-like) to IPA, for .pho files
SAMPA_TO_IPA = {
    "_": "sil", "#": "sil", "A": "ɑ", "{": "æ", "V": "ʌ", "O": "ɔ", "@": "ə", "@`": "ɚ", "3": "ɜ", "3`": "ɝ",
    "r=": "ɝ", "E": "ɛ", "I": "ɪ", "U": "ʊ", "Q": "ɒ", "i": "i", "u": "u", "e": "e", "o": "o", "a": "a",
    "aI": "aɪ", "aU": "aʊ", "OI": "ɔɪ", "eI": "eɪ", "oU": "oʊ", "@U": "oʊ", "EI": "eɪ", "I@": "ɪə",
    "e@": "eə", "U@": "ʊə", "D": "ð", "T": "θ", "S": "ʃ", "Z": "ʒ", "N": "ŋ", "tS": "tʃ", "dZ": "dʒ",
    "r": "ɾ", "rr": "r", "R": "ʁ", "R2": "ʁ", "r\\": "ɹ", "4": "ɾ", "x": "x", "J": "ɲ", "L": "ʎ", "jj": "ʝ",
    "B": "β", "G": "ɣ", "h": "h", "w": "w", "j": "j", "l": "l", "l~": "ɫ", "5": "ɫ", "6": "ɐ", "6~": "ɐ̃",
    "e~": "ẽ", "i~": "ĩ", "o~": "õ", "u~": "ũ", "a~": "ã", "E~": "ɛ̃", "O~": "ɔ̃", "y": "y", "2": "ø",
    "9": "œ", "@~": "ɐ̃", "w~": "w", "j~": "j", "?": "ʔ", "X": "x", "s": "s", "z": "z", "f": "f", "v": "v",
    "p": "p", "b": "b", "t": "t", "d": "d", "k": "k", "g": "ɡ", "m": "m", "n": "n", "dz": "dz", "ts": "ts",
    "i@": "ɪə", "l/": "l", "@L": "əl", "n-": "n", "m-": "m", "aa": "ɑ", "a#": "ɐ", "0": "ɒ",
}

_STRIP = re.compile("[ˈˌːˑ\u0303\u0329\u032f\u0361\u02de\u02b2\u02b0\u02b7\u0325\u030a\u0306\u031e\u031d\u0320\u0348'`,:/;!-]")


def normalise(symbol: str) -> str:
    """A phoneme symbol from any source to the normalised IPA used by the viseme tables.

    Removes stress, length, nasalisation and other diacritics; maps ARPAbet (any case, stress digits) to IPA;
    empty or pause symbols become ``"sil"``.
    """
    s = symbol.strip()
    if not s or s in ("_", "#", "sil", "SIL", "pau", "sp", "||", "|", "%"):
        return "sil"
    up = re.sub(r"[0-2]$", "", s.upper())
    if s.isascii() and up in ARPABET_TO_IPA and (s.isupper() or s.lower() in ("pau", "sil", "h#")):
        return ARPABET_TO_IPA[up]
    s = _STRIP.sub("", s)
    s = s.replace("ɚ", "ɚ").replace("g", "ɡ")
    return s or "sil"


def pho_symbol_to_ipa(name: str, language: str = "") -> str:
    """An espeak-ng/MBROLA ``.pho`` phoneme name (SAMPA-like) to normalised IPA.

    ``language``: ``"en"`` reads ``r`` as the English approximant ``ɹ``; the Brazilian voices' doubled and
    numbered names (``ee``, ``oo``, ``s2``) fold to their base phoneme.
    """
    n = re.sub(r"[*^]|_h$", "", name.rstrip("/"))
    if language.startswith("en") and n in ("r", "r\\"):
        return "ɹ"
    if n not in SAMPA_TO_IPA:
        n = re.sub(r"\d$", "", n)
        if len(n) == 2 and n[0] == n[1] and n[0] in "aeiou":
            n = n[0]
    if n in SAMPA_TO_IPA:
        return SAMPA_TO_IPA[n]
    n2 = n.rstrip(":;")
    if n2 in SAMPA_TO_IPA:
        return SAMPA_TO_IPA[n2]
    return normalise(n2)


def merge_silences(phones: list[Phone]) -> list[Phone]:
    """Join adjacent silences, drop zero-length phones, and fill gaps with silence."""
    out: list[Phone] = []
    for p in phones:
        if p.end <= p.start + 1e-6:
            continue
        if out and p.start > out[-1].end + 1e-3:
            out.append(Phone(out[-1].end, p.start, "sil"))
        if out and p.symbol == "sil" and out[-1].symbol == "sil":
            out[-1].end = p.end
        else:
            out.append(Phone(p.start, p.end, p.symbol))
    return out


# --------------------------------------------------------------------------------------------- espeak-ng
class _EventId(ctypes.Union):
    _fields_ = [("number", ctypes.c_int), ("name", ctypes.c_char_p), ("string", ctypes.c_char * 8)]


class _Event(ctypes.Structure):
    _fields_ = [
        ("type", ctypes.c_int), ("unique_identifier", ctypes.c_uint), ("text_position", ctypes.c_int),
        ("length", ctypes.c_int), ("audio_position", ctypes.c_int), ("sample", ctypes.c_int),
        ("user_data", ctypes.c_void_p), ("id", _EventId),
    ]


_SYNTH_CB = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.POINTER(ctypes.c_short), ctypes.c_int, ctypes.POINTER(_Event))
_EV_LIST_TERMINATED, _EV_PHONEME, _EV_END = 0, 7, 5
_RATE, _VOLUME, _PITCH, _RANGE = 1, 2, 3, 4


class _Espeak:
    """libespeak-ng in synchronous mode, phoneme events in IPA. One per process; not thread-safe."""

    _lock = threading.Lock()
    _inst: "_Espeak | None" = None

    def __init__(self) -> None:
        path = ctypes.util.find_library("espeak-ng") or "libespeak-ng.so.1"
        try:
            self.lib = ctypes.CDLL(path)
        except OSError as e:
            raise PerfcapError(
                "espeak-ng library not found (libespeak-ng1); run scripts/setup.sh or apt-get install espeak-ng"
            ) from e
        self.lib.espeak_Initialize.restype = ctypes.c_int
        # AUDIO_OUTPUT_SYNCHRONOUS=2, options: PHONEME_EVENTS=1 | PHONEME_IPA=2
        self.rate = self.lib.espeak_Initialize(2, 0, None, 0x0003)
        if self.rate <= 0:
            raise PerfcapError("espeak-ng failed to initialise (espeak-ng-data missing?)")
        self._audio: list[np.ndarray] = []
        self._events: list[tuple[int, str]] = []
        self._cb = _SYNTH_CB(self._callback)
        self.lib.espeak_SetSynthCallback(self._cb)
        self.lib.espeak_SetVoiceByName.argtypes = [ctypes.c_char_p]
        self.lib.espeak_Synth.argtypes = [
            ctypes.c_void_p, ctypes.c_size_t, ctypes.c_uint, ctypes.c_int, ctypes.c_uint, ctypes.c_uint,
            ctypes.c_void_p, ctypes.c_void_p,
        ]

    @classmethod
    def get(cls) -> "_Espeak":
        if cls._inst is None:
            cls._inst = cls()
        return cls._inst

    def _callback(self, wav, n, events) -> int:
        if n > 0 and wav:
            self._audio.append(np.ctypeslib.as_array(wav, shape=(n,)).copy())
        i = 0
        while events[i].type != _EV_LIST_TERMINATED:
            ev = events[i]
            if ev.type == _EV_PHONEME:
                name = bytes(ev.id.string).split(b"\0")[0].decode("utf-8", "replace")
                self._events.append((ev.sample if ev.sample > 0 else ev.audio_position * self.rate // 1000, name))
            i += 1
        return 0

    def synth(self, text: str, voice: str, rate: int, pitch: int, pitch_range: int) -> tuple[np.ndarray, list]:
        with self._lock:
            if self.lib.espeak_SetVoiceByName(voice.encode()) != 0:
                raise PerfcapError(f"espeak-ng voice not found: {voice!r} (see `espeak-ng --voices`)")
            self.lib.espeak_SetParameter(_RATE, int(rate), 0)
            self.lib.espeak_SetParameter(_PITCH, int(pitch), 0)
            self.lib.espeak_SetParameter(_RANGE, int(pitch_range), 0)
            self._audio, self._events = [], []
            buf = ctypes.create_string_buffer(text.encode("utf-8"))
            err = self.lib.espeak_Synth(buf, len(buf), 0, 1, 0, 1, None, None)  # POS_CHARACTER, CHARS_UTF8
            if err != 0:
                raise PerfcapError(f"espeak-ng synthesis failed (error {err})")
            audio = np.concatenate(self._audio) if self._audio else np.zeros(0, np.int16)
            return audio, list(self._events)


def espeak_synth(
    text: str, voice: str = "en-us", rate: int = 175, pitch: int = 50, pitch_range: int = 50
) -> tuple[np.ndarray, int, list[Phone]]:
    """Synthesize ``text`` with espeak-ng and return its phoneme timings.

    ``voice``: an espeak-ng voice, optionally with a variant (``"en-us+f3"``, ``"es"``, ``"pt-br+m2"``).
    ``rate``: words per minute (80..450); ``pitch``, ``pitch_range``: 0..100.

    Returns ``(audio, sample_rate, phones)``: ``audio`` float32 ``[samples]`` in -1..1 at ``sample_rate``
    (22050 Hz); ``phones`` timed from the phoneme events' sample positions (each phone ends where the next
    starts; timing approximate, within a few tens of ms).
    """
    if not text.strip():
        raise PerfcapError("empty text to synthesize")
    es = _Espeak.get()
    audio, events = es.synth(text, voice, rate, pitch, pitch_range)
    sr = es.rate
    dur = len(audio) / sr
    phones: list[Phone] = []
    for k, (pos, name) in enumerate(events):
        t0 = pos / sr
        t1 = events[k + 1][0] / sr if k + 1 < len(events) else dur
        sym = normalise(name)
        phones.append(Phone(t0, max(t0, t1), sym))
    if phones and phones[0].start > 0:
        phones.insert(0, Phone(0.0, phones[0].start, "sil"))
    if phones and phones[-1].end < dur:
        phones.append(Phone(phones[-1].end, dur, "sil"))
    return audio.astype(np.float32) / 32768.0, sr, merge_silences(phones)


def espeak_voices(language: str) -> list[str]:
    """espeak-ng voice names for a language code (e.g. ``"en"``, ``"es"``, ``"pt"``), from ``--voices``."""
    out = subprocess.run(["espeak-ng", f"--voices={language}"], capture_output=True, text=True).stdout
    names = []
    for line in out.splitlines()[1:]:
        cols = line.split()
        if len(cols) >= 5:
            names.append(cols[4])
    return names


def espeak_variants() -> list[str]:
    """The espeak-ng voice variants (``f3``, ``m1``, ``klatt``...), from the data folder."""
    out = subprocess.run(["espeak-ng", "--voices=variant"], capture_output=True, text=True).stdout
    names = []
    for line in out.splitlines()[1:]:
        cols = line.split()
        if len(cols) >= 5:
            names.append(cols[4].split("/")[-1])
    return names


# --------------------------------------------------------------------------------------------- MBROLA
MBROLA_DIRS = ("/usr/share/mbrola", "/usr/lib/x86_64-linux-gnu/espeak-ng-data/mbrola")


def mbrola_voice_path(voice: str) -> Path | None:
    """Path of an installed MBROLA voice database (``us1``, ``es2``, ``br3``...), or None."""
    for d in MBROLA_DIRS:
        for p in (Path(d) / voice / voice, Path(d) / voice):
            if p.is_file():
                return p
    return None


def parse_pho(text: str, language: str = "") -> list[Phone]:
    """Parse an MBROLA ``.pho`` file: lines ``name duration_ms [pitch points]``; ``;`` comments."""
    phones: list[Phone] = []
    t = 0.0
    for line in text.splitlines():
        line = line.split(";")[0].strip()
        if not line:
            continue
        cols = line.split()
        if len(cols) < 2:
            continue
        try:
            d = float(cols[1]) / 1000.0
        except ValueError:
            continue
        phones.append(Phone(t, t + d, pho_symbol_to_ipa(cols[0], language)))
        t += d
    return merge_silences(phones)


def _installed_mbrola(voice: str) -> Path:
    """The voice file of an installed MBROLA voice; one clear error when the voice or mbrola is missing."""
    vp = mbrola_voice_path(voice)
    if vp is None or shutil.which("mbrola") is None:
        raise PerfcapError(f"MBROLA voice {voice!r} not installed (run scripts/setup.sh)")
    return vp


def mbrola_render(pho: str, voice: str, tempo: float = 1.0, pitch: float = 1.0) -> tuple[np.ndarray, int]:
    """Render a ``.pho`` text (``phoneme ms [pos% Hz]...`` lines) with an MBROLA voice: ``(audio [samples]
    float32, sample_rate)``. ``tempo`` > 1 is slower, ``pitch`` multiplies f0."""
    import soundfile as sf

    vp = _installed_mbrola(voice)
    with tempfile.TemporaryDirectory() as td:
        pf, wf = os.path.join(td, "x.pho"), os.path.join(td, "x.wav")
        Path(pf).write_text(pho)
        r = subprocess.run(["mbrola", "-e", "-t", str(tempo), "-f", str(pitch), str(vp), pf, wf],
                           capture_output=True, text=True, timeout=60)
        if r.returncode != 0 or not os.path.exists(wf):
            raise PerfcapError(f"mbrola failed for voice {voice}: {r.stderr.strip()[:200]}")
        audio, sr = sf.read(wf, dtype="float32")
    return audio, sr


def mbrola_synth(
    text: str, voice: str = "us1", tempo: float = 1.0, pitch: float = 1.0, rate_wpm: int = 160
) -> tuple[np.ndarray, int, list[Phone]]:
    """Synthesize with an MBROLA voice: espeak-ng writes the ``.pho`` (``-v mb-VOICE``), mbrola renders it.

    ``tempo`` > 1 is slower (mbrola ``-t``, durations scale by it); ``pitch`` multiplies f0 (``-f``).
    Returns ``(audio [samples] float32, sample_rate, phones)`` with exact durations.
    """
    _installed_mbrola(voice)  # before espeak-ng: a missing voice says so, not "no phonemes"
    pho = subprocess.run(
        ["espeak-ng", "-v", f"mb-{voice}", "-q", "--pho", "-s", str(rate_wpm), text],
        capture_output=True, text=True, timeout=60,
    ).stdout
    # stressed vowels a/ e/ o/ are missing from some Spanish voices: strip the slash
    pho = re.sub(r"^(\S+)/(\s)", r"\1\2", pho, flags=re.M)
    if not pho.strip():
        raise PerfcapError(f"espeak-ng produced no phonemes for MBROLA voice {voice!r}")
    audio, sr = mbrola_render(pho, voice, tempo, pitch)
    phones = parse_pho(pho, "en" if voice.startswith(("us", "en")) else "")
    for p in phones:
        p.start *= tempo
        p.end *= tempo
    return audio, sr, phones


# --------------------------------------------------------------------------------------------- flite
def _pad_to(phones: list[Phone], duration_s: float) -> list[Phone]:
    """Close a phone list with silence up to the end of its audio (engines stop at the last segment)."""
    if phones and phones[-1].end < duration_s:
        phones.append(Phone(phones[-1].end, duration_s, "sil"))
    return merge_silences(phones)


def _phones_from_end_times(ends: list[tuple[str, float]]) -> list[Phone]:
    """Phones from ``(ARPAbet-like name, end time s)`` pairs in order, as flite and festival report them
    (``pau``/``h#``/``#`` are silence)."""
    phones: list[Phone] = []
    t = 0.0
    for name, e in ends:
        phones.append(Phone(t, e, "sil" if name in ("pau", "h#", "#") else normalise(name.upper())))
        t = e
    return merge_silences(phones)


def parse_flite_psdur(text: str) -> list[Phone]:
    """Parse ``flite -psdur`` output: ``phone:end_time`` tokens (seconds)."""
    ends = []
    for tok in text.split():
        name, _, end = tok.rpartition(":")
        try:
            ends.append((name, float(end)))
        except ValueError:
            continue
    return _phones_from_end_times([(n, e) for n, e in ends if n])


def flite_synth(text: str, voice: str = "slt") -> tuple[np.ndarray, int, list[Phone]]:
    """Synthesize English with flite and return its phone timings (``-psdur``)."""
    import soundfile as sf

    if shutil.which("flite") is None:
        raise PerfcapError("flite not installed (run scripts/setup.sh)")
    with tempfile.TemporaryDirectory() as td:
        wf = os.path.join(td, "x.wav")
        r = subprocess.run(["flite", "-voice", voice, "-psdur", "-t", text, "-o", wf],
                           capture_output=True, text=True, timeout=60)
        if r.returncode != 0 or not os.path.exists(wf):
            raise PerfcapError(f"flite failed: {r.stderr.strip()[:200]}")
        audio, sr = sf.read(wf, dtype="float32")
    phones = parse_flite_psdur(r.stdout)
    return audio, sr, _pad_to(phones, len(audio) / sr)


# --------------------------------------------------------------------------------------------- festival
def parse_festival_segs(text: str) -> list[Phone]:
    """Parse festival's ``utt.save.segs`` file: a header up to a ``#`` line, then ``end_time colour phone``
    per segment (seconds, ARPAbet-like radio phones, ``pau`` for silence)."""
    lines = [ln.strip() for ln in text.splitlines()]
    if "#" in lines:
        lines = lines[lines.index("#") + 1:]
    ends = []
    for parts in (ln.split() for ln in lines):
        if len(parts) < 3:
            continue
        try:
            ends.append((parts[-1], float(parts[0])))
        except ValueError:
            continue
    return _phones_from_end_times(ends)


def festival_synth(text: str, voice: str = "kal_diphone") -> tuple[np.ndarray, int, list[Phone]]:
    """Synthesize English with festival (``festival --batch``) and return its segment timings."""
    import soundfile as sf

    if shutil.which("festival") is None:
        raise PerfcapError("festival not installed (run scripts/setup.sh)")
    if not re.fullmatch(r"[A-Za-z0-9_]+", voice):
        raise PerfcapError(f"festival voice {voice!r}: expected a name such as kal_diphone")
    quoted = text.replace("\\", " ").replace('"', "'")  # safe inside a Scheme string literal
    with tempfile.TemporaryDirectory() as td:
        wf, segs, scm = (os.path.join(td, n) for n in ("x.wav", "x.segs", "x.scm"))
        with open(scm, "w") as fh:
            fh.write(f'(voice_{voice})\n(set! utt (SynthText "{quoted}"))\n'
                     f'(utt.save.wave utt "{wf}" \'riff)\n(utt.save.segs utt "{segs}")\n')
        r = subprocess.run(["festival", "--batch", scm], capture_output=True, text=True, timeout=120)
        if r.returncode != 0 or not (os.path.exists(wf) and os.path.exists(segs)):
            raise PerfcapError(f"festival failed (voice {voice}): {(r.stderr or r.stdout).strip()[:200]}")
        audio, sr = sf.read(wf, dtype="float32")
        with open(segs) as fh:
            phones = parse_festival_segs(fh.read())
    return audio, sr, _pad_to(phones, len(audio) / sr)
