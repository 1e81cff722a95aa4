import numpy as np
import pytest

from perfcap.errors import PerfcapError
from perfcap.face.labels import (IBUG68_FLIP, MP_TO_IBUG68, Labels, check_against_video, interocular,
                                 load_labels, save_labels)


def _lab(k=5, n=4):
    rng = np.random.default_rng(1)
    pts = rng.uniform(10, 200, (n, k, 2)).astype(np.float32)
    found = np.ones(n, bool)
    found[2] = False
    pts[2] = np.nan
    return Labels(np.arange(n) * 3 + 7, pts, found, np.linspace(0.5, 1, n), 360, 288, 24.0, {"x": 1})


@pytest.mark.parametrize("name", ["l.csv", "l.csv.gz", "l.json", "l.npz"])
def test_roundtrip(tmp_path, name):
    lab = _lab()
    save_labels(lab, tmp_path / name)
    back = load_labels(tmp_path / name)
    assert back.frames.tolist() == lab.frames.tolist()
    assert back.found.tolist() == lab.found.tolist()
    np.testing.assert_allclose(back.points[lab.found], lab.points[lab.found], atol=1e-3)
    assert np.isnan(back.points[~lab.found]).all()


def test_pts_folder_roundtrip(tmp_path):
    lab = _lab(k=68)
    save_labels(lab, tmp_path / "pts")
    files = sorted((tmp_path / "pts").glob("*.pts"))
    assert len(files) == 3  # lost frame not written
    txt = files[0].read_text().splitlines()
    assert txt[:3] == ["version: 1", "n_points: 68", "{"] and txt[-1] == "}"
    # iBUG coordinates are 1-based
    assert float(txt[3].split()[0]) == pytest.approx(lab.points[0, 0, 0] + 1, abs=1e-3)
    back = load_labels(tmp_path / "pts")
    assert back.frames.tolist() == lab.frames[lab.found].tolist()
    np.testing.assert_allclose(back.points, lab.points[lab.found], atol=1e-3)
    one = load_labels(files[1])
    assert one.frames.tolist() == [int(lab.frames[1])]


def test_bad_label_files(tmp_path):
    p = tmp_path / "bad.csv"
    p.write_text("frame,x0,y0\n0,1,2\n1,abc,3\n")
    with pytest.raises(PerfcapError, match="line 3"):
        load_labels(p)
    p.write_text("x0,y0\n1,2\n")
    with pytest.raises(PerfcapError, match="frame"):
        load_labels(p)
    q = tmp_path / "bad_7.pts"
    q.write_text("version: 1\nn_points: 3\n{\n1 2\n3 4\n}\n")
    with pytest.raises(PerfcapError, match="says 3 points"):
        load_labels(q)
    with pytest.raises(PerfcapError, match="unknown label format"):
        load_labels(_touch(tmp_path / "x.txt"))


def _touch(p):
    p.write_text("")
    return p


def test_labels_must_match_video(labels, franck):
    from perfcap.face.video import video_info

    info = video_info(franck)
    check_against_video(labels, info.n_frames, info.width, info.height)  # the shipped labels fit
    with pytest.raises(PerfcapError, match="frames"):
        check_against_video(labels, 1000, info.width, info.height)
    with pytest.raises(PerfcapError, match="640x480"):
        check_against_video(labels, info.n_frames, 640, 480)
    off = Labels(labels.frames[:10], labels.points[:10] * 3 + 400, labels.found[:10])
    with pytest.raises(PerfcapError, match="outside"):
        check_against_video(off, info.n_frames, info.width, info.height)


def test_shipped_labels(labels):
    assert labels.points.shape == (4800, 68, 2) and labels.found.all()
    assert labels.meta["landmark_set"] == "ibug68"
    iod = interocular(labels.points)
    assert 60 < iod.mean() < 100
    # subject's right eye (iBUG 36-41) is on the image left of the left eye (42-47), jaw runs 0 -> 16
    p = labels.points
    assert (p[:, 36:42, 0].mean(1) < p[:, 42:48, 0].mean(1)).all()
    assert (p[:, 0, 0] < p[:, 16, 0]).all() and (p[:, 8, 1] > p[:, 30, 1]).all()
    assert len(set(MP_TO_IBUG68)) == 68 and sorted(IBUG68_FLIP) == list(range(68))
