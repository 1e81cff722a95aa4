"""BVH reading and writing: real Bandai takes (.bvh and .bvh.gz), round trips, a hand-made file with mixed
rotation orders and 3-channel joints checked against a hand computation, and clear errors on bad files."""

from __future__ import annotations

import gzip
import re
from pathlib import Path

import numpy as np
import pytest

from perfcap.anim import rotations as R
from perfcap.anim.bvh import Bvh, pose_to_channels, read_bvh, write_bvh
from perfcap.anim.skeleton import fk
from perfcap.config import shared_path
from perfcap.errors import PerfcapError

BANDAI_JOINTS = [
    "joint_Root", "Hips", "Spine", "Chest", "Neck", "Head", "Shoulder_L", "UpperArm_L", "LowerArm_L", "Hand_L",
    "Shoulder_R", "UpperArm_R", "LowerArm_R", "Hand_R", "UpperLeg_L", "LowerLeg_L", "Foot_L", "Toes_L",
    "UpperLeg_R", "LowerLeg_R", "Foot_R", "Toes_R",
]


@pytest.fixture(scope="module")
def take_gz() -> Path:
    return shared_path("data", "mocap", "bandai-namco", "dataset-1", "dataset-1_walk_normal_001.bvh.gz")


@pytest.fixture(scope="module")
def take2_gz() -> Path:
    return shared_path("data", "mocap", "bandai-namco", "dataset-2", "dataset-2_walk_normal_001.bvh.gz")


# ---------------------------------------------------------------- real data

def test_read_real_bandai_take_gz_and_plain(take_gz, tmp_path):
    bvh = read_bvh(take_gz)
    skel = bvh.skeleton
    assert skel.names == BANDAI_JOINTS
    assert all(ch == ["Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation"]
               for ch in bvh.joint_channels)
    assert bvh.motion.shape == (bvh.num_frames, 6 * len(BANDAI_JOINTS)) and bvh.num_frames > 30
    assert bvh.fps == pytest.approx(30.0, rel=1e-4)
    assert skel.parents[0] == -1 and skel.names[skel.parents[skel.index("Hand_L")]] == "LowerArm_L"
    assert set(skel.end_sites) == {skel.index(n) for n in ("Head", "Hand_L", "Hand_R", "Toes_L", "Toes_R")}
    # the same file uncompressed reads to the same thing
    plain = tmp_path / "take.bvh"
    plain.write_bytes(gzip.decompress(take_gz.read_bytes()))
    bvh2 = read_bvh(plain)
    np.testing.assert_array_equal(bvh2.motion, bvh.motion)
    np.testing.assert_array_equal(bvh2.skeleton.offsets, skel.offsets)
    # quaternions and matrices agree
    rot, pos = bvh.local_pose()
    q, pos_q = bvh.local_quats()
    assert rot.shape == (bvh.num_frames, 22, 3, 3) and q.shape == (bvh.num_frames, 22, 4)
    np.testing.assert_allclose(R.quat_to_mat(q), rot, atol=1e-12)
    np.testing.assert_array_equal(pos_q, pos)
    np.testing.assert_allclose(pos[:, 1], bvh.motion[:, 6:9])  # 6-channel joints: positions from the channels


def test_read_dataset_2_take(take2_gz):
    bvh = read_bvh(take2_gz)
    assert bvh.skeleton.names == BANDAI_JOINTS and bvh.num_frames > 30


