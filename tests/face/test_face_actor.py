"""``perfcap face fit-actor`` end to end on a short franck clip (labels given, so no mediapipe), the
``train(init=...)`` start, and the user errors (exit 2, one line, no traceback)."""

import json
import shutil

import numpy as np
import pytest
import torch

from perfcap.cli.main import main
from perfcap.config import REPO_ROOT
from perfcap.errors import PerfcapError
from perfcap.face.labels import Labels, save_labels
from perfcap.face.model import ModelConfig
from perfcap.face.train import TrainConfig, train

MODEL = REPO_ROOT / "models" / "face" / "franck.pt"
# error cases: should a guard fail, the run ends in seconds (and the test fails), not in minutes
QUICK = ["--steps", "2", "--batch", "8", "--threads", "1", "--quiet"]
N = 160  # frames: train 0-127, validation 128-143, test 144-159


@pytest.fixture(scope="module")
def clip(tmp_path_factory, franck, labels):
    """``(video, labels file)``: franck's first N frames re-encoded, and their labels."""
    from perfcap.face.video import VideoWriter, read_frames

    d = tmp_path_factory.mktemp("actor")
    _, ims = read_frames(franck, np.arange(N))
    video = d / "clip.mp4"
    with VideoWriter(video, 24, ims.shape[2], ims.shape[1]) as vw:
        for im in ims:
            vw.write(im)
    lab = save_labels(labels.subset(labels.frames < N), d / "clip_labels.npz")
    return video, lab


