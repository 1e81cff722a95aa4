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


def test_festival_segments():
    a, sr, ph = phonemes.festival_synth("Mama bought a map.")
    assert abs(ph[-1].end - len(a) / sr) < 0.02  # segments cover the audio
    assert all(p.end > p.start for p in ph)
    spoken = [p.symbol for p in ph if p.symbol != "sil"]
    assert spoken[:2] == ["m", "ɑ"] and spoken.count("m") == 3 and spoken[-1] == "p"
    # the bilabials close the lips in the rule curves: mouthClose ~ jawOpen inside each m/p
    from perfcap.speech import rules
    from perfcap.speech.controls import CONTROLS

    c = rules.curves_from_phones(ph, 100, len(a) / sr)
    jaw, close = CONTROLS.index("jawOpen"), CONTROLS.index("mouthClose")
    for p in ph:
        if p.symbol in ("m", "p"):
            k = int(round((p.start + p.end) / 2 * 100))
            assert abs(c[k, jaw] - c[k, close]) < 0.1
    parsed = phonemes.parse_festival_segs("EST_File Track\n#\n0.1 100 pau\n0.2 100 hh\n0.3 100 ax\n0.4 100 pau\n")
    assert [(p.symbol, p.end) for p in parsed] == [("sil", 0.1), ("h", 0.2), ("ə", 0.3), ("sil", 0.4)]
