"""The classic retargeting solver (perfcap.face.fit): synthetic truth made by projecting the ICT model itself
through the pose convention, franck's MediaPipe-derived labels, lost frames and bad input."""

import numpy as np
import pytest

from perfcap.errors import PerfcapError
from perfcap.face import fit as F
from perfcap.face.labels import interocular
from perfcap.face.pose import POSE_NAMES, Camera, head_matrix, rotation_error_deg, to_camera


@pytest.fixture(scope="module")
def basis():
    return F.landmark_basis(None, 10)


def _synthetic(basis, n=300, seed=0, noise=1.0, size=(640, 480), events_per_100=10):
    """A face with a random identity (0.8 sd), sparse smooth expressions (bumps of one control at a time,
    held controls never, one of each exclusive pair), a moving head, projected with ``noise`` px of
    Gaussian noise -> camera, identity, weights [N, 53], angles [N, 3], translation [N, 3], points."""
    rng = np.random.default_rng(seed)
    cam = Camera.default(*size)
    ident = rng.normal(0, 0.8, 10)
    act = [j for j, nm in enumerate(basis.names) if nm not in F.HELD]
    t = np.arange(n)
    w = np.zeros((n, len(basis.names)))
    for _ in range(events_per_100 * n // 100):
        j, c, s, a = rng.choice(act), rng.uniform(0, n), rng.uniform(4, 15), rng.uniform(0.3, 1.0)
        w[:, j] += a * np.exp(-0.5 * ((t - c) / s) ** 2)
    w = np.clip(w, 0, 1)
    for a, b in F.EXCLUSIVE:
        ia, ib = basis.names.index(a), basis.names.index(b)
        w[t, np.where(w[:, ia] < w[:, ib], ia, ib)] = 0
    ang = np.stack([25 * np.sin(t / 40), 12 * np.sin(t / 33 + 1), 8 * np.sin(t / 50 + 2)], 1)
    tr = np.stack([3 * np.sin(t / 60), 2 * np.cos(t / 45), 45 + 5 * np.sin(t / 70)], 1)
    x = basis.shape(ident)[None] + np.einsum("nj,jvc->nvc", w, basis.expressions)
    pts = cam.project(to_camera(x, head_matrix(ang), tr)) + rng.normal(0, noise, (n, 68, 2))
    return cam, ident, w, ang, tr, pts


def test_landmark_basis(basis):
    from perfcap.face.ict import FaceModel

    assert basis.neutral.shape == (68, 3) and basis.expressions.shape == (53, 68, 3)
    assert basis.identity.shape == (10, 68, 3)
    assert basis.neutral[0, 0] < 0 < basis.neutral[16, 0]  # iBUG point 0 is the subject's right jaw
    assert basis.neutral[8, 1] < basis.neutral[27, 1]  # chin below the nose bridge (Y up)
    rms = np.sqrt((basis.identity ** 2).mean(axis=(1, 2)))
    assert 0.1 < rms[0] < 0.3 and (rms < 0.3).all()  # one standard deviation a shape, in cm
    from_model = F.landmark_basis(FaceModel(), 3)
    assert from_model.names == basis.names
    np.testing.assert_allclose(from_model.neutral, basis.neutral, atol=1e-5)
    np.testing.assert_allclose(from_model.expressions, basis.expressions, atol=1e-5)
    # the eyelids carry the blink, the lower lip the jaw
    blink = np.linalg.norm(basis.expressions[basis.names.index("eyeBlink_L")], axis=1)
    assert set(np.argsort(-blink)[:2]) == {43, 44}
    jaw = np.linalg.norm(basis.expressions[basis.names.index("jawOpen")], axis=1)
    assert jaw[66] > 3 and jaw[27] < 0.1


def test_box_qp_matches_lsq_linear():
    from scipy.optimize import lsq_linear

    rng = np.random.default_rng(3)
    for _ in range(20):
        a = rng.normal(size=(40, 12))
        y = rng.normal(size=40) * 3
        lo = np.r_[np.full(3, -np.inf), -rng.uniform(0, 1, 9)]
        hi = np.r_[np.full(3, np.inf), rng.uniform(0, 1, 9)]
        x = F.box_qp(a.T @ a, -a.T @ y, lo, hi)
        ref = lsq_linear(a, y, (lo, hi), method="bvls").x
        assert np.all(x >= lo - 1e-12) and np.all(x <= hi + 1e-12)
        np.testing.assert_allclose(x, ref, atol=1e-7)


def test_noise_free_exact(basis):
    """Without noise, identity or prior the solver lands on the truth: the Jacobians and the pose
    convention agree with perfcap.face.pose."""
    cam = Camera.default(640, 480)
    w = np.zeros((3, 53))
    w[:, basis.names.index("jawOpen")] = [0.5, 0.2, 0.0]
    w[:, basis.names.index("eyeBlink_L")] = [0.8, 0.0, 0.3]
    w[:, basis.names.index("mouthSmile_R")] = [0.0, 0.6, 0.4]
    ang = np.array([[30.0, -10, 5], [-20, 15, -8], [5, 5, 20]])
    tr = np.array([[2.0, -1, 50], [-3, 2, 40], [0, 0, 60]])
    pts = cam.project(to_camera(basis.neutral[None] + np.einsum("nj,jvc->nvc", w, basis.expressions),
                                head_matrix(ang), tr))
    st = F.FitSettings(identity_k=0, offsets=False, ridge=1e-7, l1=0.0, temporal=0.0, cold_iters=30)
    found = np.ones(3, bool)
    found[1] = False  # every frame starts cold (solvePnP)
    pts[1] = np.nan
    r = F.fit_video(pts, found, 640, 480, 30.0, settings=st)
    ok = found
    assert rotation_error_deg(r.pose[ok, :3], ang[ok]).max() < 0.01
    np.testing.assert_allclose(r.pose[ok, 3:], tr[ok], atol=1e-3)
    np.testing.assert_allclose(r.weights[ok], w[ok], atol=2e-3)
    assert r.residual_px[ok].max() < 1e-3


def test_synthetic_truth(basis):
    cam, ident, w, ang, tr, pts = _synthetic(basis)
    r = F.fit_video(pts, np.ones(len(pts), bool), cam.width, cam.height, 30.0, basis=basis)
    mae = np.abs(r.weights - w).mean()
    mae_on = np.abs(r.weights - w)[w > 0.1].mean()
    rot = rotation_error_deg(r.pose[:, :3], ang)
    trans = np.linalg.norm(r.pose[:, 3:] - tr, axis=1)
    print(f"\nsynthetic 1 px: expression MAE {mae:.4f} (on active controls {mae_on:.3f}), rotation "
          f"{rot.mean():.2f} deg (max {rot.max():.2f}), translation {trans.mean():.3f} cm, residual "
          f"{np.median(r.residual_px):.2f} px, {r.meta['frames_per_s']:.0f} frames/s")
    on = w > 0.1
    corr = [np.corrcoef(r.weights[:, j], w[:, j])[0, 1] for j in range(53) if w[:, j].std() > 0.05]
    print(f"active entries: truth mean {w[on].mean():.2f}, fit bias {(r.weights - w)[on].mean():+.3f}; "
          f"median per-control r {np.median(corr):.2f} over {len(corr)} controls")
    assert mae < 0.025 and mae < 0.8 * w.mean()  # zeros everywhere would score mean(w) (0.03)
    assert mae_on < 0.4 * w[on].mean()
    assert np.median(np.nan_to_num(corr)) > 0.85
    assert rot.mean() < 1.5 and rot.max() < 3.0
    assert trans.mean() < 0.5
    assert np.median(r.residual_px) < 1.6  # 1 px per axis is 1.41 px RMS
    for nm in ("jawOpen", "eyeBlink_L", "mouthSmile_R"):
        j = basis.names.index(nm)
        if w[:, j].std() > 0.05:
            assert np.corrcoef(r.weights[:, j], w[:, j])[0, 1] > 0.9, nm
    held = [basis.names.index(nm) for nm in F.HELD]
    assert (r.weights[:, held] == 0).all()
    assert r.weights.min() >= 0 and r.weights.max() <= 1


@pytest.fixture(scope="module")
def franck_fit(labels):
    return labels, F.fit_video(labels.points, labels.found, labels.width, labels.height, labels.fps)


def test_franck_labels(franck_fit):
    lab, r = franck_fit
    p = lab.points.astype(float)
    io = interocular(p)
    lip = np.linalg.norm(p[:, 62] - p[:, 66], axis=1) / io
    res = r.residual_px[r.found]
    jaw = r.weights[:, r.names.index("jawOpen")]
    rj = np.corrcoef(jaw, lip)[0, 1]
    print(f"\nfranck: residual median {np.median(res):.2f} px (p95 {np.percentile(res, 95):.2f}), "
          f"r(jawOpen, lip gap) {rj:.3f}, {r.meta['frames_per_s']:.0f} frames/s")
    assert r.found.all()
    assert np.median(res) < 1.5 and np.percentile(res, 95) < 2.5
    assert rj > 0.8
    assert jaw[lip > np.percentile(lip, 95)].mean() > jaw[lip < np.percentile(lip, 50)].mean() + 0.1
    for side, (a, b, c, d) in (("L", (43, 47, 44, 46)), ("R", (37, 41, 38, 40))):
        lid = (np.linalg.norm(p[:, a] - p[:, b], axis=1) + np.linalg.norm(p[:, c] - p[:, d], axis=1)) / 2 / io
        blink = r.weights[:, r.names.index("eyeBlink_" + side)]
        closed = lid < np.percentile(lid, 2)
        opened = (lid > np.percentile(lid, 30)) & (lid < np.percentile(lid, 70))
        rb = np.corrcoef(blink, lid)[0, 1]
        print(f"eyeBlink_{side}: {blink[closed].mean():.2f} where the lids are closest, "
              f"{blink[opened].mean():.2f} at mid opening, r {rb:.2f}")
        assert blink[closed].mean() > blink[opened].mean() + 0.15
        assert rb < -0.6
    # franck faces the camera at arm's length
    assert np.abs(np.median(r.pose[:, :3], axis=0)).max() < 20
    assert 20 < np.median(r.pose[:, 5]) < 100


def test_lost_frames(labels):
    n = 150
    pts = labels.points[:n].astype(float).copy()
    found = labels.found[:n].copy()
    found[:3] = False  # the take starts lost
    found[60:70] = False
    pts[~found] = np.nan
    pts[100, :10] = np.nan  # a few points missing: still fitted
    pts[120, :50] = np.nan  # most missing: treated as lost
    r = F.fit_video(pts, found, labels.width, labels.height, labels.fps)
    want = found.copy()
    want[120] = False
    assert r.found.tolist() == want.tolist()
    assert np.isnan(r.weights[~want]).all() and np.isnan(r.pose[~want]).all()
    assert np.isfinite(r.weights[want]).all() and np.isfinite(r.pose[want]).all()
    assert np.isnan(r.residual_px[~want]).all() and np.isfinite(r.residual_px[want]).all()
    c = r.to_curves()
    assert c.names == r.names + POSE_NAMES + ["found"] and c.values.shape == (n, 53 + 6 + 1)
    assert c["found"].tolist() == want.astype(float).tolist()
    assert np.isfinite(c.values).all()  # lost frames hold the last found values: curve files take no NaN
    np.testing.assert_allclose(c.values[65, :59], c.values[59, :59])
    np.testing.assert_allclose(c.values[0, :59], c.values[3, :59])
    assert np.isnan(r.to_curves(lost="nan").values[65, :59]).all()

    none = F.fit_video(np.full((5, 68, 2), np.nan), np.zeros(5, bool), 360, 288, 24.0)
    assert not none.found.any() and np.isnan(none.weights).all()
    assert (none.to_curves().values == 0).all()
    empty = F.fit_video(np.zeros((0, 68, 2)), np.zeros(0, bool), 360, 288, 24.0)
    assert empty.weights.shape == (0, 53) and empty.to_curves().values.shape == (0, 60)


@pytest.mark.parametrize("args, match", [
    ((np.zeros((4, 5, 2)), np.ones(4, bool), 360, 288, 24.0), r"\[N, 68, 2\]"),
    ((np.zeros((4, 68, 2)), np.ones(3, bool), 360, 288, 24.0), "found has 3 entries for 4 frames"),
    ((np.zeros((4, 68, 2)), np.ones(4, bool), 0, 288, 24.0), "must be positive"),
])
def test_bad_input(args, match):
    with pytest.raises(PerfcapError, match=match):
        F.fit_video(*args)


def test_unknown_control():
    with pytest.raises(PerfcapError, match="no ICT expression named 'eyeLookLeft'"):
        F.fit_video(np.zeros((2, 68, 2)), np.zeros(2, bool), 360, 288, 24.0,
                    settings=F.FitSettings(hold_zero=("eyeLookLeft",)))
