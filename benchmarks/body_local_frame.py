"""Local reference frame under the paper's corruption vs the frame from clean markers (issue 2, item 7).

    python benchmarks/body_local_frame.py [--database cache/bandai.npz] [--samples 100000] [--takes 80]
"""

import argparse
import time

import numpy as np
import torch

from perfcap.body.data import NoiseConfig, Stream, load_database
from perfcap.body.frame_check import per_frame_errors, per_take_errors
from perfcap.body.layout import read_layout


def report(name: str, t: np.ndarray, r: np.ndarray) -> None:
    print(f"{name}: {len(t)} frames")
    for label, v, unit in (("translation", t, "cm"), ("rotation", r, "deg")):
        print(f"  {label:11s} mean {v.mean():.3f} {unit}  median {np.median(v):.3f}  p90 {np.percentile(v, 90):.3f}"
              f"  p99 {np.percentile(v, 99):.3f}  max {v.max():.2f}")
    print(f"  frames within 2 cm and 3 deg: {((t < 2.0) & (r < 3.0)).mean() * 100:.2f} %")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--database", default="cache/bandai.npz")
    ap.add_argument("--layout", default=None)
    ap.add_argument("--samples", type=int, default=100_000)
    ap.add_argument("--takes", type=int, default=80)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    db = load_database(args.database)
    stream = Stream(db, read_layout(args.layout), batch=4096, seed=args.seed,
                    noise=NoiseConfig(jitter_cm=0.0, swap_p=0.0))  # the paper's corruption alone
    t0 = time.time()
    report(f"per frame, paper noise ({time.time() - t0:.1f} s)", *per_frame_errors(stream, max(1, args.samples // 4096)))
    rng = np.random.default_rng(args.seed)
    takes = rng.choice(len(db.take_names), size=min(args.takes, len(db.take_names)), replace=False)
    report(f"per take, {len(takes)} takes at {db.fps:g} fps, gaps up to 0.1 s interpolated, paper noise",
           *per_take_errors(stream, list(takes), seed=args.seed))


if __name__ == "__main__":
    main()
