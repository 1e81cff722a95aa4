"""Training augmentation: where the crop lands (scale, roll, shift) and what the picture looks like
(light, colour, gamma, blur, noise, compression, resolution, occlusion, shading).

Geometry is applied by perturbing the crop (the landmarks follow through the same matrix, so they stay
exact); appearance is applied to the RGB crop before it becomes the network's grayscale input. Every
function takes a ``numpy.random.Generator`` so runs are reproducible.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from perfcap.face.crop import Crop


@dataclass
class AugmentConfig:
    """Strengths; ``AugmentConfig.off()`` gives none (only the small crop jitter tracking itself makes)."""

    shift: float = 0.08  # crop centre shift, fraction of crop size (uniform +-)
    scale: float = 0.15  # crop size factor, log-uniform in [1/(1+s), 1+s]
    roll_deg: float = 20.0
    p_photo: float = 0.9  # chance to apply appearance changes at all
    gain: tuple[float, float] = (0.35, 1.7)  # brightness multiplier
    bias: float = 40.0  # added level (0..255 scale), uniform +-
    gamma: tuple[float, float] = (0.5, 2.0)
    channel: float = 0.5  # per-channel gain spread (recolouring), log-uniform +-
    p_blur: float = 0.3
    blur_sigma: float = 2.5  # crop pixels
    p_noise: float = 0.3
    noise_sigma: float = 14.0
    p_jpeg: float = 0.3
    jpeg_quality: tuple[int, int] = (8, 60)
    p_lowres: float = 0.25
    lowres: tuple[float, float] = (0.25, 0.7)  # downscale factor before scaling back
    p_occlude: float = 0.25
    occlude: tuple[float, float] = (0.15, 0.45)  # side of the occluder, fraction of the crop
    p_shade: float = 0.3  # a linear light gradient across the face

    @staticmethod
    def off() -> "AugmentConfig":
        return AugmentConfig(shift=0.03, scale=0.04, roll_deg=3.0, p_photo=0.0, p_blur=0, p_noise=0, p_jpeg=0,
                             p_lowres=0, p_occlude=0, p_shade=0)


def jitter_crop(c: Crop, cfg: AugmentConfig, rng: np.random.Generator) -> Crop:
    """A randomly shifted, scaled and rolled version of crop ``c``."""
    s = c.size * float(np.exp(rng.uniform(-np.log1p(cfg.scale), np.log1p(cfg.scale))))
    dx, dy = rng.uniform(-cfg.shift, cfg.shift, 2) * c.size
    return Crop(c.cx + dx, c.cy + dy, s, c.angle + np.deg2rad(rng.uniform(-cfg.roll_deg, cfg.roll_deg)))


def to_gray(rgb: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """``[..., 3]`` -> ``[...]`` float32 luminance (BT.601 weights unless given)."""
    w = np.array([0.299, 0.587, 0.114], np.float32) if weights is None else np.asarray(weights, np.float32)
    return rgb.astype(np.float32) @ w


def photometric(rgb: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """Appearance changes of an RGB ``uint8`` crop ``[S, S, 3]`` -> float32 gray ``[S, S]`` in 0..255."""
    s = rgb.shape[0]
    if rng.random() >= cfg.p_photo:
        return to_gray(rgb)
    x = rgb.astype(np.float32)
    # recolour: per-channel gains, then light level, gamma
    x *= np.exp(rng.uniform(-cfg.channel, cfg.channel, 3)).astype(np.float32)
    g = to_gray(x)
    g = g * rng.uniform(*cfg.gain) + rng.uniform(-cfg.bias, cfg.bias)
    if rng.random() < cfg.p_shade:
        a = rng.uniform(0, 2 * np.pi)
        ramp = (np.cos(a) * np.linspace(-1, 1, s)[None, :] + np.sin(a) * np.linspace(-1, 1, s)[:, None])
        g = g * (1 + rng.uniform(0.2, 0.6) * ramp.astype(np.float32))
    g = np.clip(g, 0, 255)
    g = 255.0 * (g / 255.0) ** rng.uniform(*cfg.gamma)
    if rng.random() < cfg.p_lowres:
        f = rng.uniform(*cfg.lowres)
        small = cv2.resize(g, (max(8, int(s * f)),) * 2, interpolation=cv2.INTER_AREA)
        g = cv2.resize(small, (s, s), interpolation=cv2.INTER_LINEAR)
    if rng.random() < cfg.p_blur:
        g = cv2.GaussianBlur(g, (0, 0), rng.uniform(0.5, cfg.blur_sigma))
    if rng.random() < cfg.p_occlude:
        w, h = (rng.uniform(*cfg.occlude, 2) * s).astype(int)
        x0, y0 = rng.integers(0, s - w), rng.integers(0, s - h)
        if rng.random() < 0.5:
            g[y0 : y0 + h, x0 : x0 + w] = rng.uniform(0, 255)
        else:
            g[y0 : y0 + h, x0 : x0 + w] = rng.uniform(0, 255, (h, w))
    if rng.random() < cfg.p_noise:
        g = g + rng.normal(0, rng.uniform(2, cfg.noise_sigma), g.shape).astype(np.float32)
    g = np.clip(g, 0, 255)
    if rng.random() < cfg.p_jpeg:
        q = int(rng.integers(*cfg.jpeg_quality))
        ok, enc = cv2.imencode(".jpg", g.astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, q])
        g = cv2.imdecode(enc, cv2.IMREAD_GRAYSCALE).astype(np.float32)
    return g.astype(np.float32)


def normalize(gray: np.ndarray) -> np.ndarray:
    """0..255 gray -> network input, per-crop standardised (robust to global light changes)."""
    g = np.asarray(gray, np.float32)
    if g.ndim == 2:  # the tracking hot path: OpenCV is ~10x faster than numpy's reductions here
        m, sd = cv2.meanStdDev(g)
        return (g - np.float32(m[0, 0])) * np.float32(1.0 / (sd[0, 0] + 8.0))
    m, sd = g.mean(axis=(-2, -1), keepdims=True), g.std(axis=(-2, -1), keepdims=True)
    return (g - m) / (sd + 8.0)


# ---- conditions used by the robustness evaluation (fixed, not random): full-frame RGB uint8 -> same


def condition(rgb: np.ndarray, name: str) -> np.ndarray:
    """A strong, fixed change of conditions applied to a whole frame: ``darker``, ``blurred``,
    ``recolored``, ``rescaled`` (downscaled to 35 % and back up: a low-resolution camera) or ``none``."""
    if name == "none":
        return rgb
    x = rgb.astype(np.float32)
    if name == "darker":
        x = 255.0 * (x * 0.35 / 255.0) ** 1.3
    elif name == "blurred":
        x = cv2.GaussianBlur(x, (0, 0), 2.5)
    elif name == "recolored":
        x = x * np.array([1.5, 0.8, 0.45], np.float32) + np.array([10, 0, -10], np.float32)
    elif name == "rescaled":
        h, w = rgb.shape[:2]
        x = cv2.resize(cv2.resize(x, (int(w * 0.35), int(h * 0.35)), interpolation=cv2.INTER_AREA), (w, h))
    else:
        raise ValueError(f"unknown condition {name}")
    return np.clip(x, 0, 255).astype(np.uint8)


CONDITIONS = ("none", "darker", "blurred", "recolored", "rescaled")
