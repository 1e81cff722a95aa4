import numpy as np
import pytest
import torch

from perfcap.body import corrupt as C
from perfcap.errors import PerfcapError


def _expected_alpha(sigma: float) -> float:
    z = np.abs(np.random.default_rng(0).normal(0, sigma, 1_000_000))
    return float(np.minimum(z, 2 * sigma).mean())


def test_paper_noise_rates_and_bounds(gen):
    x = torch.zeros(20000, 41, 3)
    y, occ = C.paper_noise(x, gen, C.PaperNoise(0.1, 0.1, 50.0))
    shifted = (y != 0).any(-1)
    assert abs(occ.float().mean().item() - _expected_alpha(0.1)) < 0.003
    assert abs(shifted.float().mean().item() - _expected_alpha(0.1)) < 0.003
    assert y.abs().max() <= 50.0
    # alpha is capped at 2 sigma: no frame occludes far more than 20 % of markers on average
    assert occ.float().mean(1).quantile(0.999) < 0.45


def test_swap_labels_exchanges_positions(gen):
    x = torch.randn(500, 41, 3) * 20
    y = C.swap_labels(x, gen, p=1.0, max_dist_cm=1e9)
    changed = (y != x).any(-1)
    assert (changed.sum(1) == 2).all()  # exactly one pair per frame
    np.testing.assert_allclose(torch.sort(y.sum(-1), 1).values, torch.sort(x.sum(-1), 1).values, atol=1e-5)


def test_gap_mask_follows_real_statistics(rng):
    stats = C.load_gap_statistics()
    mask = C.gap_mask(20000, 200, stats, rng)
    frac = mask.mean()
    assert 0.3 * stats.missing_fraction.mean() < frac < 3 * stats.missing_fraction.mean()
    lengths = []
    for m in range(mask.shape[1]):
        col = np.concatenate([[0], mask[:, m].astype(int), [0]])
        d = np.diff(col)
        lengths += list(np.nonzero(d == -1)[0] - np.nonzero(d == 1)[0])
    # production gaps: median 6 frames, long tail (mean 55.6); merged overlaps only lengthen them
    assert 3 <= np.median(lengths) <= 20
    assert np.mean(lengths) > 2 * np.median(lengths)


def test_corrupt_sequence_kinds():
    clean = torch.randn(300, 41, 3) * 30
    x, occ = C.corrupt_sequence(clean, "none")
    assert torch.equal(x, clean) and not occ.any()
    x, occ = C.corrupt_sequence(clean, "all", seed=1)
    assert occ.any() and (x - clean).abs().max() > 1
    with pytest.raises(PerfcapError, match="unknown noise"):
        C.corrupt_sequence(clean, "wobble")
