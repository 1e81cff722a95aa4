"""Rotations as tiny pure functions on arrays, batched over leading axes.

Conventions (the whole project uses them):
- quaternions ``[..., 4]`` as ``(w, x, y, z)``, unit norm;
- rotation matrices ``[..., 3, 3]`` acting on column vectors: ``v' = R @ v``;
- Euler angles ``[..., 3]`` in radians, listed in the order of ``order`` (e.g. ``"ZXY"``), intrinsic:
  ``R = R_Z(a0) @ R_X(a1) @ R_Y(a2)``, the BVH convention for ``CHANNELS Zrotation Xrotation Yrotation``;
- 6D ``[..., 6]``: the first two columns of the matrix (Zhou et al. 2019), ``[c0, c1]``.

Numpy functions take numpy arrays; the ``*_torch`` ones are the differentiable twins used in training.
"""

from __future__ import annotations

import numpy as np
import torch


def _check_order(order: str) -> str:
    order = order.upper()
    if len(order) != 3 or set(order) - set("XYZ") or order[0] == order[1] or order[1] == order[2]:
        raise ValueError(f"bad Euler order {order!r}: three of X, Y, Z, no axis twice in a row")
    return order


# ---------------------------------------------------------------- quaternions (numpy)

def quat_normalize(q: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    return q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), eps)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` (apply ``b`` first, then ``a``)."""
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def quat_inv(q: np.ndarray) -> np.ndarray:
    return q * np.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors ``v [..., 3]`` by quaternions ``q [..., 4]``."""
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def quat_from_axis_angle(axis: np.ndarray, angle_rad: np.ndarray) -> np.ndarray:
    axis = axis / np.maximum(np.linalg.norm(axis, axis=-1, keepdims=True), 1e-12)
    half = 0.5 * np.asarray(angle_rad)[..., None]
    return np.concatenate([np.cos(half), np.sin(half) * axis], axis=-1)


def quat_angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Geodesic angle in radians between rotations ``a`` and ``b`` ``[..., 4]`` (sign-invariant)."""
    d = np.abs(np.sum(quat_normalize(a) * quat_normalize(b), axis=-1))
    return 2.0 * np.arccos(np.clip(d, 0.0, 1.0))


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    q = quat_normalize(q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], axis=-1).reshape(q.shape[:-1] + (3, 3))


def mat_to_quat(m: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` to quaternions ``[..., 4]`` with ``w >= 0``.

    Shepperd's method: of the four ways to read the quaternion off the matrix, each element uses the
    one whose pivot (``4 w^2`` or ``4 x^2``, ...) is largest, so no division is near zero."""
    m = np.asarray(m, dtype=np.float64)
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    pivots = np.stack([m00 + m11 + m22, m00 - m11 - m22, m11 - m00 - m22, m22 - m00 - m11], axis=-1)
    k = np.argmax(pivots, axis=-1)
    r = np.sqrt(np.maximum(1.0 + np.take_along_axis(pivots, k[..., None], -1)[..., 0], 1e-30))
    d = lambda a, b: m[..., a, b]  # noqa: E731
    cands = np.stack([  # [..., 4 ways, 4] each scaled by 2 r (the pivot component's 2 r^2 / r)
        np.stack([r * r, d(2, 1) - d(1, 2), d(0, 2) - d(2, 0), d(1, 0) - d(0, 1)], -1),
        np.stack([d(2, 1) - d(1, 2), r * r, d(0, 1) + d(1, 0), d(0, 2) + d(2, 0)], -1),
        np.stack([d(0, 2) - d(2, 0), d(0, 1) + d(1, 0), r * r, d(1, 2) + d(2, 1)], -1),
        np.stack([d(1, 0) - d(0, 1), d(0, 2) + d(2, 0), d(1, 2) + d(2, 1), r * r], -1)], axis=-2)
    q = np.take_along_axis(cands, k[..., None, None], -2)[..., 0, :] / (2.0 * r[..., None])
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


# ---------------------------------------------------------------- Euler (any order)

def euler_to_quat(angles_rad: np.ndarray, order: str) -> np.ndarray:
    """Intrinsic Euler angles ``[..., 3]`` (radians, listed in ``order``) to quaternions ``[..., 4]``."""
    order = _check_order(order)
    axes = {"X": np.array([1.0, 0, 0]), "Y": np.array([0, 1.0, 0]), "Z": np.array([0, 0, 1.0])}
    q = quat_from_axis_angle(axes[order[0]], angles_rad[..., 0])
    q = quat_mul(q, quat_from_axis_angle(axes[order[1]], angles_rad[..., 1]))
    return quat_mul(q, quat_from_axis_angle(axes[order[2]], angles_rad[..., 2]))


def euler_to_mat(angles_rad: np.ndarray, order: str) -> np.ndarray:
    return quat_to_mat(euler_to_quat(angles_rad, order))


def mat_to_euler(m: np.ndarray, order: str) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` to intrinsic Euler angles ``[..., 3]`` in radians.

    Tait-Bryan orders (three different axes, BVH's) in closed form: with ``R = R_a R_b R_c`` about axes
    ``i, j, k`` and ``s`` the parity of ``(i, j, k)``, ``b = atan2(s R_ik, |(R_ii, R_ij)|)``,
    ``a = atan2(-s R_jk, R_kk)``, ``c = atan2(-s R_ij, R_ii)``; at gimbal lock ``c = 0`` and ``a``
    takes the whole turn. Proper Euler
    orders (``ZXZ``) go through scipy."""
    order = _check_order(order)
    shape = m.shape[:-2]
    if len(set(order)) == 3:
        i, j, k = ("XYZ".index(a) for a in order)
        sgn = 1.0 if (i, j, k) in ((0, 1, 2), (1, 2, 0), (2, 0, 1)) else -1.0
        m = np.asarray(m, dtype=np.float64)
        cb = np.hypot(m[..., i, i], m[..., i, j])  # |cos b|, well conditioned where asin is not
        b = np.arctan2(sgn * m[..., i, k], cb)
        lock = cb < 1e-9
        a = np.where(lock, np.arctan2(sgn * m[..., k, j], m[..., j, j]), np.arctan2(-sgn * m[..., j, k], m[..., k, k]))
        c = np.where(lock, 0.0, np.arctan2(-sgn * m[..., i, j], m[..., i, i]))
        return np.stack([a, b, c], axis=-1)
    import warnings

    from scipy.spatial.transform import Rotation

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gimbal lock: scipy warns and still returns a valid solution
        e = Rotation.from_matrix(m.reshape(-1, 3, 3)).as_euler(order)
    return e.reshape(shape + (3,))


