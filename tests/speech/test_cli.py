"""End to end through the CLI: animate (model and transcript), say, align, preview, errors."""

import json
import subprocess
import sys

import numpy as np
import pytest

from perfcap.anim import curves as cio
from perfcap.cli.main import main
from perfcap.speech.controls import lip_aperture


def run(*args):
    return subprocess.run([sys.executable, "-m", "perfcap", "speech", *map(str, args)], capture_output=True, text=True)


def test_animate_formats(tmp_path, wav_line):
    assert main(["speech", "animate", str(wav_line), "-o", str(tmp_path / "l.json"), "--fps", "24",
                 "--sharpen", "0.5", "--cues", str(tmp_path / "cues.tsv")]) == 0
    d = json.loads((tmp_path / "l.json").read_text())
    assert d["fps"] == 24 and "jawOpen" in d["names"] and d["metadata"]["mouthCues"]
    jaw = np.array(d["curves"]["jawOpen"])
    assert abs(len(jaw) / 24 - 3.2) < 1.0 and jaw.max() > 0.3 and 0 <= jaw.min()
    assert main(["speech", "animate", str(wav_line), "-o", str(tmp_path / "l.csv")]) == 0
    c = cio.read(tmp_path / "l.csv")
    assert c.fps == pytest.approx(30, rel=1e-3) and "mouthPressLeft" in c.names
    tsv = (tmp_path / "cues.tsv").read_text().splitlines()
    assert all(ln.split("\t")[1] in "ABCDEFGHX" for ln in tsv)


def test_animate_with_transcript_closes_on_bilabials(tmp_path, wav_line):
    out = tmp_path / "t.json"
    assert main(["speech", "animate", str(wav_line), "--transcript",
                 "Bob might bump a purple map, but he will not stop.", "-o", str(out), "--fps", "100",
                 "--names", "ict"]) == 0
    d = json.loads(out.read_text())
    c = cio.read(out)
    ap = lip_aperture(c.values)
    bil = [p for p in d["metadata"]["phones"] if p["symbol"] in ("p", "b", "m")]
    assert len(bil) >= 8
    assert np.mean([ap[int((p["start"] + p["end"]) * 50)] < 0.03 for p in bil]) > 0.8


def test_transcript_mismatch_and_bad_args(tmp_path, wav_line, capsys):
    for args, msg in (
        (["--transcript", "zebras quietly eat yellow lemons in Tokyo on weekends", "--lang", "es",
          "-o", tmp_path / "x.json"], "does not match"),
        (["-o", wav_line, "--format", "json"], "refusing to write over the input"),
        (["-o", tmp_path / "x.xyz"], "unknown output suffix '.xyz' (known: .json, .csv, .tsv"),
        (["-o", tmp_path / "x.txt"], "unknown output suffix '.txt'"),
        (["-o", tmp_path / "x.json", "--model", wav_line], "not a perfcap speech model"),
    ):
        assert main(["speech", "animate", str(wav_line), *map(str, args)]) == 2
        err = capsys.readouterr().err
        assert msg in err and "Traceback" not in err, err
    assert not (tmp_path / "x.json").exists() and not (tmp_path / "x.xyz").exists()


def test_silent_file_gives_still_animation(tmp_path):
    import soundfile as sf

    p = tmp_path / "silence.wav"
    sf.write(str(p), np.zeros(48000 * 2), 48000)
    assert main(["speech", "animate", str(p), "-o", str(tmp_path / "s.json")]) == 0
    c = cio.read(tmp_path / "s.json")
    assert len(c.values) == 60 and np.abs(c.values).max() < 0.01


def test_say_and_align(tmp_path):
    assert main(["speech", "say", "Mamá compra pan para Pepe.", "--voice", "es", "-o", str(tmp_path / "s.json"),
                 "--wav", str(tmp_path / "s.wav")]) == 0
    assert main(["speech", "align", str(tmp_path / "s.wav"), "--transcript", "Mamá compra pan para Pepe.",
                 "--lang", "es", "-o", str(tmp_path / "p.json")]) == 0
    phones = json.loads((tmp_path / "p.json").read_text())
    truth = json.loads((tmp_path / "s.json").read_text())["metadata"]["phones"]
    # DTW alignment of the same voice recovers the bilabial times within 40 ms
    for sym in ("m", "p"):
        t_al = sorted(p["start"] for p in phones if p["symbol"] == sym)
        t_tr = sorted(p["start"] for p in truth if p["symbol"] == sym)
        assert len(t_al) == len(t_tr) and np.abs(np.array(t_al) - np.array(t_tr)).max() < 0.04


def test_pocketsphinx_alignment_on_other_voice(tmp_path):
    from perfcap.speech import align, audio, phonemes

    a, sr, truth = phonemes.mbrola_synth("The quick brown fox jumps over the lazy dog.", "us2")
    ph = align.align(audio.resample(a, sr), "The quick brown fox jumps over the lazy dog.", "en")
    assert [p.symbol for p in ph if p.symbol != "sil"][:6] == ["ð", "ʌ", "k", "w", "ɪ", "k"]
    # word-initial b, f, dʒ, l, d: boundaries within 80 ms of the synthesizer's
    for sym in ("b", "f", "dʒ", "l", "d"):
        t = next(p.start for p in ph if p.symbol == sym)
        u = next(p.start for p in truth if p.symbol == sym)
        assert abs(t - u) < 0.08, (sym, t, u)


def test_preview_mp4(tmp_path, shared):
    import soundfile as sf

    from perfcap.speech import phonemes, audio

    a, sr, _ = phonemes.espeak_synth("Hi, Bob.", "en-us")
    p = tmp_path / "hi.wav"
    sf.write(str(p), audio.resample(a, sr), 16000)
    out = tmp_path / "hi.mp4"
    assert main(["speech", "preview", str(p), "-o", str(out), "--fps", "12", "--size", "160"]) == 0
    probe = subprocess.run(["ffprobe", "-v", "error", "-show_entries", "stream=codec_type", "-of", "csv=p=0",
                            str(out)], capture_output=True, text=True).stdout.split()
    assert sorted(probe) == ["audio", "video"]
