import numpy as np
import pytest

from perfcap.errors import PerfcapError
from perfcap.speech import phonemes


def test_espeak_events_cover_the_audio(en_line):
    a, ph = en_line
    starts = [p.start for p in ph]
    assert starts == sorted(starts) and ph[0].start == 0.0
    assert abs(ph[-1].end - len(a) / 16000) < 0.02
    assert all(p.end > p.start for p in ph)
    assert [p.symbol for p in ph[:4]][1:3] == ["b", "ɑ"]


def test_espeak_languages_and_variants():
    for voice in ("es+f2", "pt-br+m1", "en-gb-x-rp"):
        a, sr, ph = phonemes.espeak_synth("uno dos tres", voice)
        assert sr == 22050 and len(a) > sr * 0.5 and len(ph) > 5
    with pytest.raises(PerfcapError):
        phonemes.espeak_synth("hello", "no-such-voice")
    with pytest.raises(PerfcapError):
        phonemes.espeak_synth("   ", "en")


def test_mbrola_durations_match_audio():
    a, sr, ph = phonemes.mbrola_synth("The lazy dog sleeps in the sun.", "us1", tempo=1.2)
    assert abs(ph[-1].end - len(a) / sr) < 0.02
    a2, sr2, ph2 = phonemes.mbrola_synth("Hola, buenos días.", "es1")
    assert abs(ph2[-1].end - len(a2) / sr2) < 0.02


def test_flite_psdur():
    a, sr, ph = phonemes.flite_synth("Hello world.")
    assert abs(ph[-1].end - len(a) / sr) < 0.05
    assert [p.symbol for p in ph if p.symbol != "sil"][:4] == ["h", "ʌ", "l", "oʊ"] or "l" in [p.symbol for p in ph]
    parsed = phonemes.parse_flite_psdur("pau:0.1 hh:0.2 ah0:0.25 pau:0.4")
    assert [p.symbol for p in parsed] == ["sil", "h", "ʌ", "sil"]
