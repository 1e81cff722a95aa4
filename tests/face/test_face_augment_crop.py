import cv2
import numpy as np
import pytest

from perfcap.face.augment import CONDITIONS, AugmentConfig, condition, jitter_crop, photometric
from perfcap.face.crop import Crop, CropStabilizer, crop_from_points, crop_matrix, from_crop, to_crop, warp
from perfcap.face.train import make_sample


def test_crop_roundtrip_and_roll(labels):
    p = labels.points[100].astype(float)
    c = crop_from_points(p)
    m = crop_matrix(c, 96)
    q = to_crop(p, m)
    np.testing.assert_allclose(from_crop(q, m), p, atol=1e-6)
    # the crop is upright: outer eye corners level in the crop, face centred and inside
    assert abs(q[36, 1] - q[45, 1]) < 1e-6
    assert q.min() > 0 and q.max() < 95
    assert abs(q.mean(0) - 47.5).max() < 12


def test_geometric_augmentation_keeps_landmarks_on_the_image(labels, franck):
    """Paint a dot at three landmarks; after a random shift/scale/roll crop, each dot lies where the
    transformed landmark says."""
    p = labels.points[0].astype(float)
    img = np.zeros((288, 360, 3), np.uint8)
    rng = np.random.default_rng(3)
    for k in (8, 30, 36):
        img[:] = 0
        cv2.circle(img, (int(round(p[k, 0])), int(round(p[k, 1]))), 3, (255, 255, 255), -1)
        c = jitter_crop(crop_from_points(p), AugmentConfig(), rng)
        m = crop_matrix(c, 96)
        w = warp(img, m, 96)[..., 0].astype(float)
        ys, xs = np.nonzero(w > 40)
        cen = np.array([np.average(xs, weights=w[ys, xs]), np.average(ys, weights=w[ys, xs])])
        want = to_crop(np.round(p[k]), m)
        assert np.linalg.norm(cen - want) < 0.6


def test_photometric_changes_image_not_shape(franck):
    from perfcap.face.video import read_frames

    _, im = read_frames(franck, [10])
    crop = cv2.resize(im[0][40:240, 80:280], (96, 96))
    rng = np.random.default_rng(0)
    outs = [photometric(crop, AugmentConfig(), rng) for _ in range(8)]
    base = cv2.cvtColor(crop, cv2.COLOR_RGB2GRAY).astype(np.float32)
    assert all(o.shape == (96, 96) and o.dtype == np.float32 for o in outs)
    assert all(0 <= o.min() and o.max() <= 255 for o in outs)
    assert sum(np.abs(o - base).mean() > 3 for o in outs) >= 6
    off = photometric(crop, AugmentConfig.off(), rng)
    assert np.abs(off - base).mean() < 1.0
    for c in CONDITIONS[1:]:
        assert np.abs(condition(im[0], c).astype(float) - im[0]).mean() > 1.5


def test_training_sample_targets(labels, franck):
    from perfcap.face.video import read_frames

    _, im = read_frames(franck, [50])
    x, y = make_sample(im[0], labels.points[50], 96, AugmentConfig(), np.random.default_rng(1))
    assert x.shape == (96, 96) and abs(float(x.mean())) < 0.1
    assert y.shape == (68, 2) and np.abs(y).max() < 1.0


def test_stabilizer_holds_still_crop():
    st = CropStabilizer()
    rng = np.random.default_rng(0)
    out = [st.update(Crop(100 + rng.normal(0, 0.3), 120 + rng.normal(0, 0.3), 180 + rng.normal(0, 0.5), 0.0))
           for _ in range(30)]
    xs = np.array([o.cx for o in out[1:]])
    assert np.ptp(xs) < 1e-9  # noise inside the dead zone does not move the crop
    moved = st.update(Crop(130, 120, 180, 0))
    assert moved.cx > 110


def test_stabilizer_never_hands_out_its_own_state():
    """A crop it returned stays as it was: ``rig_video`` keeps each frame's crop for the head pose it fits
    later, and the first crop after a reset was once the state itself, moved by the next update."""
    st = CropStabilizer()
    first = st.update(Crop(100, 120, 180, 0.0))
    second = st.update(Crop(140, 120, 180, 0.0))
    assert (first.cx, second.cx) == (100, pytest.approx(124))
