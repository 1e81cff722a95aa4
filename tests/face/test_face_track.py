import json
import subprocess
import sys

import numpy as np
import pytest

from perfcap.cli.main import main
from perfcap.errors import PerfcapError
from perfcap.face.evaluate import metrics, nme, still_mask
from perfcap.face.labels import load_labels
from perfcap.face.train import time_split

from perfcap.config import REPO_ROOT

MODEL = REPO_ROOT / "models" / "face" / "franck.pt"


def test_split():
    assert time_split(4800) == {"train": (0, 3840), "val": (3840, 4320), "test": (4320, 4800)}


def test_shipped_model_is_small_and_loads():
    from perfcap.face.train import load_model

    assert MODEL.stat().st_size < 50e6
    m, pkg = load_model(MODEL)
    assert pkg["format"] == "perfcap-face-model" and m.cfg.n_points == 68
    assert pkg["meta"]["split"]["train"] == [0, 3840] or tuple(pkg["meta"]["split"]["train"]) == (0, 3840)


def test_tracks_test_split_frames(tracker, labels, franck):
    """Track 48 frames of the test split from a cold start (own face search on the first frame)."""
    from perfcap.face.track import filter_points
    from perfcap.face.video import iter_frames

    a = time_split(4800)["test"][0] + 200
    out = list(tracker.track_frames(iter_frames(franck, a, a + 48)))
    assert [o[0] for o in out] == list(range(a, a + 48))
    raw = np.stack([o[1] for o in out])  # none lost
    found = np.ones(len(raw), bool)
    e = nme(filter_points(raw, found, 24.0, 1.0), labels.points[a : a + 48])
    assert e.mean() < 0.04, e.mean()
    assert e.max() < 0.08


def test_track_cli_writes_csv_json_overlay(tmp_path, franck):
    out = tmp_path / "lm.csv"
    ov = tmp_path / "ov.mp4"
    rc = main(["face", "track", str(franck), "-o", str(out), "--start", "4400", "--max-frames", "24",
               "--overlay", str(ov), "--quiet"])
    assert rc == 0
    lab = load_labels(out)
    assert lab.frames.tolist() == list(range(4400, 4424)) and lab.found.all()
    js = json.loads(out.with_suffix(".json").read_text())
    assert js["format"] == "perfcap-face-landmarks" and js["n_points"] == 68 and len(js["frames"]) == 24
    np.testing.assert_allclose(np.array(js["frames"][3]["points"]), lab.points[3], atol=2e-3)
    from perfcap.face.video import video_info

    assert video_info(ov).n_frames == 24


def test_no_face_video_fails_clearly(noise_video, tmp_path, capsys):
    out = tmp_path / "noise.csv"
    rc = main(["face", "track", str(noise_video), "-o", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "no face found" in err
    lab = load_labels(out)  # every frame is marked lost, none invented
    assert not lab.found.any() and np.isnan(lab.points).all()


def test_bad_inputs_exit_nonzero(tmp_path, franck):
    bad = tmp_path / "corrupt.mp4"
    bad.write_bytes(b"not a video at all" * 100)
    r = subprocess.run([sys.executable, "-m", "perfcap", "face", "track", str(bad), "-o", str(tmp_path / "x.csv")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "perfcap: error:" in r.stderr and "Traceback" not in r.stderr
    assert main(["face", "track", str(franck), "-o", str(franck)]) == 2  # refuses to write over the input
    lab = tmp_path / "l.csv"
    lab.write_text("frame,x0,y0\n0,10,10\n9000,11,11\n")
    assert main(["face", "train", str(franck), "--labels", str(lab), "-o", str(tmp_path / "r")]) == 2
    assert main(["face", "track", str(franck), "-o", str(tmp_path / "y.csv"), "--model", str(lab)]) == 2


def test_metrics():
    gt = np.zeros((3, 68, 2))
    gt[:, 45, 0] = 100.0  # IOD 100 px
    pred = gt + np.array([1.0, 0.0])
    pred[2] = np.nan
    e = nme(pred, gt)
    assert e[0] == pytest.approx(0.01) and np.isnan(e[2])
    m = metrics(pred, gt)
    assert m["failure_rate"] == pytest.approx(1 / 3) and m["lost_rate"] == pytest.approx(1 / 3)
    walk = gt[None, 0].repeat(12, 0) + np.r_[np.zeros(6), np.arange(6) * 5.0][:, None, None]
    s = still_mask(walk)
    assert s[2:4].all() and not s[7:].any()


def test_labeller_missing_env_is_clear(tmp_path, monkeypatch, franck):
    monkeypatch.setenv("PERFCAP_LABELLER_PYTHON", str(tmp_path / "nope" / "python"))
    from perfcap.face.labeller import run_labeller

    with pytest.raises(PerfcapError, match="labeller environment not found"):
        run_labeller(franck)
