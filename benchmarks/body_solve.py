"""Solve speed and memory (issue 3, item 9).

- network alone: frames/s of the shipped model on packed inputs (bf16 autocast and fp32);
- whole pipeline: ``perfcap.body.solve.solve`` writing the BVH (outlier removal, frame, network, filter, IK, refinement, BVH
  text) on a long take made by tiling a real capture, frames/s and peak resident memory.

    python benchmarks/body_solve.py [--minutes 2] [--threads 2]      # a one-hour take: --minutes 60
"""

import argparse
import resource
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from perfcap.body.c3d import map_to_layout, read_markers
from perfcap.body.solve import SolveConfig, load_solver, solve
from perfcap.config import cpu_name, precision_name, shared_path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default=None)
    ap.add_argument("--minutes", type=float, default=2.0, help="length of the tiled take at 120 Hz")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-refine", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    solver = load_solver(args.model)
    cfg = solver.model.cfg
    x = torch.randn(8192, cfg.in_dim)
    for bf16 in (True, False):
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            solver.model(x[:512])
            t0 = time.perf_counter()
            for _ in range(3):
                solver.model(x)
            dt = time.perf_counter() - t0
        print(f"network alone ({'bf16' if bf16 else 'fp32'}, width {cfg.width}, {cfg.blocks} blocks, "
              f"{args.threads} threads, {cpu_name()}): {3 * len(x) / dt:,.0f} frames/s")

    take = read_markers(shared_path("data", "mocap", "real", "85_02.c3d"))
    pos, miss = map_to_layout(take, solver.layout)
    n = int(args.minutes * 60 * take.rate_hz)
    reps = int(np.ceil(n / len(pos)))
    pos = np.tile(pos, (reps, 1, 1))[:n].astype(np.float32)
    miss = np.tile(miss, (reps, 1))[:n]
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "take.bvh"
        t0 = time.perf_counter()
        scfg = SolveConfig(refine=not args.no_refine)
        rep = solve(solver, pos, miss, take.rate_hz, scfg, out=out, keep=False)
        dt = time.perf_counter() - t0
        size = out.stat().st_size / 1e6
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"whole pipeline{' (no refinement)' if args.no_refine else ''}: {n} frames ({n / take.rate_hz / 60:.1f} min "
          f"at {take.rate_hz:g} Hz) in {dt:.1f} s = {n / dt:,.0f} frames/s; BVH {size:.0f} MB; "
          f"peak resident memory {rss_mb:,.0f} MB; {rep.used * 100:.1f} % samples used; "
          f"network {precision_name(scfg.bf16())}, {args.threads} threads, {cpu_name()}")


if __name__ == "__main__":
    main()
