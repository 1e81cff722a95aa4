"""Training data: TTS audio with known phoneme timings, paired with the rules-based curves, cached on disk.

Voices: espeak-ng languages x variants (``en-us+f3``...) and MBROLA voices (exact durations), English,
Spanish and Portuguese. Speaking rate and pitch are drawn per utterance; sentences come from the fortune
corpora (fortunes, fortunes-es, fortunes-br) with the word lists as a fallback. Whole voices are held out
for validation (:data:`VAL_VOICES`): a voice is the engine + language + variant, and held-out variants
and MBROLA voices never appear in training, in any language.

Cache layout (``out/``): ``train/shard_NNNN.npz`` and ``val/shard_NNNN.npz``, each with ``audio`` (int16,
16 kHz, utterances concatenated), ``audio_off`` [n+1], ``curves`` (float16 ``[frames, N_CONTROLS]`` at 100 Hz,
concatenated), ``curve_off`` [n+1] and ``meta`` (JSON per utterance: voice, language, text, phones).
An existing shard is kept (the command resumes where it stopped).
"""

from __future__ import annotations

import glob
import json
import random
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from perfcap.errors import PerfcapError
from perfcap.speech import audio as audio_mod
from perfcap.speech import phonemes as ph
from perfcap.speech.controls import N_CONTROLS
from perfcap.speech.features import FPS, HOP, SR
from perfcap.speech.rules import curves_from_phones

FORTUNES = {
    "en": ["/usr/share/games/fortunes/" + n for n in (
        "fortunes", "literature", "wisdom", "people", "humorists", "science", "politics", "love", "work",
        "food", "pets", "education", "riddles", "songs-poems", "platitudes", "miscellaneous", "men-women",
        "goedel", "computers", "law", "medicine", "news", "sports", "kids", "magic", "cookie", "art")],
    "es": sorted(glob.glob("/usr/share/games/fortunes/es/*.fortunes")) or ["/usr/share/games/fortunes/es"],
    "pt": ["/usr/share/games/fortunes/brasil"],
}
WORDLISTS = {"en": "/usr/share/dict/american-english", "es": "/usr/share/dict/spanish",
             "pt": "/usr/share/dict/portuguese"}

ESPEAK_LANGS = {"en": ["en-us", "en", "en-gb-x-rp", "en-gb-scotland", "en-029", "en-gb-x-gbclan"],
                "es": ["es", "es-419"], "pt": ["pt", "pt-br"]}
TRAIN_VARIANTS = ["", "f1", "f2", "f3", "f5", "m1", "m2", "m4", "m5", "m6", "m7", "klatt", "klatt2",
                  "klatt3", "Alex", "Alicia", "Andrea", "Annie", "adam", "anika", "aunty", "belinda",
                  "benjamin", "david", "ed", "edward", "grandma", "iven", "iven3", "john", "linda", "max",
                  "michel", "norbert", "paul", "pedro", "quincy", "rob", "robert", "steph", "travis",
                  "victor", "zac", "Diogo", "Henrique", "Hugo", "Mario", "miguel", "pablo", "marcelo"]
MBROLA_TRAIN = {"en": ["us1", "us3", "en1"], "es": ["es1", "mx2", "vz1"], "pt": ["br1", "br4", "pt1"]}
# held out: whole voices, one or more per language. Validation voices choose checkpoints, thresholds and
# augmentation; test voices (variants in neither list above) are only ever reported.
VAL_VOICES = {
    "en": ["espeak:en-us+f4", "espeak:en+m3", "mbrola:us2"],
    "es": ["espeak:es+f4", "mbrola:es2"],
    "pt": ["espeak:pt-br+m3", "mbrola:br3"],
}
TEST_VOICES = {
    "en": ["espeak:en-us+m8", "espeak:en-gb-x-rp+Michael", "espeak:en+shelby"],
    "es": ["espeak:es+antonio", "espeak:es-419+Gene"],
    "pt": ["espeak:pt-br+sandro", "espeak:pt+steph2"],
}
HELD_OUT = {"val": VAL_VOICES, "test": TEST_VOICES}


