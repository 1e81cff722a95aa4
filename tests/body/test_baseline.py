"""The classic least-squares baseline on short real Bandai slices (../shared)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from perfcap.anim.bvh import read_bvh
from perfcap.anim.skeleton import fk
from perfcap.body import baseline as B
from perfcap.body.synth import lbs
from perfcap.errors import PerfcapError

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def take(bandai_takes, layout):
    """20 frames of a real take (kick: limbs far from the rest pose), its ground truth and clean markers."""
    path = next((p for p in bandai_takes if "kick" in p), bandai_takes[0])
    bvh = read_bvh(path)
    l_rot, l_pos = bvh.local_pose()
    sl = slice(40, 60)
    g_rot, g_pos = fk(l_rot[sl], l_pos[sl], bvh.skeleton.parents)
    lay = layout.for_skeleton(bvh.skeleton.names)
    markers = lbs(g_rot, g_pos, lay.joints, lay.weights, lay.offsets)
    return bvh.skeleton, lay, g_rot, g_pos, markers, bvh.fps


def _pos_err_mm(sol, g_pos) -> np.ndarray:
    return np.linalg.norm(sol.global_pos - g_pos, axis=-1) * 10.0


def test_clean_markers_recover_joint_positions(take):
    skel, lay, g_rot, g_pos, x, fps = take
    sol = B.solve_baseline(skel, lay, x, np.zeros(x.shape[:2], bool), fps)
    err = _pos_err_mm(sol, g_pos)[:, 1:]  # joint 0 is the static joint_Root
    assert err.mean() < 2.0 and err.max() < 10.0, (err.mean(), err.max())
    assert sol.global_rot.shape == g_rot.shape and sol.local_rot.shape == g_rot.shape
    assert sol.root_pos.shape == (x.shape[0], 3) and sol.rate_hz == fps
    # the returned local pose is consistent with the global one
    lp = np.broadcast_to(skel.offsets, g_pos.shape).copy()
    lp[:, B.root_joint_of(skel)] = sol.root_pos
    gr, gp = fk(sol.local_rot, lp, skel.parents)
    np.testing.assert_allclose(gp, sol.global_pos, atol=1e-6)


def test_occluded_markers_visible_joints_still_solved(take):
    skel, lay, g_rot, g_pos, x, fps = take
    rng = np.random.default_rng(0)
    missing = rng.random(x.shape[:2]) < 0.15
    arm = [lay.index(n) for n in ("LWRA", "LWRB", "LFIN", "LFRM", "LELB")]
    missing[5:15, arm] = True  # the whole left forearm and hand lost for 10 frames
    xm = np.where(missing[..., None], np.nan, x)  # values of missing markers are never read
    sol = B.solve_baseline(skel, lay, xm, missing, fps)
    err = _pos_err_mm(sol, g_pos)
    legs_torso = [skel.index(n) for n in ("Hips", "Spine", "Chest", "Neck", "Head", "UpperLeg_L", "LowerLeg_L",
                                          "Foot_L", "UpperLeg_R", "LowerLeg_R", "Foot_R", "LowerArm_R")]
    e = err[:, legs_torso]
    # a random 15 % can leave a foot or a shank with too few markers for a frame: allow rare glitches
    assert e.mean() < 3.0 and np.percentile(e, 98) < 5.0, (e.mean(), np.percentile(e, 98))
    torso = [skel.index(n) for n in ("Hips", "Chest", "Head")]
    assert err[5:15, torso].max() < 5.0  # while the left forearm is lost


def test_analytic_jacobian_matches_finite_differences(take, layout):
    skel, lay, g_rot, g_pos, x, fps = take
    # two influences per marker to cover blended skinning
    joints = np.concatenate([lay.joints, np.roll(lay.joints, 3, axis=0)], 1)
    weights = np.concatenate([0.7 * lay.weights, 0.3 * np.roll(lay.weights, 3, axis=0)], 1)
    lay2 = type(lay)(lay.names, lay.joint_names, joints, weights, np.concatenate([lay.offsets, lay.offsets], 1))
    root = B.root_joint_of(skel)
    assert skel.names[root] == "Hips"
    n = skel.num_joints
    anc = np.zeros((n, n))
    for j in range(n):
        a = j
        while a >= 0:
            anc[j, a] = 1
            a = skel.parents[a]
    solved = np.arange(1, n)
    pr = B._FrameProblem(skel, lay2, lay2.offsets, root, solved, anc[:, solved], 0.5, 0.01)
    vis = np.ones(lay.num_markers, bool)
    vis[::4] = False
    l_rot = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    pr.start(l_rot, np.array([1.0, 90.0, -3.0]), vis, x[0, vis])
    p = np.random.default_rng(1).normal(0, 0.4, 3 + 3 * len(solved))
    ja = pr.jacobian(p)
    jn = np.zeros_like(ja)
    for i in range(len(p)):
        d = np.zeros_like(p)
        d[i] = 1e-6
        jn[:, i] = (pr.residuals(p + d) - pr.residuals(p - d)) / 2e-6
    np.testing.assert_allclose(ja, jn, atol=1e-5 * np.abs(jn).max())


def test_bad_shapes_are_user_errors(take):
    skel, lay, _, _, x, fps = take
    with pytest.raises(PerfcapError, match="marker positions"):
        B.solve_baseline(skel, lay, x[:, :5], np.zeros((x.shape[0], 5), bool), fps)
    with pytest.raises(PerfcapError, match="missing mask"):
        B.solve_baseline(skel, lay, x, np.zeros((x.shape[0] + 1, x.shape[1]), bool), fps)
    with pytest.raises(PerfcapError, match="marker config"):
        B.solve_baseline(skel, lay, x, np.zeros(x.shape[:2], bool), fps, config=np.zeros((3, 1, 3)))
