"""Skeleton and forward kinematics: hand-computed chains, batching, numpy/torch, global_to_local inverts fk."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from perfcap.anim import rotations as R
from perfcap.anim.bvh import read_bvh
from perfcap.anim.skeleton import Skeleton, fk, global_to_local
from perfcap.config import shared_path
from perfcap.errors import PerfcapError

TAKE = ("data", "mocap", "bandai-namco", "dataset-1", "dataset-1_walk_normal_001.bvh.gz")


def _random_pose(rng: np.random.Generator, lead: tuple[int, ...], joints: int) -> tuple[np.ndarray, np.ndarray]:
    q = R.quat_normalize(rng.normal(size=lead + (joints, 4)))
    return R.quat_to_mat(q), rng.normal(scale=10.0, size=lead + (joints, 3))


def test_fk_hand_computed_chain():
    # root at (1,2,3) turned 90 deg about Z; child offset (10,0,0) turned 90 deg about X; grandchild (0,5,0)
    parents = np.array([-1, 0, 1])
    rz = R.euler_to_mat(np.deg2rad([90.0, 0, 0]), "ZXY")
    rx = R.euler_to_mat(np.deg2rad([0.0, 90, 0]), "ZXY")
    rot = np.stack([rz, rx, np.eye(3)])
    pos = np.array([[1.0, 2, 3], [10, 0, 0], [0, 5, 0]])
    g_rot, g_pos = fk(rot, pos, parents)
    # child: root + Rz90 (10,0,0) = (1,2,3) + (0,10,0)
    np.testing.assert_allclose(g_pos[1], [1, 12, 3], atol=1e-12)
    # grandchild: child + Rz90 Rx90 (0,5,0); Rx90 (0,5,0) = (0,0,5); Rz90 keeps z
    np.testing.assert_allclose(g_pos[2], [1, 12, 8], atol=1e-12)
    np.testing.assert_allclose(g_rot[2], rz @ rx, atol=1e-12)


def test_fk_batched_over_clips_and_frames_matches_per_frame_loop():
    rng = np.random.default_rng(0)
    parents = np.array([-1, 0, 1, 1, 3, -1, 5])  # two roots, a branch
    rot, pos = _random_pose(rng, (3, 4), 7)
    g_rot, g_pos = fk(rot, pos, parents)
    assert g_rot.shape == (3, 4, 7, 3, 3) and g_pos.shape == (3, 4, 7, 3)
    for c in range(3):
        for f in range(4):
            for j, p in enumerate(parents):
                if p < 0:
                    exp_r, exp_p = rot[c, f, j], pos[c, f, j]
                else:
                    exp_r = g_rot[c, f, p] @ rot[c, f, j]
                    exp_p = g_rot[c, f, p] @ pos[c, f, j] + g_pos[c, f, p]
                np.testing.assert_allclose(g_rot[c, f, j], exp_r, atol=1e-10)
                np.testing.assert_allclose(g_pos[c, f, j], exp_p, atol=1e-10)


def test_global_to_local_inverts_fk_numpy_and_torch():
    rng = np.random.default_rng(1)
    parents = np.array([-1, 0, 1, 2, 1, 4, 0])
    rot, pos = _random_pose(rng, (5, 6), 7)
    g_rot, g_pos = fk(rot, pos, parents)
    l_rot, l_pos = global_to_local(g_rot, g_pos, parents)
    np.testing.assert_allclose(l_rot, rot, atol=1e-10)
    np.testing.assert_allclose(l_pos, pos, atol=1e-10)
    # and fk inverts global_to_local
    g2_rot, g2_pos = fk(l_rot, l_pos, parents)
    np.testing.assert_allclose(g2_pos, g_pos, atol=1e-10)
    # torch: same numbers, gradients flow
    t_rot = torch.from_numpy(rot).requires_grad_(True)
    tg_rot, tg_pos = fk(t_rot, torch.from_numpy(pos), parents)
    np.testing.assert_allclose(tg_pos.detach().numpy(), g_pos, atol=1e-10)
    tl_rot, tl_pos = global_to_local(tg_rot, tg_pos, parents)
    np.testing.assert_allclose(tl_rot.detach().numpy(), rot, atol=1e-10)
    np.testing.assert_allclose(tl_pos.detach().numpy(), pos, atol=1e-10)
    tg_pos.sum().backward()
    assert t_rot.grad is not None and torch.isfinite(t_rot.grad).all()


def test_global_to_local_inverts_fk_on_real_take():
    bvh = read_bvh(shared_path(*TAKE))
    rot, pos = bvh.local_pose()
    rot, pos = rot[:40], pos[:40]
    g_rot, g_pos = fk(rot, pos, bvh.skeleton.parents)
    l_rot, l_pos = global_to_local(g_rot, g_pos, bvh.skeleton.parents)
    np.testing.assert_allclose(l_rot, rot, atol=1e-9)
    np.testing.assert_allclose(l_pos, pos, atol=1e-8)


def test_real_take_is_an_upright_person():
    bvh = read_bvh(shared_path(*TAKE))
    skel = bvh.skeleton
    rot, pos = bvh.local_pose()
    _, g = fk(rot, pos, skel.parents)
    y = g[..., 1]
    head, hips = y[:, skel.index("Head")], y[:, skel.index("Hips")]
    feet = np.minimum(y[:, skel.index("Toes_L")], y[:, skel.index("Toes_R")])
    assert np.all(head > hips + 30) and np.all(hips > feet + 60)  # Y up, cm
    assert 120 < np.median(head) < 200  # the Head joint is at the skull base
    # left joints on the +X side of the body (character faces +Z at the start)
    assert g[0, skel.index("Hand_L"), 0] > g[0, skel.index("Hand_R"), 0]
    # bone lengths are constant over the take (rigid skeleton)
    for j, p in enumerate(skel.parents):
        if p > 0:
            d = np.linalg.norm(g[:, j] - g[:, p], axis=-1)
            assert np.ptp(d) < 1e-3, skel.names[j]


def test_skeleton_checks_and_helpers():
    skel = Skeleton(["a", "b", "c"], np.array([-1, 0, 0]), np.array([[0.0, 0, 0], [3, 4, 0], [0, 0, 2]]))
    assert skel.num_joints == 3
    assert skel.children(0) == [1, 2]
    np.testing.assert_allclose(skel.bone_lengths(), [0, 5, 2])
    assert skel.index("c") == 2
    with pytest.raises(PerfcapError, match="unknown joint 'd'"):
        skel.index("d")
    with pytest.raises(ValueError):
        Skeleton(["a", "b"], np.array([1, -1]), np.zeros((2, 3)))
