import numpy as np
import torch

from perfcap.anim import rotations as R
from perfcap.anim.bvh import read_bvh
from perfcap.anim.skeleton import fk
from perfcap.body.synth import lbs, lbs_layout, sample_marker_config, sample_proportions, segment_ids


def test_lbs_single_joint_rotation():
    rot = R.euler_to_mat(np.deg2rad(np.array([[0.0, 90.0, 0.0]])), "XYZ")[:, None]  # [1, 1, 3, 3]
    pos = np.array([[[10.0, 0.0, 0.0]]])
    joints = np.array([[0]])
    w = np.ones((1, 1))
    off = np.array([[[0.0, 0.0, 5.0]]])
    x = lbs(rot, pos, joints, w, off)
    np.testing.assert_allclose(x[0, 0], [15.0, 0.0, 0.0], atol=1e-9)  # +Z turned 90 deg about Y is +X
    xt = lbs(torch.as_tensor(rot), torch.as_tensor(pos), joints, torch.as_tensor(w), torch.as_tensor(off))
    np.testing.assert_allclose(xt.numpy(), x, atol=1e-9)


def test_lbs_blends_two_joints():
    rot = np.broadcast_to(np.eye(3), (1, 2, 3, 3))
    pos = np.array([[[0.0, 0, 0], [10.0, 0, 0]]])
    x = lbs(rot, pos, np.array([[0, 1]]), np.array([[0.25, 0.75]]), np.zeros((1, 2, 3)))
    np.testing.assert_allclose(x[0, 0], [7.5, 0, 0])


def test_rigid_markers_keep_their_distances_on_a_real_take(layout, bandai_takes):
    b = read_bvh(bandai_takes[0])
    lay = layout.for_skeleton(b.skeleton.names)
    r, p = b.local_pose()
    g_rot, g_pos = fk(r, p, b.skeleton.parents)
    x = lbs_layout(g_rot, g_pos, lay)
    rigid = (lay.weights.max(1) == 1.0)
    prim = lay.primary_joint()
    pairs = [(a, c) for a in range(lay.num_markers) for c in range(a + 1, lay.num_markers)
             if rigid[a] and rigid[c] and prim[a] == prim[c]]
    assert pairs, "the default layout has markers rigid to a common joint"
    for a, c in pairs:
        d = np.linalg.norm(x[:, a] - x[:, c], axis=-1)
        assert d.std() < 1e-6
    # markers sit on the body: each within 25 cm of its joint
    dist = np.linalg.norm(x - g_pos[:, prim], axis=-1)
    assert dist.max() < 25.0


def test_marker_config_mean_and_correlation(layout, gen):
    z = sample_marker_config(layout, 4000, gen).numpy()  # [N, M, K, 3]
    np.testing.assert_allclose(z.mean(0)[layout.weights > 0], layout.offsets[layout.weights > 0], atol=0.3)
    dev = (z - layout.offsets[None])[:, :, 0, 1]  # y deviation of the first influence
    seg = segment_ids(layout)
    c = np.corrcoef(dev.T)
    same = [c[a, b] for a in range(len(seg)) for b in range(a + 1, len(seg)) if seg[a] == seg[b]]
    assert np.mean(same) > 0.2  # markers of one segment move together, not independently


def test_proportions_symmetric_and_spread(small_db, gen):
    s = sample_proportions(small_db.skeleton, 5000, gen).numpy()
    names = small_db.skeleton.names
    np.testing.assert_allclose(s[:, names.index("LowerLeg_L")], s[:, names.index("LowerLeg_R")])
    hips = s[:, names.index("Hips")]
    assert 0.05 < hips.std() < 0.1 and abs(hips.mean() - 1) < 0.01