@pytest.mark.parametrize("suffix", [".bvh", ".bvh.gz"])
def test_write_read_round_trip_real_take(take_gz, tmp_path, suffix):
    bvh = read_bvh(take_gz)
    out = tmp_path / f"out{suffix}"
    write_bvh(out, bvh)
    if suffix.endswith(".gz"):
        assert out.read_bytes()[:2] == b"\x1f\x8b"
    back = read_bvh(out)
    assert back.skeleton.names == bvh.skeleton.names
    np.testing.assert_array_equal(back.skeleton.parents, bvh.skeleton.parents)
    np.testing.assert_allclose(back.skeleton.offsets, bvh.skeleton.offsets, atol=1e-6)
    assert back.joint_channels == bvh.joint_channels
    assert back.frame_time_s == pytest.approx(bvh.frame_time_s, abs=1e-8)
    np.testing.assert_allclose(back.motion, bvh.motion, atol=1e-4, rtol=0)
    assert sorted(back.skeleton.end_sites) == sorted(bvh.skeleton.end_sites)


def test_pose_to_channels_reproduces_the_pose(take_gz):
    bvh = read_bvh(take_gz)
    rot, pos = bvh.local_pose()
    motion = pose_to_channels(bvh, rot, pos)
    again = Bvh(bvh.skeleton, bvh.joint_channels, motion, bvh.frame_time_s)
    rot2, pos2 = again.local_pose()
    np.testing.assert_allclose(rot2, rot, atol=1e-9)  # angles may differ by 2 pi, rotations do not
    np.testing.assert_allclose(pos2, pos, atol=1e-9)


def test_write_refuses_to_overwrite_input(take_gz, tmp_path):
    bvh = read_bvh(take_gz)
    src = tmp_path / "in.bvh"
    write_bvh(src, bvh)
    before = src.read_bytes()
    with pytest.raises(PerfcapError, match="refusing to write over the input"):
        write_bvh(src, bvh, inputs=(src,))
    assert src.read_bytes() == before


# ---------------------------------------------------------------- a hand-made file

HAND_BVH = """HIERARCHY
ROOT root
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Xrotation Yrotation Zrotation
  JOINT a
  {
    OFFSET 0 10 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    JOINT b
    {
      OFFSET 0 0 5
      CHANNELS 3 Yrotation Xrotation Zrotation
      End Site
      {
        OFFSET 2 0 0
      }
    }
  }
  JOINT c
  {
    OFFSET 3 0 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 -4 0
    }
  }
}
MOTION
Frames: 3
Frame Time: 0.04
1 2 3 0 0 0 0 0 0 0 0 0 0 0 0
1 2 3 90 0 0 90 0 0 90 90 0 0 90 0
1 2 3 90 90 0 0 0 0 0 0 0 0 0 0
"""


def _hand_positions(bvh: Bvh) -> np.ndarray:
    """Global positions ``[frames, 6, 3]`` of root, a, b, end of b, c, end of c."""
    rot, pos = bvh.local_pose()
    g_rot, g_pos = fk(rot, pos, bvh.skeleton.parents)
    ends = {j: g_pos[:, j] + (g_rot[:, j] @ e)  for j, e in bvh.skeleton.end_sites.items()}
    return np.stack([g_pos[:, 0], g_pos[:, 1], g_pos[:, 2], ends[2], g_pos[:, 3], ends[3]], axis=1)


def test_hand_made_bvh_structure(tmp_path):
    p = tmp_path / "hand.bvh"
    p.write_text(HAND_BVH)
    bvh = read_bvh(p)
    skel = bvh.skeleton
    assert skel.names == ["root", "a", "b", "c"]
    np.testing.assert_array_equal(skel.parents, [-1, 0, 1, 0])
    np.testing.assert_array_equal(skel.offsets, [[0, 0, 0], [0, 10, 0], [0, 0, 5], [3, 0, 0]])
    assert set(skel.end_sites) == {2, 3}
    np.testing.assert_array_equal(skel.end_sites[2], [2, 0, 0])
    np.testing.assert_array_equal(skel.end_sites[3], [0, -4, 0])
    assert [len(c) for c in bvh.joint_channels] == [6, 3, 3, 3]
    assert bvh.num_frames == 3 and bvh.frame_time_s == pytest.approx(0.04)
    _, pos = bvh.local_pose()
    np.testing.assert_array_equal(pos[:, 1], np.tile([0, 10, 0], (3, 1)))  # 3-channel joints keep the offset


