#!/usr/bin/env python
"""Make the built-in demo take ``src/perfcap/data/demo/demo_take.bvh`` (no ../shared needed to run the demo).

The take is *synthesized*, not copied: a statistical motion model of the Bandai database (per-joint mean
local rotation plus the leading principal components of the rotation vectors around it), driven by
smooth sums of sinusoids, with the root walking a slow arc. It exercises the solver on plausible,
full-body motion while shipping no captured frames.

    .venv/bin/python scripts/make_demo_take.py [--database cache/bandai.npz] [--frames 150] [--seed 3]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from perfcap.anim import rotations as R  # noqa: E402
from perfcap.anim.bvh import Bvh, pose_to_channels, write_bvh  # noqa: E402
from perfcap.body.data import load_database  # noqa: E402

OUT = Path(__file__).resolve().parents[1] / "src" / "perfcap" / "data" / "demo" / "demo_take.bvh"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--database", default="cache/bandai.npz")
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--components", type=int, default=6)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("-o", "--output", default=str(OUT))
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    db = load_database(args.database)
    skel, root = db.skeleton, db.root_joint
    idx = rng.choice(db.num_frames, size=20000, replace=False)
    q = db.quats[idx].astype(np.float64)  # [N, J, 4]
    q = np.where(q[..., :1] < 0, -q, q)
    # Per-joint mean rotation: principal eigenvector of sum q q^T (sign-invariant average).
    mean = np.stack([np.linalg.eigh(np.einsum("ni,nj->ij", q[:, j], q[:, j]))[1][:, -1] for j in range(q.shape[1])])
    mean = np.where(mean[:, :1] < 0, -mean, mean)
    # Rotation vectors around the mean; the root joint's heading is left to the walk below.
    rel = R.quat_mul(R.quat_inv(mean)[None], q)
    rel = np.where(rel[..., :1] < 0, -rel, rel)
    half = np.arccos(np.clip(rel[..., 0], -1, 1))
    rv = rel[..., 1:] / np.maximum(np.sin(half), 1e-9)[..., None] * (2 * half)[..., None]
    rv[:, root] = 0.0
    flat = rv.reshape(len(idx), -1)
    mu = flat.mean(0)
    u, s, vt = np.linalg.svd(flat - mu, full_matrices=False)
    comps, sd = vt[: args.components], s[: args.components] / np.sqrt(len(idx))
    t = np.arange(args.frames) / db.fps
    coef = np.zeros((args.frames, args.components))
    for k in range(args.components):
        for _ in range(2):
            coef[:, k] += 0.6 * sd[k] * np.sin(2 * np.pi * rng.uniform(0.3, 1.0) * t + rng.uniform(0, 2 * np.pi))
    rvs = (mu + coef @ comps).reshape(args.frames, -1, 3)
    angle = np.linalg.norm(rvs, axis=-1)
    local_q = R.quat_mul(mean[None], R.quat_from_axis_angle(rvs, angle))
    # Root: the database's mean root rotation turned slowly about Y, walking an arc at mean hip height.
    heading = 0.3 * np.sin(2 * np.pi * 0.1 * t)
    turn = R.quat_from_axis_angle(np.array([0.0, 1.0, 0.0]), heading)
    local_q[:, root] = R.quat_mul(turn, np.broadcast_to(mean[root], turn.shape))
    hip_y = float(np.median(db.root_pos[idx, 1]))
    root_pos = np.stack([40 * np.sin(2 * np.pi * 0.1 * t), hip_y + 1.5 * np.sin(2 * np.pi * 1.6 * t),
                         60 * t], axis=-1)
    chans = [["Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation"]
             if j in (0, root) else ["Zrotation", "Xrotation", "Yrotation"] for j in range(skel.num_joints)]
    bvh = Bvh(skel, chans, np.zeros((args.frames, 1)), 1.0 / db.fps)
    lp = np.broadcast_to(skel.offsets, (args.frames, skel.num_joints, 3)).copy()
    lp[:, root] = root_pos
    bvh.motion = pose_to_channels(bvh, R.quat_to_mat(local_q), lp)
    write_bvh(args.output, bvh)
    print(f"wrote {args.output}: {args.frames} frames at {db.fps:g} fps")


if __name__ == "__main__":
    main()
