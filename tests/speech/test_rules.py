import numpy as np
import pytest

from perfcap.speech import phonemes, rules
from perfcap.speech.controls import CONTROLS, INDEX, lip_aperture, N_CONTROLS
from perfcap.speech.data import sentences


def test_bilabial_closures_close(en_line):
    a, ph = en_line
    c = rules.curves_from_phones(ph, 100.0, len(a) / 16000)
    ap = lip_aperture(c)
    closures = [p for p in ph if p.symbol in ("p", "b", "m")]
    assert len(closures) >= 8
    for p in closures:
        k = int(round((p.start + p.end) / 2 * 100))
        assert ap[k] < 0.01, (p, ap[k])
        assert c[k, INDEX["mouthClose"]] == pytest.approx(c[k, INDEX["jawOpen"]], abs=0.01)
    # and the vowels open the mouth
    vowels = [p for p in ph if rules.classify(p.symbol)[0] in ("a", "ɑ", "ʌ", "æ", "ɛ") and p.end - p.start > 0.05]
    assert vowels and max(c[int((p.start + p.end) * 50), INDEX["jawOpen"]] for p in vowels) > 0.3


def test_silence_is_closed_and_still():
    c = rules.curves_from_phones([phonemes.Phone(0, 2.0, "sil")], 30.0, 2.0)
    assert c.shape == (60, N_CONTROLS)
    assert np.abs(c).max() == 0.0


def test_coarticulation_anticipates_rounding():
    # "s t r u": lip rounding of the u starts during the consonants before it (low lip dominance)
    ph = [phonemes.Phone(0, 0.2, "sil"), phonemes.Phone(0.2, 0.3, "s"), phonemes.Phone(0.3, 0.36, "t"),
          phonemes.Phone(0.36, 0.42, "ɹ"), phonemes.Phone(0.42, 0.6, "u"), phonemes.Phone(0.6, 0.9, "sil")]
    c = rules.curves_from_phones(ph, 100.0)
    pucker = c[:, INDEX["mouthPucker"]]
    assert pucker[33] > 0.25          # already rounding in the t
    assert pucker[50] > 0.6           # the u itself
    assert pucker[15] < 0.05          # but not in the leading silence
    # carry-over: still partly rounded just after the u ends
    assert pucker[63] > 0.15
    # smooth: no jumps bigger than 0.2 per 10 ms frame
    assert np.abs(np.diff(c, axis=0)).max() < 0.2


@pytest.mark.parametrize("lang,voice", [("en", "en-us"), ("es", "es"), ("pt", "pt-br")])
def test_every_symbol_of_a_language_is_mapped(lang, voice):
    """Real corpus sentences: every phoneme espeak-ng emits is in the viseme table (no fallback)."""
    text = " ".join(sentences(lang)[:12])
    _, _, ph = phonemes.espeak_synth(text, voice)
    unknown = set()
    for p in ph:
        s = phonemes.normalise(p.symbol)
        if s not in rules.PHONEME_CLASS:
            parts = [x for x in rules.classify(s)]
            # diphthongs decompose into known parts; count what decomposition could not cover
            covered = sum(len(k) for k in rules.PHONEME_CLASS if k in s)
            if not parts or covered == 0:
                unknown.add(s)
    assert not unknown, unknown


def test_mbrola_and_arpabet_symbols_map():
    assert phonemes.normalise("AH0") == "ʌ" and phonemes.normalise("IY1") == "i"
    assert phonemes.pho_symbol_to_ipa("r", "en") == "ɹ" and phonemes.pho_symbol_to_ipa("ee") == "e"
    assert rules.classify("aɪ") == ["a", "ɪ"]


def test_mouth_cues_from_rules(en_line):
    a, ph = en_line
    c = rules.curves_from_phones(ph, 100.0, len(a) / 16000)
    cues = rules.mouth_cues_from_phones(ph, c, 100.0)
    vals = {q["value"] for q in cues}
    assert {"A", "B", "C"} <= vals
    assert all(set(q) == {"start", "end", "value"} and q["end"] > q["start"] for q in cues)
    assert all(q1["start"] == q0["end"] for q0, q1 in zip(cues, cues[1:]))
    assert cues[0]["start"] == 0.0
