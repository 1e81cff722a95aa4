import numpy as np
import pytest

from perfcap.errors import PerfcapError
from perfcap.face.video import iter_frames, read_frames, video_info


def test_info(franck):
    info = video_info(franck)
    assert (info.n_frames, info.width, info.height) == (4800, 360, 288)
    assert info.fps == pytest.approx(24.0)


def test_seeking_is_frame_accurate(franck):
    """Reading from a later frame (keyframe seek + timestamps) gives the very frames a sequential decode
    gives at those indices, and consecutive frames differ (the index is not off by one)."""
    seq = {i: im for i, im in iter_frames(franck, 0, 130, seek=False)}
    for start in (1, 47, 100, 129):
        i, im = next(iter_frames(franck, start, start + 1))
        assert i == start
        assert np.array_equal(im, seq[start])
        assert not np.array_equal(im, seq[start - 1])
    idx, ims = read_frames(franck, [129, 3, 60])
    assert idx.tolist() == [3, 60, 129]
    assert all(np.array_equal(a, seq[i]) for a, i in zip(ims, idx))


def test_gray_and_step(franck):
    got = list(iter_frames(franck, 10, 20, step=4, gray=True))
    assert [i for i, _ in got] == [10, 14, 18]
    assert got[0][1].shape == (288, 360) and got[0][1].dtype == np.uint8


def test_bad_files(tmp_path, franck):
    with pytest.raises(PerfcapError, match="missing.mp4: no such file"):
        video_info(tmp_path / "missing.mp4")
    bad = tmp_path / "corrupt.mp4"
    bad.write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)) * 40)
    with pytest.raises(PerfcapError):
        list(iter_frames(bad))
    with pytest.raises(PerfcapError, match="decodable frames"):
        read_frames(franck, [4800])
