"""The default layout: it loads, sits anatomically on a standing Bandai pose, and its rigid-segment pair
distances agree with the real CMU capture 85_02 within 10 % (the layout-check command); bad layouts fail
with a clear message."""

from __future__ import annotations

import json

import numpy as np
import pytest

from perfcap.anim.bvh import read_bvh
from perfcap.anim.skeleton import fk
from perfcap.body import layout_check as lc
from perfcap.body.layout import DEFAULT_LAYOUT, layout_from_dict, read_layout
from perfcap.cli.main import main
from perfcap.config import shared_path
from perfcap.errors import PerfcapError


@pytest.fixture(scope="module")
def default_layout():
    return read_layout()


def test_default_layout_loads(default_layout):
    assert default_layout.num_markers == 41
    assert set(default_layout.names) == {m for ms in lc.SEGMENTS.values() for m in ms}
    np.testing.assert_allclose(default_layout.weights.sum(1), 1.0)
    assert all(default_layout.descriptions)


def test_default_layout_is_anatomical(default_layout):
    b = read_bvh(shared_path("data", "mocap", "bandai-namco", "dataset-1", "dataset-1_bow_normal_001.bvh.gz"))
    lr, lp = b.local_pose()
    gr, gp = fk(lr[:1], lp[:1], b.skeleton.parents)
    lay = default_layout.for_skeleton(b.skeleton.names)
    x = lc.skin(gr, gp, lay)[0]
    j = {n: gp[0, i] for i, n in enumerate(b.skeleton.names)}
    m = {n: x[i] for i, n in enumerate(lay.names)}
    left = j["UpperLeg_L"] - j["UpperLeg_R"]
    left[1] = 0
    left /= np.linalg.norm(left)
    fwd = np.cross(left, [0, 1, 0])
    for n in ("LFHD", "RFHD", "LBHD", "RBHD"):
        assert m[n][1] > j["Head"][1] + 4  # headband above the skull base
    assert (m["LFHD"] - m["LBHD"]) @ fwd > 8
    for s, sg in (("L", 1), ("R", -1)):
        S = "_" + s
        assert sg * (m[s + "KNE"] - j["LowerLeg" + S]) @ left > 3  # lateral knee
        assert sg * (m[s + "ANK"] - j["Foot" + S]) @ left > 2  # lateral malleolus
        assert (m[s + "HEE"] - j["Foot" + S]) @ fwd < -3 and m[s + "HEE"][1] < j["Foot" + S][1]  # behind, below
        assert (m[s + "TOE"] - j["Foot" + S]) @ fwd > 8  # on the forefoot
        assert m[s + "TOE"][1] > j["Toes" + S][1]  # on top of it
        assert m[s + "SHO"][1] > j["UpperArm" + S][1]  # top of the shoulder
        wrist = np.linalg.norm(m[s + "WRA"] - m[s + "WRB"])
        assert 10 < wrist < 18 and np.linalg.norm((m[s + "WRA"] + m[s + "WRB"]) / 2 - j["Hand" + S]) < 4
    assert (m["CLAV"] - j["Chest"]) @ fwd > 4 and (m["C7"] - j["Chest"]) @ fwd < -4
    assert (m["LFWT"] - m["LBWT"]) @ fwd > 10


def test_default_layout_passes_pair_check_on_cmu(capsys):
    rc = main(["body", "layout-check", "--real", str(shared_path("data", "mocap", "real", "85_02.c3d")),
               "--frame-step", "2"])
    out = capsys.readouterr().out
    assert "85_02.c3d: 64/64 pairs within 10%" in out, out
    assert rc == 0


def test_marker_stature_of_real_captures():
    layout = read_layout()
    s = [lc.real_stats(shared_path(*p.split("/")), layout).stature_cm for p in lc.REAL_TAKES]
    assert 140 < s[0] < 170 and 150 < s[1] < 180


def test_layout_with_unknown_joint_is_refused(tmp_path):
    doc = json.loads(DEFAULT_LAYOUT.read_text())
    doc["markers"][3]["skin"][0]["joint"] = "Tail"
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    with pytest.raises(PerfcapError, match=r"bad.json: marker 3 \(RBHD\): unknown joint 'Tail'"):
        read_layout(bad)
    with pytest.raises(PerfcapError, match="unknown joint"):
        layout_from_dict(doc, "x")
    assert main(["body", "layout-check", "--layout", str(bad), "--real", "x.c3d"]) == 2  # one clear message
