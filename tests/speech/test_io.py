import json
import subprocess
import sys

import numpy as np
import pytest
import soundfile as sf

from perfcap.anim import curves as cio
from perfcap.errors import PerfcapError
from perfcap.speech import audio, export, features, infer
from perfcap.speech.controls import CONTROLS, arkit_name


def test_curves_roundtrip(tmp_path):
    v = np.random.default_rng(0).random((50, len(CONTROLS)))
    c = cio.Curves(CONTROLS, v, 30.0)
    for fmt in ("json", "csv", "tsv"):
        p = cio.write(c, tmp_path / f"c.{fmt}")
        r = cio.read(p)
        assert r.names == CONTROLS and r.fps == pytest.approx(30.0, rel=1e-3)
        assert np.abs(r.values - v).max() < 1e-3
    (tmp_path / "bad.json").write_text("{nope")
    with pytest.raises(PerfcapError):
        cio.read(tmp_path / "bad.json")


def test_arkit_names_and_rhubarb(tmp_path):
    assert arkit_name("mouthSmile_L") == "mouthSmileLeft" and arkit_name("cheekPuff_R") == "cheekPuff"
    v = np.zeros((30, len(CONTROLS)))
    v[10:20, CONTROLS.index("jawOpen")] = 0.7
    c = cio.Curves(CONTROLS, v, 30.0)
    export.write(c, tmp_path / "a.json", names="arkit")
    d = json.loads((tmp_path / "a.json").read_text())
    assert "mouthSmileLeft" in d["names"] and "cheekPuff" in d["names"] and len(d["names"]) == len(CONTROLS) - 1
    assert d["metadata"]["mouthCues"][0]["value"] == "X"
    export.write(c, tmp_path / "a.tsv", "rhubarb-tsv")
    lines = [ln.split("\t") for ln in (tmp_path / "a.tsv").read_text().splitlines()]
    assert [x[1] for x in lines] == ["X", "D", "X"] and float(lines[1][0]) == pytest.approx(10 / 30, abs=0.01)
    export.write(c, tmp_path / "r.json", "rhubarb-json")
    r = json.loads((tmp_path / "r.json").read_text())
    assert r["mouthCues"][1] == {"start": 0.33, "end": 0.67, "value": "D"}


def test_audio_formats(tmp_path, en_line):
    a, _ = en_line
    for ext, sr in (("flac", 48000), ("ogg", 22050), ("wav", 8000)):
        p = tmp_path / f"x.{ext}"
        sf.write(str(p), audio.resample(a, 16000, sr), sr)
        b = audio.load(p)
        assert abs(len(b) - len(a)) < 200 and b.dtype == np.float32


def test_bad_audio_gives_clear_errors(tmp_path, wav_line, capsys):
    from perfcap.cli.main import main

    (tmp_path / "empty.wav").write_bytes(b"")
    (tmp_path / "text.wav").write_text("this is not audio at all\n" * 20)
    data = wav_line.read_bytes()
    (tmp_path / "cut.wav").write_bytes(data[: len(data) // 3])
    for name, msg in (("empty.wav", "empty"), ("text.wav", "not a readable audio"), ("cut.wav", "truncated"),
                      ("missing.wav", "no such file")):
        with pytest.raises(PerfcapError, match=msg):
            audio.load(tmp_path / name)
        assert main(["speech", "animate", str(tmp_path / name), "-o", str(tmp_path / "o.json")]) == 2
        err = capsys.readouterr().err
        assert err.startswith("perfcap: error:") and msg in err, err
    # one real process: exit status 2, the message, no traceback
    r = subprocess.run([sys.executable, "-m", "perfcap", "speech", "animate", str(tmp_path / "cut.wav"), "-o",
                        str(tmp_path / "o.json")], capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "truncated" in r.stderr, r.stderr
    assert not (tmp_path / "o.json").exists()


def test_features_shape_and_streaming():
    rng = np.random.default_rng(0)
    x = (rng.standard_normal(16000 * 65) * 0.05).astype(np.float32)  # longer than one 60 s chunk
    f = features.mfcc(x)
    assert f.shape == (len(x) // 160 + 1, 39)
    g = infer.features_streamed(x)
    assert g.shape == f.shape and np.abs(g - f).max() < 1e-3


def test_mel_filters_equal_librosa():
    import librosa

    ref = librosa.filters.mel(sr=16000, n_fft=512, n_mels=40, fmin=20, fmax=7600)
    assert np.abs(features.mel_filters() - ref).max() < 1e-6
