"""Training-stream throughput (issue 2, item 8): samples/s of (corrupted markers, mask, config,
joint transforms) in the local frame, drawn on the fly from the cached database.

    python benchmarks/body_stream.py [--database cache/bandai.npz] [--batch 256] [--threads 2]
"""

import argparse
import time

import torch

from perfcap.body.data import Stream, load_database
from perfcap.body.layout import read_layout
from perfcap.config import cpu_name


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--database", default="cache/bandai.npz")
    ap.add_argument("--layout", default=None)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--batches", type=int, default=200)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    db = load_database(args.database)
    stream = Stream(db, read_layout(args.layout), batch=args.batch, seed=0)
    for _ in range(5):
        stream.sample()
    t0 = time.perf_counter()
    for _ in range(args.batches):
        stream.sample()
    dt = time.perf_counter() - t0
    n = args.batches * args.batch
    print(f"stream: {n} samples in {dt:.2f} s = {n / dt:,.0f} samples/s "
          f"(batch {args.batch}, {args.threads} threads, {db.num_frames} database frames; {cpu_name()})")


if __name__ == "__main__":
    main()