def sentences(language: str, limit: int = 20000, seed: int = 0) -> list[str]:
    """Sentences (3..30 words) from the language's fortune files, or random word strings as a fallback."""
    out: list[str] = []
    for f in FORTUNES[language]:
        try:
            raw = Path(f).read_text(encoding="utf-8", errors="replace")
        except OSError:
            continue
        for fortune in raw.split("\n%\n"):
            lines = [ln for ln in fortune.splitlines() if not ln.strip().startswith("--")]
            text = re.sub(r"\s+", " ", " ".join(lines)).strip()
            if not text or re.search(r"[<>{}\[\]\\|@#$_=^~]|http", text):
                continue
            for s in re.split(r"(?<=[.!?])\s+", text):
                if 3 <= len(s.split()) <= 30 and sum(c.isalpha() for c in s) > 0.7 * len(s.replace(" ", "")):
                    out.append(s)
    rng = random.Random(seed)
    if len(out) < 200:
        wl = Path(WORDLISTS[language])
        if not wl.exists():
            if out:
                return out
            raise PerfcapError(f"no {language} text corpus (fortunes or word list): run scripts/setup.sh")
        words = [w for w in wl.read_text(errors="replace").split() if w.isalpha() and "'" not in w]
        out += [" ".join(rng.choice(words) for _ in range(rng.randint(4, 12))) + "." for _ in range(2000)]
    out = sorted(set(out))
    rng.shuffle(out)
    return out[:limit]


def voices(split: str) -> list[tuple[str, str, str]]:
    """``(language, engine, name)`` voices of a split (``"train"``, ``"val"`` or ``"test"``); installed MBROLA only."""
    held = {v for table in HELD_OUT.values() for vs in table.values() for v in vs}
    out = []
    if split in HELD_OUT:
        for lang, vs in HELD_OUT[split].items():
            for v in vs:
                eng, name = v.split(":")
                if eng == "espeak" or ph.mbrola_voice_path(name):
                    out.append((lang, eng, name))
        return out
    for lang, langs in ESPEAK_LANGS.items():
        for code in langs:
            for var in TRAIN_VARIANTS:
                name = f"{code}+{var}" if var else code
                if f"espeak:{name}" not in held:
                    out.append((lang, "espeak", name))
    for lang, vs in MBROLA_TRAIN.items():
        for v in vs:
            if ph.mbrola_voice_path(v):
                out.append((lang, "mbrola", v))
    return out


LANGUAGE_WEIGHTS = {"en": 0.45, "es": 0.275, "pt": 0.275}
MBROLA_SHARE = 0.35  # MBROLA voices are concatenated human diphones: closer to real speech, drawn often


def _draw_voice(vs: list[tuple[str, str, str]], rng: random.Random) -> tuple[str, str, str]:
    lang = rng.choices(list(LANGUAGE_WEIGHTS), weights=list(LANGUAGE_WEIGHTS.values()))[0]
    pool = [v for v in vs if v[0] == lang]
    mb = [v for v in pool if v[1] == "mbrola"]
    if mb and rng.random() < MBROLA_SHARE:
        return rng.choice(mb)
    return rng.choice([v for v in pool if v[1] == "espeak"] or pool)


def target_curves(phones: list[ph.Phone], n_samples: int) -> np.ndarray:
    """The rules' curves ``[frames, N_CONTROLS]`` at 100 Hz on the frame grid of ``n_samples`` of 16 kHz audio
    (``frames = n_samples // 160 + 1``, as its features): the training target of an utterance."""
    frames = n_samples // HOP + 1
    return curves_from_phones(phones, FPS, frames / FPS)


@dataclass
class Utterance:
    audio: np.ndarray  # float32 [samples] 16 kHz
    curves: np.ndarray  # float32 [frames, N_CONTROLS] 100 Hz
    meta: dict


def synth_utterance(language: str, engine: str, voice: str, text: str, rng: random.Random) -> Utterance:
    """One utterance: synthesize with random rate/pitch, pad with silence, rule curves at 100 Hz."""
    if engine == "espeak":
        rate, pitch, prange = rng.randint(110, 270), rng.randint(20, 80), rng.randint(20, 90)
        a, sr, phones = ph.espeak_synth(text, voice, rate, pitch, prange)
        params = {"rate": rate, "pitch": pitch, "range": prange}
    else:
        tempo, pitch = rng.uniform(0.8, 1.25), rng.uniform(0.8, 1.25)
        a, sr, phones = ph.mbrola_synth(text, voice, tempo, pitch)
        params = {"tempo": round(tempo, 3), "pitch": round(pitch, 3)}
    a = audio_mod.resample(a, sr, SR)
    # random leading/trailing silence
    pre, post = rng.uniform(0, 0.4), rng.uniform(0, 0.4)
    npre = int(pre * SR)
    a = np.concatenate([np.zeros(npre, np.float32), a, np.zeros(int(post * SR), np.float32)])
    phones = [ph.Phone(p.start + npre / SR, p.end + npre / SR, p.symbol) for p in phones]
    dur = len(a) / SR
    curves = target_curves(phones, len(a))
    peak = np.abs(a).max() + 1e-9
    a = a / peak * rng.uniform(0.3, 0.95)
    meta = {"language": language, "engine": engine, "voice": voice, "text": text, "params": params,
            "duration": round(dur, 3), "phones": [p.to_dict() for p in phones]}
    return Utterance(a.astype(np.float32), curves, meta)


