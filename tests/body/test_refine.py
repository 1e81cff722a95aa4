"""The marker fit after the network (body/refine.py) and the temporal pieces before it (outliers, gaps),
on a real Bandai take with markers synthesized through the shipped layout."""

from __future__ import annotations

import numpy as np
import pytest

from perfcap.anim import rotations as R
from perfcap.anim.bvh import read_bvh
from perfcap.anim.skeleton import fk
from perfcap.body.gaps import fill_linear as fill_gaps
from perfcap.body.refine import refine_pose, solved_joints, twist_restarts
from perfcap.body.solve import load_solver, temporal_outliers
from perfcap.body.synth import lbs_layout


@pytest.fixture(scope="module")
def take(bandai_takes):
    """(skeleton, layout, local rot [F, J, 3, 3], local pos [F, J, 3], markers [F, M, 3] cm) of a 30 Hz take."""
    solver = load_solver()
    bvh = read_bvh(bandai_takes[0])
    rot, pos = bvh.local_pose()
    rot, pos = rot[:60], pos[:60]
    skel, layout = bvh.skeleton, solver.layout.for_skeleton(bvh.skeleton.names)
    g_rot, g_pos = fk(rot, pos, skel.parents)
    return skel, layout, rot, pos, lbs_layout(g_rot, g_pos, layout)


def test_temporal_outliers_catch_shifted_samples_and_keep_clean_ones(take):
    markers = take[4]
    rng = np.random.default_rng(0)
    visible = rng.random(markers.shape[:2]) > 0.1  # paper-like occlusion
    shifted = rng.random(markers.shape[:2]) < 0.05
    noisy = markers + shifted[..., None] * rng.uniform(-50, 50, markers.shape)
    big = shifted & (np.linalg.norm(noisy - markers, axis=-1) > 10.0) & visible
    flagged = temporal_outliers(noisy, visible)
    assert flagged[big].mean() > 0.97
    assert flagged[visible & ~shifted].mean() < 0.01
    assert not flagged[~visible].any()
    assert temporal_outliers(markers, np.ones(markers.shape[:2], bool)).mean() < 0.005  # real motion
    # a marker with one neighbour in reach (the last frame, after a gap) is judged by how far it moved
    lone = np.ones(markers.shape[:2], bool)
    lone[-3:-1, 2] = False  # the last frame's one visible neighbour is 3 frames back
    moved = markers.copy()
    moved[-1, 2] += np.array([60.0, 0.0, 0.0])
    assert temporal_outliers(moved, lone)[-1, 2] and not temporal_outliers(markers, lone)[-1, 2]
    # a subset of frames gives the same answer as the whole take
    idx = np.array([0, 7, 30, 59])
    assert np.array_equal(temporal_outliers(noisy, visible, idx), flagged[idx])


def test_fill_gaps_interpolates_short_gaps_only(take):
    markers = take[4]
    inl = np.ones(markers.shape[:2], bool)
    inl[10, 3] = False  # 1 frame
    inl[20:23, 5] = False  # 3 frames
    inl[30:40, 7] = False  # 10 frames: too long
    inl[:2, 9] = False  # the start: nothing before it
    filled, was = fill_gaps(np.where(inl[..., None], markers, 0.0), inl, max_gap=3)
    assert was[10, 3] and was[20:23, 5].all()
    assert not was[30:40, 7].any() and not was[:2, 9].any() and not was[inl].any()
    assert np.linalg.norm(filled[was] - markers[was], axis=-1).max() < 3.0  # cm, 30 Hz walk
    assert np.array_equal(filled[inl], markers[inl])