def quat_to_euler(q: np.ndarray, order: str) -> np.ndarray:
    return mat_to_euler(quat_to_mat(q), order)


# ---------------------------------------------------------------- 6D and orthogonalization

def mat_to_sixd(m: np.ndarray) -> np.ndarray:
    """``[..., 3, 3]`` to ``[..., 6]``: first column then second column."""
    return np.concatenate([m[..., :, 0], m[..., :, 1]], axis=-1)


def sixd_to_mat(d: np.ndarray) -> np.ndarray:
    """``[..., 6]`` to rotation matrices by Gram-Schmidt."""
    a, b = d[..., :3], d[..., 3:]
    c0 = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12)
    b = b - np.sum(c0 * b, axis=-1, keepdims=True) * c0
    c1 = b / np.maximum(np.linalg.norm(b, axis=-1, keepdims=True), 1e-12)
    c2 = np.cross(c0, c1)
    return np.stack([c0, c1, c2], axis=-1)


def _orthogonalize_svd(m: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt))
    u = u.copy()
    u[..., :, 2] *= d[..., None]
    return u @ vt


def mat_orthogonalize(m: np.ndarray, iters: int = 5) -> np.ndarray:
    """Nearest rotation (Frobenius) to each ``[..., 3, 3]`` matrix.

    Near-rotations (a filtered rotation track) take Bjorck's iteration ``X <- X (3 I - X^T X) / 2``,
    which converges quadratically to the polar factor, the nearest orthogonal matrix, at a fraction of
    an SVD's cost; any matrix it leaves unconverged or reflected goes through the SVD with ``det = +1``."""
    m = np.asarray(m, dtype=np.float64)
    xt = torch.from_numpy(m.reshape(-1, 3, 3))  # torch: batched 3x3 products several times numpy's speed
    eye = torch.eye(3, dtype=xt.dtype)
    for _ in range(iters):
        xt = xt @ (1.5 * eye - 0.5 * (xt.transpose(-1, -2) @ xt))
    off = (xt.transpose(-1, -2) @ xt - eye).abs().amax((-1, -2))
    bad = (~(off < 1e-10) | (torch.linalg.det(xt) < 0)).numpy().reshape(m.shape[:-2])
    x = xt.numpy().reshape(m.shape)
    if bad.any():
        x[bad] = _orthogonalize_svd(m[bad])
    return x