# Non-speech vocalizations (screams, shouts, grunts, held vowels): MBROLA renders one vowel from a .pho we
# write (any length, any pitch contour). The training voices only; SAMPA vowels both have.
VOCAL_VOICES = ("us1", "us3")
VOCAL_VOWELS = ("A", "A", "{", "V", "O", "E", "i", "u")  # open ones twice as often: screams and shouts


def vocalization(rng: random.Random, voice: str | None = None) -> Utterance:
    """A held vowel with no words: 0.25-2.5 s, pitch gliding anywhere in 70-650 Hz (a grunt to a scream),
    loudness in one to three swells. The target is the rules' shape of that vowel scaled by the sound's
    loudness (full at >= half the loudest frame's RMS, rest in the quiet): what the talk says the model must
    do where phonetic transcription fails, open the jaw with the voice."""
    voice = voice or rng.choice(VOCAL_VOICES)
    vowel, dur = rng.choice(VOCAL_VOWELS), rng.uniform(0.25, 2.5)
    f0 = [min(650.0, max(70.0, rng.uniform(70, 320) * rng.uniform(0.6, 2.2) ** (k / 2))) for k in range(3)]
    pre, post = rng.uniform(0.05, 0.4), rng.uniform(0.05, 0.4)
    a, sr = ph.mbrola_render(f"_ {pre * 1000:.0f}\n{vowel} {dur * 1000:.0f} 0 {f0[0]:.0f} 50 {f0[1]:.0f} 100 "
                             f"{f0[2]:.0f}\n_ {post * 1000:.0f}\n", voice)
    a = audio_mod.resample(a, sr, SR)
    t = np.arange(len(a)) / SR
    env = np.zeros(len(a))
    for _ in range(rng.choice([1, 1, 2, 3])):
        c, w = pre + rng.uniform(0.1, 0.9) * dur, rng.uniform(0.1, 0.6) * dur
        env = np.maximum(env, np.exp(-0.5 * ((t - c) / w) ** 2))
    env *= (t > pre) & (t < pre + dur)
    a = a * env
    a = (a / (np.abs(a).max() + 1e-9) * rng.uniform(0.3, 0.95)).astype(np.float32)
    phones = [ph.Phone(0.0, pre, "sil"), ph.Phone(pre, pre + dur, ph.pho_symbol_to_ipa(vowel, "en")),
              ph.Phone(pre + dur, len(a) / SR, "sil")]
    curves = target_curves(phones, len(a))
    # loudness of the sound itself, each frame's 20 ms RMS against the loudest frame's
    rms = np.sqrt(np.convolve(a.astype(np.float64) ** 2, np.ones(2 * HOP) / (2 * HOP), "same")[::HOP])
    rms = np.pad(rms, (0, max(0, len(curves) - len(rms))))[: len(curves)]  # frames = samples // HOP + 1
    curves *= np.clip(rms / (0.5 * rms.max() + 1e-12), 0, 1)[:, None]
    meta = {"language": "en", "engine": "vocal", "voice": voice, "text": "", "duration": round(len(a) / SR, 3),
            "params": {"vowel": vowel, "f0": [round(f) for f in f0]}, "phones": [p.to_dict() for p in phones]}
    return Utterance(a, curves.astype(np.float32), meta)


def generate_vocal(out: str | Path, n: int = 600, seed: int = 0) -> int:
    """Training vocalizations (:func:`vocalization`), ``n`` of them, as ``train/shard_vocal_0000.npz``
    (kept if there); returns ``n``."""
    path = Path(out) / "train" / "shard_vocal_0000.npz"
    if not path.exists():
        rng = random.Random(seed + 7)
        write_shard(path, [vocalization(rng) for _ in range(n)])
    return n


