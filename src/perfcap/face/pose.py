"""Head pose and the pinhole camera, one convention for rendering, fitting and the rig CNN.

- The ICT head (:mod:`perfcap.face.ict`) is in centimetres, Y up, +Z out of the face; its origin is the
  pivot of head rotation (mid-head, between the ears).
- The camera frame is OpenCV's: x right, y down, z forward (into the scene), centimetres.
- Head pose is a rotation ``R_head`` in the head's own axes, ``R_head = R_Y(yaw) @ R_X(pitch) @ R_Z(roll)``
  (degrees on output: yaw > 0 turns the face towards the subject's left (+X, the side of landmark 16);
  pitch > 0 tilts the chin down; roll > 0 lifts the subject's left side, the head leaning towards the right
  shoulder), and a
  translation ``t`` of the head origin in the camera frame:
  ``x_cam = FRONTAL @ R_head @ x_head + t``. ``FRONTAL`` turns a face looking along +Z into one looking
  into the camera (down the camera's -z), so ``R_head = I`` is a face looking straight at the lens.
- Pixels: ``u = f * x / z + cx``, ``v = f * y / z + cy`` with ``f`` the focal length in pixels; pixel
  centres at integers.

Pose curves (the names in rig outputs): ``headYaw``, ``headPitch``, ``headRoll`` in degrees and ``headX``,
``headY``, ``headZ`` in centimetres (camera frame).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from perfcap.anim.rotations import euler_to_mat, mat_angle, mat_to_euler

FRONTAL = np.diag([1.0, -1.0, -1.0])
POSE_NAMES = ["headYaw", "headPitch", "headRoll", "headX", "headY", "headZ"]
ORDER = "YXZ"


def head_matrix(angles_deg: np.ndarray) -> np.ndarray:
    """``[..., 3]`` (yaw, pitch, roll) degrees -> ``R_head`` ``[..., 3, 3]``."""
    return euler_to_mat(np.deg2rad(np.asarray(angles_deg, float)), ORDER)


def head_angles(r_head: np.ndarray) -> np.ndarray:
    """``R_head`` ``[..., 3, 3]`` -> ``[..., 3]`` (yaw, pitch, roll) degrees."""
    return np.rad2deg(mat_to_euler(np.asarray(r_head, float), ORDER))


def rotation_error_deg(a_deg: np.ndarray, b_deg: np.ndarray) -> np.ndarray:
    """Geodesic angle in degrees between two head rotations given as (yaw, pitch, roll) ``[..., 3]``."""
    return np.rad2deg(mat_angle(head_matrix(a_deg), head_matrix(b_deg)))


def to_camera(v_head: np.ndarray, r_head: np.ndarray, t_cm: np.ndarray) -> np.ndarray:
    """Head-frame points ``[..., V, 3]`` cm -> camera frame ``[..., V, 3]`` cm (``R_head`` ``[..., 3, 3]``,
    ``t_cm`` ``[..., 3]``)."""
    m = FRONTAL @ np.asarray(r_head, float)
    return np.einsum("...ij,...vj->...vi", m, v_head) + np.asarray(t_cm, float)[..., None, :]


@dataclass
class Camera:
    """Pinhole camera: focal length and principal point in pixels, image size."""

    f_px: float
    cx: float
    cy: float
    width: int
    height: int

    @classmethod
    def default(cls, width: int, height: int, fov_deg: float = 55.0) -> "Camera":
        """The camera assumed for a video of unknown intrinsics: ``fov_deg`` across the longer side (a
        webcam), principal point at the centre."""
        f = 0.5 * max(width, height) / np.tan(np.deg2rad(fov_deg) / 2)
        return cls(float(f), (width - 1) / 2, (height - 1) / 2, int(width), int(height))

    def project(self, v_cam: np.ndarray) -> np.ndarray:
        """``[..., 3]`` camera-frame cm -> ``[..., 2]`` pixels."""
        v = np.asarray(v_cam, float)
        z = np.maximum(v[..., 2:3], 1e-6)
        return v[..., :2] / z * self.f_px + np.array([self.cx, self.cy])


def crop_view(camera: Camera, cx_px: float, cy_px: float, angle_rad: float) -> np.ndarray:
    """The rotation ``[3, 3]`` from the camera frame to the view of a crop: the camera turned to look
    straight at the crop's centre (the smallest turn), then rolled by the crop's angle. A head's rotation
    as the crop shows it is ``FRONTAL @ V @ FRONTAL @ R_head``; a network that sees only the crop can know
    no more (a face at the edge of a wide lens looks turned)."""
    d = np.array([(cx_px - camera.cx) / camera.f_px, (cy_px - camera.cy) / camera.f_px, 1.0])
    d /= np.linalg.norm(d)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(d, z)
    s, c = np.linalg.norm(axis), float(d @ z)
    if s < 1e-12:
        turn = np.eye(3)
    else:
        k = axis / s
        kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        turn = np.eye(3) + s * kx + (1 - c) * kx @ kx  # Rodrigues: takes d onto +z
    ca, sa = np.cos(angle_rad), np.sin(angle_rad)
    roll = np.array([[ca, sa, 0.0], [-sa, ca, 0.0], [0.0, 0.0, 1.0]])  # the crop's image rotation by -angle
    return roll @ turn


def head_in_view(r_head: np.ndarray, view: np.ndarray) -> np.ndarray:
    """``R_head`` ``[..., 3, 3]`` (camera frame) -> the rotation a crop with ``view`` (:func:`crop_view`) shows."""
    return FRONTAL @ view @ FRONTAL @ r_head


def head_from_view(r_view: np.ndarray, view: np.ndarray) -> np.ndarray:
    """Inverse of :func:`head_in_view`."""
    return FRONTAL @ np.swapaxes(view, -1, -2) @ FRONTAL @ r_view


def solve_translation(points_head: np.ndarray, r_head: np.ndarray, pixels: np.ndarray, camera: Camera,
                      weights: np.ndarray | None = None) -> np.ndarray:
    """The head translation ``t [3]`` cm that best projects head-frame points ``[K, 3]`` (rotated by
    ``R_head``) onto ``pixels [K, 2]``: linear least squares in ``t`` (perspective made linear by
    multiplying through by depth), ``weights [K]`` per point."""
    x = points_head @ (FRONTAL @ r_head).T
    du, dv = pixels[:, 0] - camera.cx, pixels[:, 1] - camera.cy
    f = camera.f_px
    zeros = np.zeros(len(x))
    a = np.concatenate([np.stack([np.full(len(x), f), zeros, -du], 1), np.stack([zeros, np.full(len(x), f), -dv], 1)])
    b = np.concatenate([du * x[:, 2] - f * x[:, 0], dv * x[:, 2] - f * x[:, 1]])
    if weights is not None:
        w = np.concatenate([weights, weights])
        a, b = a * w[:, None], b * w
    return np.linalg.lstsq(a, b, rcond=None)[0]