def test_refinement_converges_to_the_markers(take):
    """A pose 8 deg off in every joint and 3 cm off at the root: the fit finds the markers' pose.
    (The corrections are smoothed over time, as a network's errors are: the same error in all frames.)"""
    skel, layout, rot, pos, markers = take
    root = skel.names.index("Hips")
    rng = np.random.default_rng(1)
    solved, _ = solved_joints(skel, layout, root)
    start = rot.copy()
    axes = rng.normal(size=(len(solved), 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    start[:, solved] = rot[:, solved] @ R.quat_to_mat(R.quat_from_axis_angle(axes, np.full(axes.shape[:-1], np.radians(8.0))))
    root0 = pos[:, root] + np.array([3.0, -2.0, 2.0])
    seen = np.ones(markers.shape[:2], bool)

    def marker_error_cm(local, root_pos):
        lp = pos.copy()
        lp[:, root] = root_pos
        g_rot, g_pos = fk(local, lp, skel.parents)
        return np.linalg.norm(lbs_layout(g_rot, g_pos, layout) - markers, axis=-1)

    before = marker_error_cm(start, root0)
    fit = refine_pose(skel, layout, layout.offsets, start, root0, markers, seen, root)
    after = marker_error_cm(*fit)
    assert np.median(before) > 3.0
    assert np.median(after) < 0.3 and np.percentile(after, 99) < 1.5


def test_an_ambiguous_frame_follows_its_neighbours(take):
    """A hand turned half round in the start pose over a stretch, with only two of its markers seen in
    the middle frame: the neighbours' fits decide that frame, not the wrong start."""
    skel, layout, rot, pos, markers = take
    root, hand = skel.names.index("Hips"), skel.names.index("Hand_L")
    start = rot.copy()
    start[20:40, hand] = rot[20:40, hand] @ R.quat_to_mat(R.quat_from_axis_angle(np.array([1.0, 0, 0]), np.radians(150)))
    seen = np.ones(markers.shape[:2], bool)
    seen[30, layout.names.index("LWRA")] = False
    seen[30, layout.names.index("LFRM")] = False

    def hand_error_deg(local):
        return np.degrees(R.mat_angle(fk(local, pos, skel.parents)[0][:, hand], fk(rot, pos, skel.parents)[0][:, hand]))

    fit = refine_pose(skel, layout, layout.offsets, start, pos[:, root], markers, seen, root)
    assert hand_error_deg(fit[0])[24:36].max() < 15.0  # (the smoothing blurs the stretch's artificial edges)
    alone = refine_pose(skel, layout, layout.offsets, start, pos[:, root], markers, seen, root, ref_frames=1,
                        smooth_frames=1)
    assert hand_error_deg(alone[0])[30] > 15.0  # without the neighbours, the frame stays off


def test_twist_restarts_recover_a_half_turned_forearm(take):
    """A forearm started half a turn off its roll: the local fit stays there, the restarts find it."""
    skel, layout, rot, pos, markers = take
    rot, pos, markers = rot[:40], pos[:40], markers[:40]
    g_rot = fk(rot, pos, skel.parents)[0]
    seen = np.ones(markers.shape[:2], bool)
    j, hand = skel.names.index("LowerArm_L"), skel.names.index("Hand_L")
    axis = skel.offsets[hand] / np.linalg.norm(skel.offsets[hand])
    start = rot.copy()
    start[:, j] = rot[:, j] @ R.quat_to_mat(R.quat_from_axis_angle(axis, np.pi))
    root = skel.names.index("Hips")
    args = (skel, layout, layout.offsets, start, pos[:, root], markers, seen, root)

    def forearm_error_deg(local):
        return np.degrees(R.mat_angle(fk(local, pos, skel.parents)[0][:, j], g_rot[:, j]))

    first = refine_pose(*args)
    assert np.median(forearm_error_deg(first[0])) > 90  # the local fit stays in the wrong roll
    fixed = twist_restarts(skel, layout, layout.offsets, *first, markers, seen, root)
    assert np.median(forearm_error_deg(fixed[0])) < 10
    # a forearm that is right is left alone
    right = (skel, layout, layout.offsets, rot, pos[:, root], markers, seen, root)
    ok = refine_pose(*right)
    again = twist_restarts(skel, layout, layout.offsets, *ok, markers, seen, root)
    assert np.array_equal(again[0], ok[0])


def test_limb_lengths_are_measured_from_the_markers(take):
    """An actor whose forearms are 3 cm longer and shins 2 cm shorter than the skeleton fitted to them."""
    from perfcap.anim.skeleton import Skeleton
    from perfcap.body.refine import calibrate_bones

    skel, layout, rot, pos, _ = take
    root = skel.names.index("Hips")
    actor = skel.offsets.copy()
    for name, d_cm in (("Hand_L", 3.0), ("Hand_R", 3.0), ("Foot_L", -2.0), ("Foot_R", -2.0)):
        j = skel.names.index(name)
        actor[j] *= 1 + d_cm / np.linalg.norm(actor[j])
    long = Skeleton(list(skel.names), skel.parents.copy(), actor, dict(skel.end_sites))
    lp = pos.copy()
    lp[:, 1:] = actor[1:]
    lp[:, root] = pos[:, root]
    markers = lbs_layout(*fk(rot, lp, skel.parents), layout)
    seen = np.ones(markers.shape[:2], bool)
    fit = refine_pose(skel, layout, layout.offsets, rot, pos[:, root], markers, seen, root, smooth_frames=1)
    measured = calibrate_bones(skel, layout, layout.offsets, *fit, markers, seen, root)
    error = np.abs(np.linalg.norm(measured.offsets, axis=-1) - np.linalg.norm(long.offsets, axis=-1))
    before = np.abs(np.linalg.norm(skel.offsets, axis=-1) - np.linalg.norm(long.offsets, axis=-1))
    changed = before > 1.0
    # One round measures most of it (the fit still bends joints a little to make up for the rest).
    assert changed.sum() == 4 and error[changed].sum() < 0.6 * before[changed].sum()
    assert error[~changed].max() < 1.0  # cm
