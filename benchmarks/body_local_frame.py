"""Local reference frame under the paper's corruption vs the frame from clean markers (issue 2, item 7).

Prints translation (cm) and rotation (deg) error percentiles of the robust torso fit on corrupted markers
against a Kabsch fit of the same torso markers when clean, over N database frames.

    python benchmarks/body_local_frame.py [--database cache/bandai.npz] [--samples 100000]
"""

import argparse
import time

import numpy as np
import torch

from perfcap.body.data import Stream, load_database
from perfcap.body.frame import fit_frame
from perfcap.body.layout import read_layout


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--database", default="cache/bandai.npz")
    ap.add_argument("--layout", default=None)
    ap.add_argument("--samples", type=int, default=100_000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    db = load_database(args.database)
    stream = Stream(db, read_layout(args.layout), batch=2048, seed=args.seed)
    t_err, r_err, fails = [], [], 0
    t0 = time.time()
    for _ in range(max(1, args.samples // stream.batch)):
        w = stream.sample_world()
        torso = stream.torso
        ones = torch.ones(w["clean"].shape[0], len(torso), dtype=torch.bool)
        c_rot, c_t, _ = fit_frame(w["clean"][:, torso], ones, w["reference"], robust=False)
        _, _, ok = fit_frame(w["markers"][:, torso], w["visible"][:, torso], w["reference"])
        fails += int((~ok).sum())
        t_err.append((w["frame_t"] - c_t).norm(dim=-1))
        rel = c_rot.transpose(-1, -2) @ w["frame_rot"]
        tr = rel.diagonal(dim1=-2, dim2=-1).sum(-1)
        r_err.append(torch.rad2deg(torch.arccos(((tr - 1) / 2).clamp(-1, 1))))
    t, r = torch.cat(t_err).numpy(), torch.cat(r_err).numpy()
    n = len(t)
    print(f"local frame vs clean-marker frame, paper noise, {n} frames ({time.time() - t0:.1f} s)")
    for name, v, unit in (("translation", t, "cm"), ("rotation", r, "deg")):
        print(f"  {name:11s} mean {v.mean():.3f} {unit}  median {np.median(v):.3f}  p90 {np.percentile(v, 90):.3f}"
              f"  p99 {np.percentile(v, 99):.3f}  max {v.max():.2f}")
    both = (t < 2.0) & (r < 3.0)
    print(f"  frames within 2 cm and 3 deg: {both.mean() * 100:.2f} %   fits with < 3 torso inliers: {fails}")


if __name__ == "__main__":
    main()