def write_packed(path: Path, audio: list[np.ndarray], curves: list[np.ndarray], meta: list) -> None:
    """One ``.npz`` of utterances: int16 audio ``[samples]`` and float16 curves ``[frames, C]`` each packed
    end to end with their offsets, and ``meta`` as JSON. Written atomically: the partial file's name starts
    with ``.``, so :func:`load_split`'s ``shard_*.npz`` never reads one half-written."""
    from perfcap.anim.io import atomic_path

    a = audio or [np.zeros(0, np.int16)]
    c = curves or [np.zeros((0, N_CONTROLS), np.float16)]
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:  # a file object: np.savez would add .npz to a path
        np.savez(fh, audio=np.concatenate(a), audio_off=np.cumsum([0] + [len(x) for x in a]),
                 curves=np.concatenate(c), curve_off=np.cumsum([0] + [len(x) for x in c]),
                 meta=np.array(json.dumps(meta, ensure_ascii=False)))


def write_shard(path: Path, utts: list[Utterance]) -> None:
    write_packed(path, [np.clip(u.audio * 32767, -32768, 32767).astype(np.int16) for u in utts],
                 [u.curves.astype(np.float16) for u in utts], [u.meta for u in utts])


def generate(out: str | Path, n_train: int = 4000, n_val_per_voice: int = 40, shard_size: int = 200,
             seed: int = 0, progress: bool = True, n_vocal: int = 0) -> dict:
    """Generate (or complete) the cached training and validation sets in ``out``; returns counts.

    Sentences are split between train and val (disjoint); each utterance is 1..3 sentences. Training also
    gets ``n_vocal`` vocalizations (:func:`generate_vocal`; 0: none).
    """
    from tqdm import tqdm

    out = Path(out)
    stats = {}
    for split in ("train", "val", "test"):
        vs = voices(split)
        if not vs:
            raise PerfcapError(f"no voices for the {split} split (is espeak-ng installed?)")
        n = n_train if split == "train" else n_val_per_voice * len(vs)  # test: as many per voice as val
        (out / split).mkdir(parents=True, exist_ok=True)
        rng = random.Random(seed + {"train": 0, "val": 1, "test": 2}[split])
        texts = {lang: sentences(lang, seed=seed) for lang in ESPEAK_LANGS}
        # sentences disjoint from training: the held-out splits draw from the first 10 % (val and test differ
        # by voice, and by seed)
        for lang, t in texts.items():
            k = max(1, len(t) // 10)
            texts[lang] = t[k:] if split == "train" else t[:k]
        n_shards = (n + shard_size - 1) // shard_size
        done = 0
        bar = tqdm(total=n, desc=f"speech data {split}", disable=not progress, unit="utt")
        for s in range(n_shards):
            path = out / split / f"shard_{s:04d}.npz"
            m = min(shard_size, n - s * shard_size)
            srng = random.Random(rng.random() + s)
            if path.exists():
                bar.update(m)
                done += m
                continue
            utts, tries = [], 0
            while len(utts) < m:
                tries += 1
                if tries > 20 * m:
                    raise PerfcapError(f"speech data: synthesis keeps failing for the {split} voices")
                if split != "train":
                    lang, eng, v = vs[(s * shard_size + tries) % len(vs)]
                else:
                    lang, eng, v = _draw_voice(vs, srng)
                text = " ".join(srng.choice(texts[lang]) for _ in range(srng.choice([1, 1, 2, 3])))
                try:
                    u = synth_utterance(lang, eng, v, text[:400], srng)
                except PerfcapError:
                    continue  # a voice missing a diphone, an engine failure: draw another
                if u.meta["duration"] > 20 or len(u.meta["phones"]) < 3:
                    continue
                utts.append(u)
                bar.update(1)
            write_shard(path, utts)
            done += m
        bar.close()
        stats[split] = done
    if n_vocal > 0:
        stats["vocal"] = generate_vocal(out, n_vocal, seed)
    return stats


def load_split(folder: str | Path, split: str, pattern: str = "shard_*.npz") -> list[dict]:
    """All utterances of a cached split (its shards matching ``pattern``): dicts with ``audio`` (int16),
    ``curves`` (float16), ``meta``."""
    files = sorted(Path(folder, split).glob(pattern))
    if not files:
        raise PerfcapError(f"no training data in {Path(folder, split)}: run `perfcap speech generate-data`")
    out = []
    for f in files:
        with np.load(f) as z:  # read each array once (NpzFile re-reads on every access)
            meta = json.loads(str(z["meta"]))
            ao, co, audio, curves = z["audio_off"], z["curve_off"], z["audio"], z["curves"]
        for i, m in enumerate(meta):
            out.append({"audio": audio[ao[i]:ao[i + 1]], "curves": curves[co[i]:co[i + 1]], "meta": m})
    return out
