"""Corruption functions: what an optical capture does to clean markers.

All per-frame functions take markers ``[B, M, 3]`` (cm; ``B`` frames or samples) and a
``torch.Generator`` and return new tensors; occlusion is returned as a mask, the positions of occluded
markers are left for the caller to zero in the frame it works in.

- :func:`paper_noise` (Holden 2018): per frame ``alpha = min(|N(0, sigma)|, 2 sigma)`` for occlusion and
  for shift; each marker is occluded with probability ``alpha_o`` and shifted by ``U(-beta, beta)^3`` with
  probability ``alpha_s``.
- :func:`jitter`: isotropic Gaussian noise on every marker (camera noise, soft-tissue wobble).
- :func:`swap_labels`: with probability ``p`` per frame, a marker trades places with its nearest neighbour.
- :func:`gap_mask` (sequences): occlusion gaps whose lengths and per-marker missing rates follow real
  production statistics (``gap_statistics_production.npz``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from perfcap.config import shared_path
from perfcap.errors import PerfcapError


@dataclass
class PaperNoise:
    sigma_occlusion: float = 0.1
    sigma_shift: float = 0.1
    beta_cm: float = 50.0


def _alpha(batch: int, sigma: float, gen: torch.Generator) -> torch.Tensor:
    return torch.minimum(torch.randn(batch, 1, generator=gen).abs() * sigma, torch.tensor(2.0 * sigma))


def paper_noise(markers: torch.Tensor, gen: torch.Generator, noise: PaperNoise = PaperNoise()
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """Holden's noise function. Returns (shifted markers ``[B, M, 3]``, occluded ``[B, M]`` bool)."""
    b, m, _ = markers.shape
    a_o = _alpha(b, noise.sigma_occlusion, gen)
    a_s = _alpha(b, noise.sigma_shift, gen)
    occluded = torch.rand(b, m, generator=gen) < a_o
    shifted = torch.rand(b, m, generator=gen) < a_s
    shift = (torch.rand(b, m, 3, generator=gen) * 2 - 1) * noise.beta_cm
    return markers + shift * shifted[..., None].to(markers.dtype), occluded


def jitter(markers: torch.Tensor, gen: torch.Generator, sigma_cm: float = 0.3) -> torch.Tensor:
    """Isotropic Gaussian noise of ``sigma_cm`` on every marker."""
    return markers + sigma_cm * torch.randn(markers.shape, generator=gen, dtype=markers.dtype)


def swap_labels(markers: torch.Tensor, gen: torch.Generator, p: float = 0.05, max_dist_cm: float = 30.0
                ) -> torch.Tensor:
    """With probability ``p`` per frame, one random marker swaps position with its nearest neighbour
    (if closer than ``max_dist_cm``): the labelling error of a tracker between close markers."""
    b, m, _ = markers.shape
    out = markers.clone()
    rows = torch.nonzero(torch.rand(b, generator=gen) < p)[:, 0]
    if rows.numel() == 0:
        return out
    a = torch.randint(0, m, (rows.numel(),), generator=gen)
    d = torch.linalg.norm(markers[rows] - markers[rows, a][:, None], dim=-1)
    d[torch.arange(rows.numel()), a] = float("inf")
    dist, nb = d.min(dim=1)
    ok = dist < max_dist_cm
    rows, a, nb = rows[ok], a[ok], nb[ok]
    out[rows, a] = markers[rows, nb]
    out[rows, nb] = markers[rows, a]
    return out


# ---------------------------------------------------------------- real occlusion gaps (sequences)

@dataclass
class GapStatistics:
    missing_fraction: np.ndarray  # [P] per production marker, fraction of frames missing
    length_pmf: np.ndarray  # [P, L] per production marker, probability of each gap length (index = frames)

    @property
    def mean_length(self) -> np.ndarray:
        return (self.length_pmf * np.arange(self.length_pmf.shape[1])).sum(1)


def load_gap_statistics(path: str | Path | None = None) -> GapStatistics:
    """Per-marker gap statistics of real production captures (``missing_arr``, ``gap_arr``)."""
    p = Path(path) if path else shared_path("data", "mocap", "real", "gap_statistics_production.npz")
    try:
        z = np.load(p)
        missing, gaps = z["missing_arr"].astype(float), z["gap_arr"].astype(float)
    except (OSError, KeyError, ValueError) as e:
        raise PerfcapError(f"{p}: not a gap statistics file ({e})") from None
    frac = missing[:, 0] / np.maximum(missing[:, 1], 1)
    gaps[:, 0] = 0.0  # a gap has at least one frame
    keep = gaps.sum(1) > 0
    pmf = gaps[keep] / gaps[keep].sum(1, keepdims=True)
    return GapStatistics(frac[keep], pmf)


def gap_mask(frames: int, markers: int, stats: GapStatistics, rng: np.random.Generator,
             rate_scale: float = 1.0) -> np.ndarray:
    """Occlusion mask ``[frames, markers]`` with gaps drawn like real captures.

    Each marker borrows the statistics of a random production marker: its missing fraction (times
    ``rate_scale``) sets how many gaps there are, its gap-length distribution sets how long each is.
    """
    mask = np.zeros((frames, markers), dtype=bool)
    src = rng.integers(0, len(stats.missing_fraction), size=markers)
    lengths = np.arange(stats.length_pmf.shape[1])
    for m, p in enumerate(src):
        frac = min(stats.missing_fraction[p] * rate_scale, 0.9)
        if frac <= 0:
            continue
        n_gaps = rng.poisson(frac * frames / max(stats.mean_length[p], 1.0))
        for length in rng.choice(lengths, size=n_gaps, p=stats.length_pmf[p]):
            start = rng.integers(0, frames)
            mask[start:start + int(length), m] = True
    return mask


NOISE_KINDS = ("none", "paper", "jitter", "gaps", "swaps", "all")


def corrupt_sequence(clean: torch.Tensor, kind: str, seed: int = 0, gap_stats: GapStatistics | None = None
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """Corrupt a take's clean markers ``[F, M, 3]`` (cm) with one named noise model.

    ``kind``: ``none``; ``paper`` (Holden's per-frame occlusion and shifts); ``jitter`` (0.5 cm Gaussian);
    ``gaps`` (real-statistics occlusion gaps); ``swaps`` (label swaps, 5 % of frames); ``all`` (jitter,
    swaps, paper and gaps together). Returns (corrupted ``[F, M, 3]``, occluded ``[F, M]`` bool).
    """
    if kind not in NOISE_KINDS:
        raise PerfcapError(f"unknown noise {kind!r}; choose one of {', '.join(NOISE_KINDS)}")
    gen = torch.Generator().manual_seed(seed)
    x = clean.clone()
    occluded = torch.zeros(clean.shape[:2], dtype=torch.bool)
    if kind in ("jitter", "all"):
        x = jitter(x, gen, 0.5)
    if kind in ("swaps", "all"):
        x = swap_labels(x, gen, 0.05)
    if kind in ("paper", "all"):
        x, occluded = paper_noise(x, gen)
    if kind in ("gaps", "all"):
        stats = gap_stats or load_gap_statistics()
        occluded |= torch.from_numpy(gap_mask(clean.shape[0], clean.shape[1], stats, np.random.default_rng(seed)))
    return x, occluded