def mat_angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Geodesic angle in radians between rotation matrices ``[..., 3, 3]``."""
    tr = np.einsum("...ij,...ij->...", a, b)
    return np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0))


# ---------------------------------------------------------------- torch twins

def quat_to_mat_torch(q: torch.Tensor) -> torch.Tensor:
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape(q.shape[:-1] + (3, 3))


def sixd_to_mat_torch(d: torch.Tensor) -> torch.Tensor:
    a, b = d[..., :3], d[..., 3:]
    c0 = a / a.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    b = b - (c0 * b).sum(-1, keepdim=True) * c0
    c1 = b / b.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return torch.stack([c0, c1, torch.linalg.cross(c0, c1)], dim=-1)


def mat_from_axis_angle_torch(aa: torch.Tensor) -> torch.Tensor:
    """Axis-angle vectors ``[..., 3]`` (radians) to matrices ``[..., 3, 3]`` (Rodrigues)."""
    angle = aa.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    axis = aa / angle
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(aa.shape[:-1] + (3, 3))
    s, c = torch.sin(angle)[..., None], torch.cos(angle)[..., None]
    eye = torch.eye(3, dtype=aa.dtype, device=aa.device).expand(k.shape)
    return eye + s * k + (1 - c) * (k @ k)


def rotvec_exp_and_right_jacobian_torch(theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotation vectors ``[..., 3]`` (rad) to ``exp([theta]x)`` and the right Jacobian ``J_r(theta)``,
    both ``[..., 3, 3]`` (``exp(theta + d) ~ exp(theta) exp(J_r d)``): what a solver that perturbs
    rotations on the right needs (the marker fit, the baseline)."""
    a2 = (theta * theta).sum(-1)[..., None, None]
    a = torch.sqrt(a2)
    small = a < 1e-4
    a_safe = torch.where(small, torch.ones_like(a), a)
    # Taylor series below 1e-4 rad: the closed forms lose all precision there in float32.
    s1 = torch.where(small, 1.0 - a2 / 6.0, torch.sin(a_safe) / a_safe)
    c1 = torch.where(small, 0.5 - a2 / 24.0, (1.0 - torch.cos(a_safe)) / a_safe ** 2)
    s3 = torch.where(small, 1.0 / 6.0 - a2 / 120.0, (a_safe - torch.sin(a_safe)) / a_safe ** 3)
    x, y, z = theta.unbind(-1)
    o = torch.zeros_like(x)
    k = torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(theta.shape[:-1] + (3, 3))
    k2 = k @ k
    eye = torch.eye(3, dtype=theta.dtype)
    return eye + s1 * k + c1 * k2, eye - c1 * k + s3 * k2