def run(argv, capsys):
    rc = main(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_fit_actor_end_to_end(tmp_path, clip, capsys):
    from perfcap.face.track import Tracker

    video, lab = clip
    out = tmp_path / "models" / "ann.pt"
    rep_path = tmp_path / "rep.json"
    rc, so, se = run(["face", "fit-actor", str(video), "-o", str(out), "--labels", str(lab), "--steps", "24",
                      "--batch", "32", "--threads", "1", "--quiet", "--report", str(rep_path)], capsys)
    assert rc == 0, se
    assert so.splitlines()[0].startswith("fitted ann.pt to clip.mp4: 160 frames labelled")
    assert "base franck.pt" in so and "tuned ann.pt" in so
    card = out.with_name("ann.card.md")
    assert out.is_file() and card.is_file()
    assert not out.with_name("ann_labels.npz").exists()  # labels were given: nothing to keep
    pkg = torch.load(out, weights_only=True)
    assert pkg["meta"]["init"] == "franck.pt" and pkg["step"] <= 24
    assert all(v.dtype == torch.float16 for v in pkg["model"].values() if v.is_floating_point())
    tr = Tracker(out)
    assert tr.model.cfg.n_points == 68

    rep = json.loads(rep_path.read_text())
    assert rep["steps"] == 24 and rep["labelled"] == N and rep["found"] == N
    assert rep["split"] == {"train": [0, 128], "val": [128, 144], "test": [144, 160]}
    for who in ("tuned", "base_scores"):
        for split in ("val", "test"):
            m = rep[who][split]
            assert m["frames"] == 16 and np.isfinite(m["nme"]), (who, split, m)
    # franck's own tracker on franck is near the labels (0.01); a short gentle fine-tune must stay near
    assert rep["base_scores"]["test"]["nme"] < 0.03
    assert rep["tuned"]["test"]["nme"] < 0.05
    text = card.read_text()
    assert "perfcap face fit-actor" in text and "--steps 24" in text and "--labels" in text
    assert f"{rep['tuned']['test']['nme']:.4f}" in text and f"{rep['base_scores']['test']['nme']:.4f}" in text
    assert "train frames 0–127, validation 128–143, test 144–159" in text


def _one_error(rc, so, se, match):
    assert rc == 2
    lines = se.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("perfcap: error:") and match in lines[0], se
    assert "Traceback" not in se


def test_fit_actor_missing_video(tmp_path, capsys):
    rc, so, se = run(["face", "fit-actor", str(tmp_path / "nope.mp4"), "-o", str(tmp_path / "a.pt"),
                      *QUICK], capsys)
    _one_error(rc, so, se, "no such file")


def test_fit_actor_refuses_output_over_input(tmp_path, clip, capsys):
    video, lab = clip
    before = video.read_bytes()
    rc, so, se = run(["face", "fit-actor", str(video), "-o", str(video), "--labels", str(lab), *QUICK], capsys)
    _one_error(rc, so, se, "refusing to write over the input file")
    assert video.read_bytes() == before
    # the base model is an input too: never replaced by its own fine-tune
    base = shutil.copy(MODEL, tmp_path / "base.pt")
    rc, so, se = run(["face", "fit-actor", str(video), "-o", str(base), "--base", str(base), "--labels", str(lab),
                      *QUICK], capsys)
    _one_error(rc, so, se, "refusing to write over the input file")


def test_fit_actor_refuses_other_point_count(tmp_path, clip, labels, capsys):
    video, _ = clip
    small = labels.subset(labels.frames < N)
    five = save_labels(Labels(small.frames, small.points[:, :5], small.found, None, small.width, small.height,
                              small.fps), tmp_path / "five.npz")
    out = tmp_path / "a.pt"
    rc, so, se = run(["face", "fit-actor", str(video), "-o", str(out), "--labels", str(five), *QUICK], capsys)
    _one_error(rc, so, se, "5 points per frame, the base model")
    assert not out.exists()


def test_fit_actor_refuses_unknown_suffix(tmp_path, clip, capsys):
    video, lab = clip
    rc, so, se = run(["face", "fit-actor", str(video), "-o", str(tmp_path / "a.onnx"), "--labels", str(lab),
                      *QUICK], capsys)
    _one_error(rc, so, se, "unknown output suffix")


def test_train_init_starts_from_the_model_and_checks_points(tmp_path, labels, franck):
    from perfcap.face.train import load_model

    small = labels.subset(labels.frames < 24)
    # a config that differs from franck's: init must replace it, not load into it
    cfg = TrainConfig(steps=1, batch=4, lr=1e-12, warmup=1, eval_every=1000, threads=1,
                      model=ModelConfig(widths=(8, 16, 16, 16), stem=8, hidden=32))
    train(franck, small, tmp_path / "run", cfg, progress=False, init=MODEL)
    st = torch.load(tmp_path / "run" / "ckpt.pt", weights_only=True)
    base, _ = load_model(MODEL)
    assert tuple(st["model_config"]["widths"]) == base.cfg.widths and st["model_config"]["hidden"] == base.cfg.hidden
    w = base.state_dict()["stem.0.weight"]
    assert torch.allclose(st["model"]["stem.0.weight"], w, atol=1e-6)  # lr 1e-12: one step moves nothing
    assert st["meta"]["init"] == "franck.pt"
    # an existing checkpoint still resumes first
    cfg.steps = 2
    s = train(franck, small, tmp_path / "run", cfg, progress=False, init=MODEL)
    assert s["steps"] == 2
    five = Labels(small.frames, small.points[:, :5], small.found, None, small.width, small.height, small.fps)
    with pytest.raises(PerfcapError, match="68 landmarks, the labels have 5"):
        train(franck, five, tmp_path / "run5", cfg, progress=False, init=MODEL)


def test_fit_actor_refuses_labels_that_miss_a_split(tmp_path, clip, labels, capsys):
    video, _ = clip
    part = save_labels(labels.subset(labels.frames < 130), tmp_path / "part.npz")  # nothing in 144-159
    rc, so, se = run(["face", "fit-actor", str(video), "-o", str(tmp_path / "a.pt"), "--labels", str(part),
                      *QUICK], capsys)
    _one_error(rc, so, se, "no labelled face in the test split (frames 144-159)")
