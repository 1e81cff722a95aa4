"""How well the local frame holds under corruption (issue 2, item 7).

Both measures compare the robust fit on corrupted markers with the same fit on the clean markers
(all visible, same actor and marker configuration):

- :func:`per_frame_errors`: independent database frames, each corrupted and fitted alone (what the
  training stream does);
- :func:`per_take_errors`: whole takes corrupted frame by frame and fitted as the solver does, where
  frames the pelvis markers cannot fix are interpolated from exact neighbours up to ``max_gap_s`` away.
"""

from __future__ import annotations

import numpy as np
import torch

from perfcap.body.corrupt import paper_noise
from perfcap.body.data import Stream
from perfcap.body.frame import fit_frame
from perfcap.body.synth import lbs


def frame_errors(rot_a, t_a, rot_b, t_b) -> tuple[np.ndarray, np.ndarray]:
    """Translation (cm) and rotation (deg) differences ``[B]`` between two frame batches."""
    t = (t_a - t_b).norm(dim=-1)
    tr = (rot_a.transpose(-1, -2) @ rot_b).diagonal(dim1=-2, dim2=-1).sum(-1)
    return t.numpy(), torch.rad2deg(torch.arccos(((tr - 1) / 2).clamp(-1, 1))).numpy()


def per_frame_errors(stream: Stream, batches: int) -> tuple[np.ndarray, np.ndarray]:
    ts, rs = [], []
    torso = stream.torso
    for _ in range(batches):
        w = stream.sample_world()
        ones = torch.ones(w["clean"].shape[0], len(torso), dtype=torch.bool)
        c_rot, c_t, _ = fit_frame(w["clean"][:, torso], ones, w["reference"], robust=False)
        t, r = frame_errors(c_rot, c_t, w["frame_rot"], w["frame_t"])
        ts.append(t)
        rs.append(r)
    return np.concatenate(ts), np.concatenate(rs)


def per_take_errors(stream: Stream, takes: list[int], seed: int = 0, max_gap_s: float = 0.1
                    ) -> tuple[np.ndarray, np.ndarray]:
    from perfcap.body.solve import local_frames

    gen = torch.Generator().manual_seed(seed)
    db, torso = stream.db, stream.torso
    batch = stream.batch
    stream.batch = 1
    ts, rs = [], []
    try:
        for k in takes:
            idx = torch.from_numpy(db.take_frames(int(k)))
            w = stream.sample_world()  # one sampled actor and marker configuration for the take
            scale = w["scale"].expand(len(idx), -1)
            g_rot, g_pos = stream.pose(idx, scale)
            clean = lbs(g_rot, g_pos, stream.layout.joints, stream.weights, w["config"].expand(len(idx), -1, -1, -1))
            x, occluded = paper_noise(clean, gen)
            ref = stream.frame_reference(scale[:1, stream.ref_joint], w["config"])
            ref = type(ref)(ref.positions[0], ref.weights[0], ref.lo[0], ref.hi[0], ref.rigid)
            ones = torch.ones(len(idx), len(torso), dtype=torch.bool)
            c_rot, c_t, _ = fit_frame(clean[:, torso], ones, ref, robust=False)
            rot, t = local_frames(x, ~occluded, torso, ref, max_gap=int(round(max_gap_s * db.fps)))
            te, re = frame_errors(c_rot, c_t, rot, t)
            ts.append(te)
            rs.append(re)
    finally:
        stream.batch = batch
    return np.concatenate(ts), np.concatenate(rs)


def summary(t: np.ndarray, r: np.ndarray) -> dict:
    return {"frames": int(len(t)), "within_2cm_3deg": float(((t < 2.0) & (r < 3.0)).mean()),
            **{f"t_{k}_cm": float(v) for k, v in (("median", np.median(t)), ("p99", np.percentile(t, 99)))},
            **{f"r_{k}_deg": float(v) for k, v in (("median", np.median(r)), ("p99", np.percentile(r, 99)))}}
