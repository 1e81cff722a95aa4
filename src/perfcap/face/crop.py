"""Face crops: a similarity transform (centre, size, roll angle) from landmarks to a square network input.

A crop is ``(cx, cy, size, angle)``: centre in pixels, side length in source pixels, roll in radians (the
angle of the line from the subject's right outer eye corner to the left one). The affine matrix ``M``
``[2, 3]`` maps source pixel coordinates to crop pixel coordinates of an ``out x out`` crop, so the face
is upright, centred and the same size in every crop. Tracking takes the crop of frame ``t`` from the
landmarks of frame ``t-1`` (:class:`CropStabilizer` smooths it over time), and needs a detector only on the
first frame and after a loss (:func:`search_windows`, scored by the tracking network itself: OpenCV 5's
wheel no longer ships the Haar cascade classifier).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

MARGIN = 1.45  # crop side / max(landmark box width, height)


@dataclass
class Crop:
    cx: float
    cy: float
    size: float
    angle: float = 0.0

    def as_array(self) -> np.ndarray:
        return np.array([self.cx, self.cy, self.size, self.angle], float)


def crop_from_points(points: np.ndarray, eyes: tuple[int, int] | None = (36, 45), margin: float = MARGIN) -> Crop:
    """The crop that frames ``points`` ``[K, 2]``: box centre, ``margin`` x the longer box side, eye roll."""
    p = np.asarray(points, float)
    lo, hi = p.min(0), p.max(0)
    c = (lo + hi) / 2
    ang = 0.0
    if eyes is not None and p.shape[0] > max(eyes):
        d = p[eyes[1]] - p[eyes[0]]
        ang = float(np.arctan2(d[1], d[0]))
    # size measured in the face's own frame (so a rolled face does not look bigger)
    r = np.array([[np.cos(ang), np.sin(ang)], [-np.sin(ang), np.cos(ang)]])
    q = (p - c) @ r.T
    ext = q.max(0) - q.min(0)
    cq = (q.max(0) + q.min(0)) / 2
    c = c + cq @ r
    return Crop(float(c[0]), float(c[1]), float(max(ext) * margin), ang)


def crop_matrix(crop: Crop, out: int) -> np.ndarray:
    """``[2, 3]`` affine: source pixel -> crop pixel (pixel centres at integers in both)."""
    s = out / crop.size
    ca, sa = np.cos(crop.angle) * s, np.sin(crop.angle) * s
    # rotate by -angle about the centre, scale, move the centre to the crop centre
    m = np.array([[ca, sa, 0.0], [-sa, ca, 0.0]])
    c_out = (out - 1) / 2
    m[:, 2] = np.array([c_out, c_out]) - m[:, :2] @ np.array([crop.cx, crop.cy])
    return m


def warp(img: np.ndarray, m: np.ndarray, out: int) -> np.ndarray:
    """Resample ``img`` (``[H, W]`` or ``[H, W, C]`` uint8) through ``m`` into ``[out, out(, C)]``."""
    return cv2.warpAffine(img, m, (out, out), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def to_crop(points: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``[..., 2]`` source pixels -> crop pixels."""
    return np.asarray(points) @ m[:, :2].T + m[:, 2]


def from_crop(points: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``[..., 2]`` crop pixels -> source pixels (inverse of :func:`to_crop`)."""
    (a, b), (c, d) = m[0, :2], m[1, :2]
    det = a * d - b * c
    inv = np.array([[d, -b], [-c, a]]) / det  # 2x2 inverse by hand: np.linalg.inv costs ~0.1 ms here
    return (np.asarray(points) - m[:, 2]) @ inv.T


class CropStabilizer:
    """Smooth crops over time: exponential smoothing of centre, size and angle, with a dead zone so a
    still face keeps a still crop. ``reset()`` after a loss."""

    def __init__(self, centre_alpha: float = 0.6, size_alpha: float = 0.2, dead_zone: float = 0.01):
        self.ca, self.sa, self.dz = centre_alpha, size_alpha, dead_zone
        self.cur: Crop | None = None

    def reset(self) -> None:
        self.cur = None

    def update(self, target: Crop) -> Crop:
        if self.cur is None:  # a copy is returned, never the state itself, which later updates change
            self.cur = Crop(target.cx, target.cy, target.size, target.angle)
            return Crop(target.cx, target.cy, target.size, target.angle)
        c = self.cur
        d = np.array([target.cx - c.cx, target.cy - c.cy])
        if np.linalg.norm(d) > self.dz * c.size:
            c.cx += self.ca * d[0]
            c.cy += self.ca * d[1]
        if abs(target.size - c.size) > self.dz * c.size:
            c.size += self.sa * (target.size - c.size)
        da = (target.angle - c.angle + np.pi) % (2 * np.pi) - np.pi
        if abs(da) > self.dz:
            c.angle += self.sa * da
        return Crop(c.cx, c.cy, c.size, c.angle)


def search_windows(width: int, height: int, sizes: tuple[float, ...] = (0.45, 0.6, 0.8, 1.05),
                   stride: float = 0.2) -> list[Crop]:
    """Candidate square crops over a ``width x height`` frame for face search: sides ``sizes`` x the
    frame height, centres every ``stride`` x side. The tracker scores them with its own network."""
    out = []
    for f in sizes:
        s = f * height
        st = stride * s
        for cy in np.arange(s * 0.35, height - s * 0.35 + 1e-6, st):
            for cx in np.arange(s * 0.35, width - s * 0.35 + 1e-6, st):
                out.append(Crop(float(cx), float(cy), float(s), 0.0))
    return out