def test_hand_made_bvh_fk_matches_hand_computation(tmp_path):
    p = tmp_path / "hand.bvh"
    p.write_text(HAND_BVH)
    got = _hand_positions(read_bvh(p))
    # rows: root, a, b, end(b), c, end(c). Rx90: y->z, z->-y; Ry90: z->x, x->-z; Rz90: x->y, y->-x.
    expected = np.array([
        # rest pose, root translated
        [[1, 2, 3], [1, 12, 3], [1, 12, 8], [3, 12, 8], [4, 2, 3], [4, -2, 3]],
        # root X 90 (XYZ); a Z 90 (ZXY); b Y 90 then X 90 (YXZ: R = Ry Rx); c X 90 (ZXY)
        [[1, 2, 3], [1, 2, 13], [1, -3, 13], [1, -1, 13], [4, 2, 3], [4, 6, 3]],
        # root X 90, Y 90 (XYZ: R = Rx Ry); a, b, c at rest
        [[1, 2, 3], [1, 2, 13], [6, 2, 13], [6, 4, 13], [1, 5, 3], [1, 5, -1]],
    ], dtype=float)
    np.testing.assert_allclose(got, expected, atol=1e-9)


def test_hand_made_bvh_round_trip(tmp_path):
    p = tmp_path / "hand.bvh"
    p.write_text(HAND_BVH)
    bvh = read_bvh(p)
    out = write_bvh(tmp_path / "again.bvh.gz", bvh)
    back = read_bvh(out)
    assert back.joint_channels == bvh.joint_channels
    np.testing.assert_allclose(back.motion, bvh.motion, atol=1e-4)
    np.testing.assert_allclose(_hand_positions(back), _hand_positions(bvh), atol=1e-4)


# ---------------------------------------------------------------- bad files

def _replace_line(text: str, line: int, new: str) -> str:
    lines = text.split("\n")
    lines[line - 1] = new
    return "\n".join(lines)


BAD_CASES = {
    # name: (file text, line the message must name, words the message must hold)
    "bad channel": (_replace_line(HAND_BVH, 9, "    CHANNELS 3 Zrotation Wrotation Yrotation"), 9, "channel"),
    "two rotations": (_replace_line(HAND_BVH, 9, "    CHANNELS 2 Zrotation Xrotation"), 9, "rotation"),
    "short offset": (_replace_line(HAND_BVH, 8, "    OFFSET 0 10"), 8, "3 numbers"),
    "text offset": (_replace_line(HAND_BVH, 8, "    OFFSET 0 ten 0"), 8, "3 numbers"),
    "nan offset": (_replace_line(HAND_BVH, 8, "    OFFSET 0 nan 0"), 8, "non-finite"),
    "stray token": (_replace_line(HAND_BVH, 7, "  {  Bogus"), 7, "unexpected token"),
    "no end brace": (_replace_line(HAND_BVH, 29, ""), 30, "not closed"),
    "extra brace": (_replace_line(HAND_BVH, 28, "  }\n  }"), 30, "unbalanced"),
    "no frames": (_replace_line(HAND_BVH, 31, "Frames 3"), 31, "Frames"),
    "bad frame time": (_replace_line(HAND_BVH, 32, "Frame Time: 0"), 32, "frame time"),
    "nan channel": (_replace_line(HAND_BVH, 34, "1 2 3 90 0 nan 90 0 0 90 90 0 0 90 0"), 34, "nan"),
    "inf channel": (_replace_line(HAND_BVH, 35, "1 2 3 90 90 0 0 0 0 0 0 0 0 -inf 0"), 35, "inf"),
    "text channel": (_replace_line(HAND_BVH, 34, "1 2 3 90 0 0 90 x 0 90 90 0 0 90 0"), 34, "not a number"),
    "truncated motion": (HAND_BVH[:HAND_BVH.rindex("0 0 0 0 0 0\n")], 35, "truncated"),
    "missing frame": ("\n".join(HAND_BVH.split("\n")[:34]) + "\n", 31, "frames"),
    "short row": (_replace_line(HAND_BVH, 34, "1 2 3 90 0 0 90 0 0 90 90 0 0 90"), 34, "channels"),
    "truncated hierarchy": (HAND_BVH[:HAND_BVH.index("  JOINT c")], 19, "MOTION"),
    "not a bvh": ("hello world\nMOTION\n", 1, "HIERARCHY"),
    "empty": ("", 1, "MOTION"),
}


