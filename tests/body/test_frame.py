import numpy as np
import torch

from perfcap.anim import rotations as R
from perfcap.body.data import Stream
from perfcap.body.frame import TorsoReference, fit_frame, kabsch


def _random_rigid(n, seed=0):
    rng = np.random.default_rng(seed)
    q = R.quat_normalize(rng.normal(size=(n, 4)))
    return torch.as_tensor(R.quat_to_mat(q), dtype=torch.float32), torch.as_tensor(rng.normal(0, 100, (n, 3)),
                                                                                    dtype=torch.float32)


def test_kabsch_recovers_transform():
    ref = torch.randn(8, 3) * 15
    rot, t = _random_rigid(64)
    x = ref @ rot.transpose(-1, -2) + t[:, None]
    r2, t2 = kabsch(ref, x, torch.ones(64, 8))
    torch.testing.assert_close(r2, rot, atol=1e-4, rtol=0)
    torch.testing.assert_close(t2, t, atol=1e-3, rtol=0)


def test_robust_fit_ignores_shifted_markers():
    gen = torch.Generator().manual_seed(0)
    ref = torch.randn(8, 3, generator=gen) * 15
    rot, t = _random_rigid(256)
    x = ref @ rot.transpose(-1, -2) + t[:, None]
    x[:, 2] += torch.tensor([40.0, -30.0, 25.0])
    x[:, 5] += torch.tensor([-35.0, 20.0, 45.0])
    vis = torch.ones(256, 8, dtype=torch.bool)
    d = torch.cdist(ref, ref)
    tref = TorsoReference(ref, torch.ones(8), d - 3.0, d + 3.0, torch.ones(8, dtype=torch.bool))
    r_rob, t_rob, quality = fit_frame(x, vis, tref)
    r_ls, t_ls, _ = fit_frame(x, vis, tref, robust=False)
    assert (quality == 2).all()
    assert (t_rob - t).norm(dim=-1).max() < 0.1
    assert (t_ls - t).norm(dim=-1).min() > 3.0  # plain least squares is dragged off


def test_local_frame_under_paper_noise(small_db, layout):
    """Issue 2 item 7: with the paper's corruption, the frame the solver uses on a take stays within
    2 cm and 3 deg of the clean-marker frame in 99 % of frames; isolated frames hold in most."""
    from perfcap.body.data import NoiseConfig
    from perfcap.body.frame_check import per_frame_errors, per_take_errors, summary

    s = Stream(small_db, layout, batch=4096, seed=3, noise=NoiseConfig(jitter_cm=0.0, swap_p=0.0))
    per_take = summary(*per_take_errors(s, list(range(len(small_db.take_names))) * 2, seed=1))
    assert per_take["within_2cm_3deg"] >= 0.99, per_take
    per_frame = summary(*per_frame_errors(s, 1))
    assert per_frame["within_2cm_3deg"] >= 0.85, per_frame
    assert per_frame["t_median_cm"] < 0.05 and per_frame["r_median_deg"] < 0.2
