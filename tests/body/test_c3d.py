"""Marker takes: real C3D (CMU 85_02, the C3D sample suite), units and axes, bad files, label mapping,
and npz / CSV / TRC round trips."""

from __future__ import annotations

import numpy as np
import pytest

from perfcap.body.c3d import MarkerTake, map_to_layout, read_markers, strip_prefix, write_markers
from perfcap.body.layout import read_layout
from perfcap.config import shared_path
from perfcap.errors import PerfcapError

CMU41 = set("LFHD RFHD LBHD RBHD C7 T10 CLAV STRN RBAC LSHO LUPA LELB LFRM LWRA LWRB LFIN RSHO RUPA RELB RFRM "
            "RWRA RWRB RFIN LFWT RFWT LBWT RBWT LTHI LKNE LSHN LANK LHEE LTOE LMT5 RTHI RKNE RSHN RANK RHEE RTOE "
            "RMT5".split())


@pytest.fixture(scope="module")
def cmu_path():
    return shared_path("data", "mocap", "real", "85_02.c3d")


@pytest.fixture(scope="module")
def cmu(cmu_path) -> MarkerTake:
    return read_markers(cmu_path)


def test_cmu_take_labels_rate_units_axes(cmu):
    assert set(cmu.names) == CMU41 and cmu.num_markers == 41  # 'Male:' prefixes stripped
    assert cmu.rate_hz == 120.0 and cmu.positions.shape == (810, 41, 3)
    assert not cmu.missing.any()  # gap-filled by the capture pipeline
    ix = {n: i for i, n in enumerate(cmu.names)}
    head = cmu.positions[:, [ix[n] for n in ("LFHD", "RFHD", "LBHD", "RBHD")], 1].mean(1)
    ankle = cmu.positions[:, [ix["LANK"], ix["RANK"]], 1].mean(1)
    # Y up and cm: the first frame stands upright, head markers well above the ankles (an adult's ~1.4 m).
    assert 120 < head[0] - ankle[0] < 170
    # cm: the head markers' spread is a head's size (~15 cm), not mm.
    d = np.linalg.norm(cmu.positions[:, ix["LFHD"]] - cmu.positions[:, ix["RFHD"]], axis=1)
    assert 10 < np.median(d) < 20
    # right-handed mapping: the left front head marker is on the actor's left of the right one when
    # looking forward (front head markers ahead of back ones).
    p = cmu.positions[0]
    fwd = (p[ix["LFHD"]] + p[ix["RFHD"]] - p[ix["LBHD"]] - p[ix["RBHD"]]) / 2
    left = p[ix["LFHD"]] - p[ix["RFHD"]]
    assert np.cross(left, [0, 1, 0]) @ fwd > 0


def test_z_up_option(cmu_path, cmu):
    raw = read_markers(cmu_path, up="y")  # keep the file's axes: Z is up there
    np.testing.assert_allclose(raw.positions[..., 2], cmu.positions[..., 1], atol=1e-9)
    np.testing.assert_allclose(raw.positions[..., 1], -cmu.positions[..., 2], atol=1e-9)


