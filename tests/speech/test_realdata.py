"""Real-voice training data: FSDD alignment, the piper voice, shards (real data from ../shared)."""

import json
import random

import numpy as np
import pytest

from perfcap.errors import PerfcapError
from perfcap.speech import audio, data, realdata
from perfcap.speech.controls import INDEX
from perfcap.speech.features import FPS, SR

# three speakers, three words (one from each split's speakers)
FSDD_FILES = ["recordings/6_jackson_3.wav", "recordings/7_nicolas_12.wav", "recordings/3_theo_40.wav"]


def _row(file: str) -> dict:
    speaker = file.split("_")[1]
    return next(r for r in realdata.fsdd_rows([speaker]) if r["file"] == file)


@pytest.mark.parametrize("file", FSDD_FILES)
def test_fsdd_word_aligned_inside_the_audio(shared, file):
    row = _row(file)
    u = realdata.fsdd_utterance(row, random.Random(0))
    dur = len(u.audio) / SR
    assert u.meta["engine"] == "fsdd" and u.meta["voice"] == row["speaker"] and u.meta["real"] is True
    assert u.curves.shape == (len(u.audio) // 160 + 1, len(INDEX))
    phones = u.meta["phones"]
    assert all(0 <= p["start"] < p["end"] <= dur + 1e-3 for p in phones)
    word = [p for p in phones if p["symbol"] != "sil"]
    assert len(word) >= 2
    pad0, pad1 = u.meta["params"]["pad"]
    assert 0.1 <= pad0 <= 0.3 and 0.1 <= pad1 <= 0.3
    # the word lies on the recording, not in the added silence
    assert word[0]["start"] >= pad0 - 0.03 and word[-1]["end"] <= dur - pad1 + 0.03
    jaw = u.curves[:, INDEX["jawOpen"]]
    f0, f1 = int(word[0]["start"] * FPS), int(word[-1]["end"] * FPS)
    assert jaw[f0:f1].max() > 0.1  # the mouth opens inside the word
    assert jaw[:5].max() < 0.02 and jaw[-5:].max() < 0.02  # and is shut in the padding


def test_fsdd_late_alignment_is_rejected(shared):
    # the recording starts inside the vowel of "five" (its f cut off); pocketsphinx still places an f first
    # and puts the vowel 0.15 s late: the check must refuse it rather than teach a late mouth
    with pytest.raises(PerfcapError, match="does not cover"):
        realdata.fsdd_utterance(_row("recordings/5_jackson_3.wav"), random.Random(0))


def test_fsdd_rows_and_split(shared):
    speakers = [s for v in realdata.FSDD_SPLIT.values() for s in v]
    assert len(speakers) == len(set(speakers)) == 6  # whole speakers, each in one split
    assert len(realdata.fsdd_rows(realdata.FSDD_SPLIT["val"])) == 500
    with pytest.raises(PerfcapError, match="unknown FSDD speaker"):
        realdata.fsdd_rows(["nobody"])


def test_piper_bilabials_close_the_lips():
    a, sr, phones = realdata.piper_synth("Bob bought a map.")
    assert sr == 22050 and a.dtype == np.float32 and len(a) > 0.5 * sr
    assert phones is not None, "piper gave no phoneme durations (is onnx installed?)"
    assert abs(phones[-1].end - len(a) / sr) < 0.02 and phones[0].start == 0.0
    syms = [p.symbol for p in phones if p.symbol != "sil"]
    assert [s for s in syms if s in realdata.BILABIALS] == ["b", "b", "b", "m", "p"]  # Bob, bought, map
    a16 = audio.resample(a, sr)
    curves = data.target_curves(phones, len(a16))
    ap = realdata.bilabial_apertures(phones, curves)
    assert len(ap) == 5 and (ap < 0.02).all()
    u = realdata.piper_utterance("Bob bought a map.", random.Random(3))
    m = u.meta
    assert (m["engine"], m["voice"], m["real"], m["timing"]) == ("piper", "joe", False, "piper")
    assert 0.8 <= m["params"]["length_scale"] <= 1.25 and 0.29 < np.abs(u.audio).max() < 0.96
    assert (realdata.bilabial_apertures(m["phones"], u.curves) < 0.02).all()


def test_piper_pads_go_to_the_next_phoneme():
    # ^ _ b _ ˈ _ ɑ _ $  (samples at 1 kHz for easy numbers)
    toks = [("^", 10), ("_", 5), ("b", 20), ("_", 5), ("ˈ", 10), ("_", 5), ("ɑ", 40), ("_", 5), ("$", 10)]
    p = realdata._phones_from_ids(toks, 1000)
    assert [(x.symbol, round(x.start, 3), round(x.end, 3)) for x in p] == [
        ("sil", 0.0, 0.01), ("b", 0.01, 0.035), ("ɑ", 0.035, 0.095), ("sil", 0.095, 0.11)]


def test_real_transcripts_are_documented():
    t = realdata.real_test_transcripts()
    assert set(t) == set(realdata.REAL_TEST_FILES)
    for v in t.values():
        assert v["text"] and v["source"].startswith("ASR hypothesis") and v["notes"]


def test_shard_round_trip(shared, tmp_path):
    utts = [realdata.fsdd_utterance(_row(f), random.Random(1)) for f in FSDD_FILES[:2]]
    (tmp_path / "train").mkdir()
    path = tmp_path / "train" / "shard_fsdd_0000.npz"
    data.write_shard(path, utts)
    assert sorted(p.name for p in (tmp_path / "train").iterdir()) == ["shard_fsdd_0000.npz"]
    back = data.load_split(tmp_path, "train")
    assert len(back) == 2
    for u, b in zip(utts, back):
        assert b["meta"] == json.loads(json.dumps(u.meta))
        assert len(b["audio"]) == len(u.audio) and b["curves"].shape == u.curves.shape
        assert np.abs(b["audio"] / 32767 - u.audio).max() < 1e-3
        assert np.abs(b["curves"].astype(np.float32) - u.curves).max() < 1e-3
    assert realdata._shard_summary(path)["n"] == 2


def test_asterisk_prompt_text():
    assert realdata.asterisk_text("Please press * to cancel, or # to finish.") == \
        "Please press star to cancel, or pound to finish."
    assert realdata.asterisk_text("at [@]") == "at"
    assert realdata.asterisk_text("[ascending tones]") == ""


def test_asterisk_prompts_split_and_aligned():
    train, val = realdata.asterisk_rows("train"), realdata.asterisk_rows("val")
    assert not {r["name"] for r in train} & {r["name"] for r in val}  # whole prompts, each on one side
    assert len(train) > 400 and 0.1 < len(val) / (len(train) + len(val)) < 0.2
    assert realdata.asterisk_rows("test") == []  # the test's real voices are other people
    row = next(r for r in train if r["name"] == "agent-pass")  # "Please enter your password followed by..."
    u = realdata.listed_utterance(row, random.Random(0))
    assert u.meta["engine"] == "asterisk" and u.meta["real"] is True
    mids = [(p["start"] + p["end"]) / 2 for p in u.meta["phones"] if p["symbol"] in ("p", "b", "m")]
    assert len(mids) >= 3  # please, password, pound
    ap = realdata.bilabial_apertures(u.meta["phones"], u.curves.astype(np.float32))
    assert (ap < 0.02).all()  # the rules shut the lips on every aligned p/b/m
    jaw = u.curves[:, INDEX["jawOpen"]]
    assert jaw.max() > 0.2 and jaw[:5].max() < 0.02


def test_deepen_lowers_pitch_and_formants_and_keeps_timing():
    row = next(r for r in realdata.asterisk_rows("train") if r["name"] == "agent-pass")
    a = realdata.listed_utterance(row, random.Random(0)).audio
    d = realdata.deepen(a, 0.5, 0.85)
    assert d.shape == a.shape and np.abs(d).max() == pytest.approx(np.abs(a).max(), rel=1e-3)
    import librosa

    f0 = [np.nanmedian(librosa.pyin(x, fmin=50, fmax=500, sr=SR)[0]) for x in (a, d)]
    assert f0[1] / f0[0] == pytest.approx(0.5, abs=0.06)  # Allison's ~200 Hz to ~100 Hz
    cent = [np.median(librosa.feature.spectral_centroid(y=x, sr=SR)[0][librosa.feature.rms(y=x)[0] > 0.02])
            for x in (a, d)]
    assert 0.7 < cent[1] / cent[0] < 0.95  # the envelope moved down with the formants
    env = [librosa.feature.rms(y=x)[0] for x in (a, d)]
    assert np.corrcoef(*env)[0, 1] > 0.9  # words and pauses where they were: the source's curves still fit


def test_deep_shards_copy_a_real_shard_as_its_own_kind(tmp_path):
    from perfcap.speech.evaluate import kind_of
    from perfcap.speech.train import group_of

    rows = [r for r in realdata.asterisk_rows("val")][:2]
    folder = tmp_path / "val"
    folder.mkdir()
    data.write_shard(folder / "shard_asterisk_0000.npz", [realdata.listed_utterance(r, random.Random(0)) for r in rows])
    n, seconds = realdata.deep_shards(folder, progress=False)
    assert n == 2 and seconds > 1
    src = data.load_split(tmp_path, "val", pattern="shard_asterisk_*.npz")
    deep = data.load_split(tmp_path, "val", pattern="shard_asteriskdeep_*.npz")
    for s, d in zip(src, deep):
        m = d["meta"]
        assert m["engine"] == "asterisk_deep" and m["text"] == s["meta"]["text"] and m["phones"] == s["meta"]["phones"]
        assert kind_of(m) == "real_processed" and group_of(m) == "real"  # trained as a real voice, reported apart
        lo, hi = realdata.DEEP_F0
        assert lo <= m["params"]["f0_factor"] <= hi
        assert len(d["audio"]) == len(s["audio"]) and np.array_equal(d["curves"], s["curves"])
        assert not np.array_equal(d["audio"], s["audio"])
    assert realdata.deep_shards(folder, progress=False) == (n, seconds)  # kept, not made again


def test_pocketsphinx_recordings_are_validation_only_and_aligned():
    rows = realdata.psx_rows("val")
    assert realdata.psx_rows("train") == [] and realdata.psx_rows("test") == []
    assert {r["speaker"] for r in rows} == {"austen-reader", "cards"} and len(rows) == 10
    row = next(r for r in rows if r["name"].endswith("0880"))
    assert row["text"] == "he was not an ill disposed young man"
    u = realdata.listed_utterance(row, random.Random(0))
    assert u.meta["engine"] == "librivox" and u.meta["real"] is True
    assert sum(p["symbol"] in ("p", "b", "m") for p in u.meta["phones"]) == 2  # disposed, man
    assert (realdata.bilabial_apertures(u.meta["phones"], u.curves.astype(np.float32)) < 0.02).all()
    cards = next(r for r in rows if r["name"] == "cards-005")
    assert cards["text"] == "eight of spades four of clubs seven of hearts" and cards["engine"] == "recording"
