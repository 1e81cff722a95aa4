"""``perfcap speech finetune`` end to end on real recordings (FSDD) and espeak-ng lines, and the mismatch test."""

import csv
import json

import numpy as np
import pytest
import soundfile as sf
import torch

from perfcap.cli.main import main
from perfcap.speech import audio, finetune, phonemes

# FSDD recordings whose right transcript scores well clear of the threshold (measured), three digits
FSDD = ("recordings/1_george_10.wav", "recordings/8_theo_3.wav", "recordings/7_jackson_37.wav")
SENTENCES = ("Bob might bump a purple map, but he will not stop.", "Please call Stella and ask her to bring these things.")
WRONG_AUDIO = "Some people have five dogs and a big red house near the sea."
WRONG_TEXT = "Thank you for the lovely flowers you sent yesterday morning."


def _tts(text: str, voice: str = "en-us") -> np.ndarray:
    a, sr, _ = phonemes.espeak_synth(text, voice)
    return audio.resample(a, sr)


@pytest.fixture(scope="module")
def fsdd_rows(shared):
    d = shared / "data" / "speech" / "fsdd"
    with open(d / "transcripts.tsv") as f:
        return d, {r["file"]: r["text"] for r in csv.DictReader(f, delimiter="\t")}


@pytest.fixture(scope="module")
def lines_dir(tmp_path_factory, fsdd_rows):
    """3 FSDD lines, 2 espeak-ng lines, one with a wrong transcript, one without, one unreadable."""
    d = tmp_path_factory.mktemp("lines")
    root, text = fsdd_rows
    for f in FSDD:
        name = f.split("/")[-1]
        (d / name).write_bytes((root / f).read_bytes())  # 8 kHz WAV as recorded
        (d / name).with_suffix(".txt").write_text(text[f] + "\n")
    for i, (s, v) in enumerate(zip(SENTENCES, ("en-us", "en-us+f3"))):
        sf.write(str(d / f"tts_{i}.wav"), _tts(s, v), 16000)
        (d / f"tts_{i}.txt").write_text(s)
    sf.write(str(d / "wrong.wav"), _tts(WRONG_AUDIO, "en+m3"), 16000)
    (d / "wrong.txt").write_text(WRONG_TEXT)
    (d / "untranscribed.wav").write_bytes((root / "recordings/0_george_0.wav").read_bytes())
    (d / "broken.wav").write_bytes(b"RIFF not really a wave file at all" * 10)
    (d / "broken.txt").write_text("zero")
    return d


def test_transcript_matches_right_and_wrong():
    a = _tts(WRONG_AUDIO, "en-us+f3")
    ok, score = finetune.transcript_matches(a, WRONG_AUDIO, "en")
    bad, bad_score = finetune.transcript_matches(a, WRONG_TEXT, "en")
    assert ok and score >= finetune.MATCH_THRESHOLD
    assert not bad and bad_score < finetune.MATCH_THRESHOLD < score


def test_transcript_matches_real_digit(fsdd_rows):
    root, text = fsdd_rows
    a = audio.load(root / FSDD[0])  # "one"
    assert finetune.transcript_matches(a, "one")[0]
    # a clearly different word; one short word against another is the weak case (rates in docs/speech.md)
    assert not finetune.transcript_matches(a, "zero")[0]


def test_find_lines_and_split(lines_dir):
    found = dict((p.name, t) for p, t in finetune.find_lines(lines_dir))
    assert found["untranscribed.wav"] is None and found["tts_0.wav"].name == "tts_0.txt"
    assert len(found) == 8
    utts = [{"meta": {"file": f"/x/line_{i}.wav"}} for i in range(200)]
    tr, va = finetune.split_lines(utts)
    names = lambda us: {u["meta"]["file"] for u in us}  # noqa: E731
    assert 10 <= len(va) <= 30 and len(tr) + len(va) == 200 and not names(tr) & names(va)
    # a line's side depends on its name only: more lines do not move a validation line into training
    assert names(finetune.split_lines(utts[:100])[1]) == names(va) & names(utts[:100])
    assert len(finetune.split_lines(utts[:3])[1]) >= 1 and len(finetune.split_lines(utts[:1])[1]) == 1


def test_finetune_cli_end_to_end(tmp_path, lines_dir, capsys, monkeypatch):
    out = tmp_path / "runs" / "mine"
    args = ["speech", "finetune", "--lines", str(lines_dir), "-o", str(out), "--steps", "4", "--batch", "4"]
    assert main(args) == 0
    err = capsys.readouterr().err
    warned = {ln.split(": ")[2] for ln in err.splitlines() if ln.startswith("perfcap: warning: ")}
    assert {str(lines_dir / n) for n in ("wrong.wav", "untranscribed.wav", "broken.wav")} == warned, err
    assert "does not match" in err and "no transcript" in err and "Traceback" not in err
    rep = json.loads((out / "lines.json").read_text())
    assert sorted(r["file"].split("/")[-1] for r in rep["refused"]) == ["broken.wav", "untranscribed.wav",
                                                                       "wrong.wav"]
    assert len(rep["accepted"]) == 5 and sum(r["split"] == "val" for r in rep["accepted"]) >= 1
    assert 0 < rep["hours"]["accepted"] < 0.01 and rep["step"] == 4

    from perfcap.speech.model import load
    m, extra = load(out / "model.pt")
    base, _ = finetune.load_base()
    assert extra["step"] == 4 and m.cfg == base.cfg  # the base model's config ...
    assert torch.equal(m.mean, base.mean) and torch.equal(m.std, base.std)  # ... and normalisation kept
    assert not all(torch.equal(a, b) for a, b in zip(m.state_dict().values(), base.state_dict().values()))

    x = tmp_path / "x.json"
    assert main(["speech", "animate", str(lines_dir / "tts_0.wav"), "--model", str(out / "model.pt"),
                 "-o", str(x)]) == 0
    d = json.loads(x.read_text())
    assert d["metadata"]["source"] == "unet" and len(d["curves"]["jawOpen"]) > 50

    # resume: continues from the checkpoint to step 6, the prepared lines reused (nothing aligned again)
    def no_align(*a, **k):
        raise AssertionError("line prepared again")

    monkeypatch.setattr(finetune, "line_utterance", no_align)
    assert main(args[:-4] + ["--steps", "6", "--batch", "4", "--resume"]) == 0
    assert torch.load(out / "ckpt.pt", weights_only=False)["step"] == 6
    assert json.loads((out / "lines.json").read_text())["step"] == 6
    assert load(out / "model.pt")[0] is not None


def test_finetune_no_usable_line(tmp_path, fsdd_rows):
    root, _ = fsdd_rows
    (tmp_path / "a.wav").write_bytes((root / FSDD[0]).read_bytes())
    assert main(["speech", "finetune", "--lines", str(tmp_path), "-o", str(tmp_path / "run")]) == 2
    assert main(["speech", "finetune", "--lines", str(tmp_path / "nope"), "-o", str(tmp_path / "r")]) == 2
    assert main(["speech", "finetune", "--lines", str(tmp_path), "-o", str(tmp_path / "r2"), "--resume"]) == 2