@pytest.mark.parametrize("case", list(BAD_CASES))
def test_bad_bvh_names_file_and_line(case, tmp_path):
    text, line, words = BAD_CASES[case]
    p = tmp_path / "bad_take.bvh"
    p.write_text(text)
    with pytest.raises(PerfcapError) as ei:
        read_bvh(p)
    msg = str(ei.value)
    assert str(p) in msg, msg
    m = re.search(r"line (\d+)", msg)
    assert m is not None, msg
    assert int(m.group(1)) == line, msg
    assert words.lower() in msg.lower(), msg


def test_bad_bvh_gz_is_read_with_the_same_checks(tmp_path):
    p = tmp_path / "bad.bvh.gz"
    p.write_bytes(gzip.compress(_replace_line(HAND_BVH, 34, "1 2 3 90 0 nan 90 0 0 90 90 0 0 90 0").encode()))
    with pytest.raises(PerfcapError, match=r"bad\.bvh\.gz: line 34"):
        read_bvh(p)


def test_truncated_gzip_and_missing_file(tmp_path, take_gz):
    p = tmp_path / "cut.bvh.gz"
    p.write_bytes(take_gz.read_bytes()[:2000])
    with pytest.raises(PerfcapError, match="cut.bvh.gz.*(truncated|corrupt)"):
        read_bvh(p)
    with pytest.raises(PerfcapError, match="no such file"):
        read_bvh(tmp_path / "nope.bvh")
    with pytest.raises(PerfcapError, match="folder"):
        read_bvh(tmp_path)


def test_rotation_before_position_channels_and_zyx_root(tmp_path):
    text = """HIERARCHY
ROOT hips
{
  OFFSET 0 0 0
  CHANNELS 6 Zrotation Yrotation Xrotation Xposition Yposition Zposition
  JOINT knee
  {
    OFFSET 0 -40 0
    CHANNELS 3 Xrotation Zrotation Yrotation
    End Site
    {
      OFFSET 0 -40 0
    }
  }
}
MOTION
Frames: 1
Frame Time: 0.0083333
30 -20 10 5 90 -7 45 0 0
"""
    p = tmp_path / "rot_first.bvh"
    p.write_text(text)
    bvh = read_bvh(p)
    rot, pos = bvh.local_pose()
    d = np.deg2rad
    r_root = R.euler_to_mat(d(np.array([30.0, -20, 10])), "ZYX")
    np.testing.assert_allclose(rot[0, 0], r_root, atol=1e-12)
    np.testing.assert_allclose(pos[0, 0], [5, 90, -7])
    g_rot, g_pos = fk(rot, pos, bvh.skeleton.parents)
    np.testing.assert_allclose(g_pos[0, 1], [5, 90, -7] + r_root @ [0, -40, 0], atol=1e-12)
    foot = g_pos[0, 1] + g_rot[0, 1] @ bvh.skeleton.end_sites[1]
    np.testing.assert_allclose(foot, g_pos[0, 1] + r_root @ R.euler_to_mat(d(np.array([45.0, 0, 0])), "XZY")
                               @ [0, -40, 0], atol=1e-12)
    back = read_bvh(write_bvh(tmp_path / "again.bvh", bvh))
    assert back.joint_channels == bvh.joint_channels
    np.testing.assert_allclose(back.motion, bvh.motion, atol=1e-4)
