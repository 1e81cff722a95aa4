"""Benchmark: read the whole Bandai Namco BVH database with ``read_bvh`` + ``local_quats()``.

Prints takes, frames, seconds and frames/s (issue 2 target: >= 10,000 frames/s on the 2-core machine),
plus the machine load so a figure on a shared machine can be judged.

    python benchmarks/bvh_read.py             # every take of dataset-1 and dataset-2
    python benchmarks/bvh_read.py --limit 100 # the first 100 takes only
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from perfcap.anim.bvh import read_bvh
from perfcap.config import cpu_name, shared_path
from perfcap.errors import PerfcapError


def bandai_takes() -> list[Path]:
    """All ``*.bvh.gz`` takes of the Bandai database under the shared folder, sorted."""
    root = shared_path("data", "mocap", "bandai-namco")
    takes = sorted(root.glob("dataset-*/*.bvh.gz")) + sorted(root.glob("dataset-*/*.bvh"))
    if not takes:
        raise PerfcapError(f"{root}: no .bvh.gz takes found")
    return takes


def run(takes: list[Path]) -> tuple[int, float]:
    """Read every take and convert it to local quaternions; returns (frames, seconds)."""
    frames = 0
    t0 = time.perf_counter()
    for p in takes:
        bvh = read_bvh(p)
        quats, pos = bvh.local_quats()
        frames += quats.shape[0]
    return frames, time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--limit", type=int, default=None, help="read only the first N takes")
    args = ap.parse_args(argv)
    try:
        takes = bandai_takes()
    except PerfcapError as e:
        print(f"bvh_read: error: {e}", file=sys.stderr)
        return 2
    if args.limit is not None:
        takes = takes[: max(0, args.limit)]
    load_before = os.getloadavg()[0]
    frames, seconds = run(takes)
    load_after = os.getloadavg()[0]
    rate = frames / seconds if seconds > 0 else float("inf")
    print(f"takes: {len(takes)}")
    print(f"frames: {frames}")
    print(f"seconds: {seconds:.2f}")
    print(f"frames/s: {rate:,.0f}  (target >= 10,000; {cpu_name()})")
    print(f"load average (1 min) before/after: {load_before:.2f}/{load_after:.2f} on {os.cpu_count()} cores")
    return 0


if __name__ == "__main__":
    sys.exit(main())
