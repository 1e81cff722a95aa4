"""Rotations: quaternions, matrices, Euler in every Tait-Bryan order, 6D, orthogonalization, torch twins."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.linalg import polar
from scipy.spatial.transform import Rotation

from perfcap.anim import rotations as R

ORDERS = ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"]


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


ELEMENTARY = {"X": _rx, "Y": _ry, "Z": _rz}


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(7)


def _random_quats(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    return R.quat_normalize(rng.normal(size=shape + (4,)))


# ---------------------------------------------------------------- quaternions and matrices

def test_quat_to_mat_matches_scipy(rng):
    q = _random_quats(rng, (50,))
    ref = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()
    np.testing.assert_allclose(R.quat_to_mat(q), ref, atol=1e-12)


def test_mat_quat_round_trip_batched_and_w_nonnegative(rng):
    q = _random_quats(rng, (4, 5))
    m = R.quat_to_mat(q)
    q2 = R.mat_to_quat(m)
    assert q2.shape == (4, 5, 4)
    assert np.all(q2[..., 0] >= 0)
    # same rotation up to sign
    np.testing.assert_allclose(np.abs(np.sum(q * q2, axis=-1)), 1.0, atol=1e-12)
    np.testing.assert_allclose(R.quat_to_mat(q2), m, atol=1e-12)


def test_quat_mul_is_matrix_product_and_inverse(rng):
    a, b = _random_quats(rng, (20,)), _random_quats(rng, (20,))
    np.testing.assert_allclose(R.quat_to_mat(R.quat_mul(a, b)), R.quat_to_mat(a) @ R.quat_to_mat(b), atol=1e-12)
    ident = R.quat_mul(a, R.quat_inv(a))
    np.testing.assert_allclose(ident, np.tile([1.0, 0, 0, 0], (20, 1)), atol=1e-12)


def test_quat_rotate_matches_matrix(rng):
    q = _random_quats(rng, (30,))
    v = rng.normal(size=(30, 3))
    np.testing.assert_allclose(R.quat_rotate(q, v), (R.quat_to_mat(q) @ v[..., None])[..., 0], atol=1e-12)


def test_axis_angle_and_angles(rng):
    axis = rng.normal(size=(10, 3))
    ang = rng.uniform(0, np.pi, size=10)
    q = R.quat_from_axis_angle(axis, ang)
    unit = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    np.testing.assert_allclose(q, Rotation.from_rotvec(unit * ang[:, None]).as_quat()[:, [3, 0, 1, 2]], atol=1e-12)
    ident = np.tile([1.0, 0, 0, 0], (10, 1))
    np.testing.assert_allclose(R.quat_angle(ident, q), ang, atol=1e-6)
    np.testing.assert_allclose(R.quat_angle(ident, -q), ang, atol=1e-6)  # sign-invariant
    np.testing.assert_allclose(R.mat_angle(np.eye(3), R.quat_to_mat(q)), ang, atol=1e-6)


# ---------------------------------------------------------------- Euler

@pytest.mark.parametrize("order", ORDERS)
def test_euler_is_intrinsic_product_of_elementary_rotations(order):
    a = np.array([0.3, -1.1, 2.2])
    expected = ELEMENTARY[order[0]](a[0]) @ ELEMENTARY[order[1]](a[1]) @ ELEMENTARY[order[2]](a[2])
    np.testing.assert_allclose(R.euler_to_mat(a, order), expected, atol=1e-12)
    np.testing.assert_allclose(R.euler_to_mat(a, order.lower()), expected, atol=1e-12)


@pytest.mark.parametrize("order", ORDERS)
def test_euler_matches_scipy_intrinsic(order, rng):
    e = rng.uniform(-np.pi, np.pi, size=(40, 3))
    ref = Rotation.from_euler(order, e).as_matrix()  # upper case: intrinsic in scipy
    np.testing.assert_allclose(R.euler_to_mat(e, order), ref, atol=1e-12)


@pytest.mark.parametrize("order", ORDERS)
def test_euler_round_trip_every_order(order, rng):
    # inside the principal range the angles themselves come back
    e = np.stack([rng.uniform(-np.pi, np.pi, 200), rng.uniform(-1.5, 1.5, 200), rng.uniform(-np.pi, np.pi, 200)], -1)
    e = e.reshape(10, 20, 3)
    back = R.mat_to_euler(R.euler_to_mat(e, order), order)
    assert back.shape == (10, 20, 3)
    np.testing.assert_allclose(back, e, atol=1e-9)
    # and for arbitrary rotations (including gimbal lock) the rotation comes back
    q = _random_quats(rng, (100,))
    q_back = R.euler_to_quat(R.quat_to_euler(q, order), order)
    np.testing.assert_allclose(np.abs(np.sum(q * q_back, axis=-1)), 1.0, atol=1e-9)
    locked = np.array([[0.4, np.pi / 2, -0.7], [1.0, -np.pi / 2, 0.2]])
    m = R.euler_to_mat(locked, order)
    np.testing.assert_allclose(R.euler_to_mat(R.mat_to_euler(m, order), order), m, atol=1e-9)


@pytest.mark.parametrize("bad", ["XY", "XXY", "ABC", "XYZX", "YYZ"])
def test_bad_euler_order(bad):
    with pytest.raises(ValueError):
        R.euler_to_quat(np.zeros(3), bad)


# ---------------------------------------------------------------- 6D and orthogonalization

def test_sixd_round_trip_and_gram_schmidt(rng):
    m = R.quat_to_mat(_random_quats(rng, (3, 7)))
    d = R.mat_to_sixd(m)
    assert d.shape == (3, 7, 6)
    np.testing.assert_allclose(d[..., :3], m[..., :, 0])
    np.testing.assert_allclose(d[..., 3:], m[..., :, 1])
    np.testing.assert_allclose(R.sixd_to_mat(d), m, atol=1e-12)
    # any non-degenerate 6D vector maps to a proper rotation whose first column is along a
    noisy = rng.normal(size=(50, 6))
    r = R.sixd_to_mat(noisy)
    np.testing.assert_allclose(r @ np.swapaxes(r, -1, -2), np.broadcast_to(np.eye(3), r.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)
    a = noisy[:, :3] / np.linalg.norm(noisy[:, :3], axis=-1, keepdims=True)
    np.testing.assert_allclose(r[..., :, 0], a, atol=1e-12)


def test_mat_orthogonalize(rng):
    m = R.quat_to_mat(_random_quats(rng, (20,)))
    np.testing.assert_allclose(R.mat_orthogonalize(m), m, atol=1e-12)  # rotations are fixed points
    noisy = m + 0.05 * rng.normal(size=m.shape)
    o = R.mat_orthogonalize(noisy)
    np.testing.assert_allclose(o @ np.swapaxes(o, -1, -2), np.broadcast_to(np.eye(3), o.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(o), 1.0, atol=1e-12)
    for k in range(20):  # nearest orthogonal matrix = unitary factor of the polar decomposition
        u, _ = polar(noisy[k])
        np.testing.assert_allclose(o[k], u, atol=1e-10)
    # a reflection still gives a proper rotation (det +1), never a mirror
    refl = np.diag([1.0, 1.0, -1.0]) @ m
    assert np.allclose(np.linalg.det(R.mat_orthogonalize(refl)), 1.0)


# ---------------------------------------------------------------- torch twins

def test_torch_twins_match_numpy(rng):
    q = _random_quats(rng, (25,))
    np.testing.assert_allclose(R.quat_to_mat_torch(torch.from_numpy(q)).numpy(), R.quat_to_mat(q), atol=1e-12)
    d = rng.normal(size=(25, 6))
    np.testing.assert_allclose(R.sixd_to_mat_torch(torch.from_numpy(d)).numpy(), R.sixd_to_mat(d), atol=1e-12)
    aa = rng.normal(size=(25, 3))
    np.testing.assert_allclose(R.mat_from_axis_angle_torch(torch.from_numpy(aa)).numpy(),
                               Rotation.from_rotvec(aa).as_matrix(), atol=1e-12)


def test_sixd_torch_is_differentiable():
    d = torch.randn(8, 6, dtype=torch.float64, requires_grad=True)
    R.sixd_to_mat_torch(d).sum().backward()
    assert d.grad is not None and torch.isfinite(d.grad).all()


def test_closed_forms_agree_with_scipy():
    from scipy.spatial.transform import Rotation

    from perfcap.anim import rotations as R

    q = np.random.default_rng(1).normal(size=(500, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    m = R.quat_to_mat(q)
    np.testing.assert_allclose(R.mat_to_quat(m), np.where(q[:, :1] < 0, -q, q), atol=1e-12)
    for order in ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"):
        np.testing.assert_allclose(R.mat_to_euler(m, order), Rotation.from_matrix(m).as_euler(order), atol=1e-10)
        lock = R.euler_to_mat(np.array([[0.3, np.pi / 2, 0.2], [0.1, -np.pi / 2, -0.4]]), order)
        np.testing.assert_allclose(R.euler_to_mat(R.mat_to_euler(lock, order), order), lock, atol=1e-9)