def test_truncated_c3d_is_refused(cmu_path, tmp_path):
    data = cmu_path.read_bytes()
    for n in (len(data) // 2, 5000, 100):
        bad = tmp_path / f"cut{n}.c3d"
        bad.write_bytes(data[:n])
        with pytest.raises(PerfcapError, match=str(bad.name)):
            read_markers(bad)


def test_non_c3d_file_is_refused(tmp_path):
    bad = tmp_path / "notes.c3d"
    bad.write_text("this is not a C3D file\n" * 40)
    with pytest.raises(PerfcapError, match="not a C3D file"):
        read_markers(bad)
    with pytest.raises(PerfcapError, match="no such file"):
        read_markers(tmp_path / "absent.c3d")


def test_sample_suite_sgi_variant_read_by_fallback():
    suite = shared_path("data", "mocap", "c3d-test-suite", "Sample02")
    pc, sgi = read_markers(suite / "pc_real.c3d"), read_markers(suite / "sgi_real.c3d")  # ezc3d refuses SGI
    assert pc.names == sgi.names and pc.rate_hz == sgi.rate_hz == 50.0
    np.testing.assert_allclose(pc.positions, sgi.positions, atol=1e-3)
    np.testing.assert_array_equal(pc.missing, sgi.missing)
    assert pc.missing.any()  # residual < 0 samples flagged, positions zeroed
    assert np.all(pc.positions[pc.missing] == 0)


def test_strip_prefix():
    assert strip_prefix("Daniel:LFHD") == "LFHD" and strip_prefix("LFHD") == "LFHD"
    assert strip_prefix(" a:b:RTOE ") == "RTOE"


def test_map_to_layout_prefixes_case_unknown_and_absent():
    layout = read_layout()
    f = 3
    names = ["Daniel:lfhd", "Daniel:RFHD", "Daniel:NOSE", "Daniel:C7"]
    pos = np.arange(f * 4 * 3, dtype=float).reshape(f, 4, 3)
    miss = np.zeros((f, 4), bool)
    miss[1, 3] = True
    take = MarkerTake(names, pos, miss, 120.0)  # prefixes left on: map_to_layout strips them too
    p, m = map_to_layout(take, layout)
    assert p.shape == (f, layout.num_markers, 3) and m.shape == (f, layout.num_markers)
    i = layout.index
    np.testing.assert_array_equal(p[:, i("LFHD")], pos[:, 0])
    np.testing.assert_array_equal(p[:, i("C7")], pos[:, 3])
    assert m[1, i("C7")] and not m[0, i("C7")]
    assert m[:, i("LTOE")].all()  # in the layout, not in the take
    assert (~m).sum() == 3 * f - 1


def test_map_to_layout_no_match():
    take = MarkerTake(["A", "B"], np.zeros((2, 2, 3)), np.zeros((2, 2), bool), 60.0)
    with pytest.raises(PerfcapError, match="no marker label matches.*A, B"):
        map_to_layout(take, read_layout())


@pytest.mark.parametrize("suffix", [".npz", ".csv", ".trc"])
def test_round_trip(cmu, tmp_path, suffix):
    sl = MarkerTake(cmu.names, cmu.positions[:40].copy(), cmu.missing[:40].copy(), cmu.rate_hz)
    sl.missing[3, 5] = sl.missing[7, 0] = True
    sl.positions[sl.missing] = 0.0
    out = write_markers(tmp_path / f"take{suffix}", sl)
    back = read_markers(out)
    assert back.names == sl.names and back.rate_hz == pytest.approx(sl.rate_hz, rel=1e-6)
    np.testing.assert_array_equal(back.missing, sl.missing)
    np.testing.assert_allclose(back.positions, sl.positions, atol=1e-3)
    assert not list(tmp_path.glob(".*"))  # atomic: no temporary left behind


def test_write_refuses_input(cmu, tmp_path):
    p = write_markers(tmp_path / "a.npz", cmu)
    with pytest.raises(PerfcapError, match="input"):
        write_markers(p, cmu, inputs=(p,))


def test_whole_c3d_sample_suite_reads():
    """Every file of the C3D sample suite is read by ezc3d or the c3d fallback (SGI/MIPS included)."""
    files = sorted(shared_path("data", "mocap", "c3d-test-suite").rglob("*.c3d"))
    assert len(files) >= 20
    for f in files:
        t = read_markers(f)
        assert t.positions.shape == (t.num_frames, t.num_markers, 3) and t.rate_hz > 0, f
        assert np.all(np.isfinite(t.positions)), f


def test_real_gaps_are_flagged_missing():
    t = read_markers(shared_path("data", "mocap", "real", "kinematics_basket_sprint.c3d"))
    assert t.num_markers == 26 and t.rate_hz == 120.0
    assert t.missing.mean() == pytest.approx(0.388, abs=0.005)  # the README's 38.8 %
    assert np.all(t.positions[t.missing] == 0)


@pytest.mark.parametrize("up", ["x", "y", "z"])
def test_up_axis_mappings_are_rotations(up):
    from perfcap.body.c3d import from_y_up, to_y_up
    e = np.eye(3)
    m = to_y_up(e, up)  # rows: images of the file's X, Y, Z axes
    assert np.allclose(m @ m.T, np.eye(3)) and np.isclose(np.linalg.det(m), 1.0)
    assert np.allclose(m["xyz".index(up)], [0, 1, 0])  # the file's up axis becomes +Y
    np.testing.assert_allclose(from_y_up(to_y_up(e * 3.0, up), up), e * 3.0)


def _own_layout(take):
    """A stand-in layout of a take's own labels (what matching needs: names and their count)."""
    import types

    names = list(dict.fromkeys(strip_prefix(n).upper() for n in take.names if strip_prefix(n)))
    return types.SimpleNamespace(names=names, num_markers=len(names))


def test_streamed_c3d_reads_what_the_whole_file_reader_reads():
    """C3dFrames (what `body solve` streams an hours-long take from) against ezc3d / c3d through
    read_c3d, on every real capture and sample-suite file with labels: Intel and MIPS, float and integer."""
    from perfcap.body.c3d import C3dFrames, read_c3d, take_frames

    files = sorted(shared_path("data", "mocap").rglob("*.c3d"))
    streamed = 0
    for f in files:
        try:
            ref = read_c3d(f)
        except PerfcapError:
            continue  # refused by both: the fuzz suite's table
        lay = _own_layout(ref)
        if not lay.names:
            continue
        frames = C3dFrames.open(f, lay)
        if frames is None:  # DEC floats: only the libraries read them, so the file is read whole
            assert "dec" in f.name.lower() or f.name.lower().startswith("eb015v"), f
            assert type(take_frames(f, lay)[0]).__name__ == "TakeFrames"
            continue
        rp, rm = map_to_layout(ref, lay)
        p, m = frames.read(0, len(frames))
        assert frames.rate_hz == pytest.approx(ref.rate_hz) and np.array_equal(m, rm), f
        np.testing.assert_allclose(p, rp, atol=1e-3, err_msg=str(f))
        a, b = len(frames) // 3, len(frames) // 3 + 7
        assert np.array_equal(frames.read(a, b)[0], p[a:b])
        streamed += 1
    assert streamed >= 20


def test_solving_a_streamed_c3d_equals_solving_it_whole(tmp_path):
    from perfcap.body.c3d import take_frames
    from perfcap.body.solve import SolveConfig, load_solver, solve

    s = load_solver()
    path = shared_path("data", "mocap", "real", "85_02.c3d")
    cfg = SolveConfig(precision="fp32")
    frames, rate = take_frames(path, s.layout)
    whole, _ = take_frames(path, s.layout, whole=True)
    assert type(frames).__name__ == "C3dFrames"
    a = solve(s, frames, None, rate, cfg, out=tmp_path / "a.bvh", keep=False)
    b = solve(s, *whole.read(0, len(whole)), rate, cfg, out=tmp_path / "b.bvh")
    assert (tmp_path / "a.bvh").read_text() == (tmp_path / "b.bvh").read_text()
    assert a.summary()["marker_error_mm"] == b.summary()["marker_error_mm"]
