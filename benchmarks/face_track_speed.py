"""Speed of the face tracking loop: crop + network + tracking logic + one-euro filter, frames already
decoded in memory (decoding is the video library's cost, reported separately).

    .venv/bin/python benchmarks/face_track_speed.py [--model M] [--frames 480] [--threads 1 2]

Prints frames/s per thread count, fp32 (TorchScript, frozen) and bf16 autocast, and the decode rate.
Wall-clock rates depend on what else runs on the machine; "frames per CPU-second" (process CPU time)
is what the loop costs by itself (for threads=1 it is the rate on one idle core).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

from perfcap.config import REPO_ROOT, cpu_name, shared_path
from perfcap.face.track import Tracker, filter_points
from perfcap.face.train import time_split
from perfcap.face.video import iter_frames, read_frames


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default=str(REPO_ROOT / "models" / "face" / "franck.pt"))
    ap.add_argument("--frames", type=int, default=480)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--repeat", type=int, default=2, help="best of this many runs (the CPU is shared)")
    ap.add_argument("--bf16", action="store_true", help="also time bf16 autocast (slow at batch 1 here)")
    a = ap.parse_args()
    video = shared_path("data", "face", "franck.mp4")
    s0 = time_split(4800)["test"][0]
    idx, imgs = read_frames(video, np.arange(s0, s0 + a.frames))
    frames = list(zip(idx.tolist(), imgs))
    t = time.perf_counter()
    n = sum(1 for _ in iter_frames(video, s0, s0 + a.frames))
    print(f"decode (PyAV, RGB, 360x288): {n / (time.perf_counter() - t):.0f} frames/s")
    print(f"cpu: {cpu_name()}, {os.cpu_count()} cores, load average: {os.getloadavg()[0]:.1f} (shared machine)")
    for bf16 in (False, True) if a.bf16 else (False,):
        for th in a.threads:
            tr = Tracker(a.model, threads=th, bf16=bf16)
            best, best_cpu = 0.0, 0.0
            for _ in range(a.repeat):
                t, c = time.perf_counter(), time.process_time()
                raw = [p for _, p, _, _ in tr.track_frames(iter(frames))]
                t1 = time.perf_counter()
                lost = sum(p is None for p in raw)
                k = tr.model.cfg.n_points
                arr = np.stack([np.full((k, 2), np.nan, np.float32) if p is None else p for p in raw])
                filter_points(arr, np.isfinite(arr).all(axis=(1, 2)), 24.0, 1.0)
                dt, dc = time.perf_counter() - t, time.process_time() - c
                best = max(best, len(frames) / dt)
                best_cpu = max(best_cpu, len(frames) / dc)
            print(f"{'bf16' if bf16 else 'fp32'} threads={th}: crop+net+filter {best:.0f} frames/s wall, "
                  f"{best_cpu:.0f} frames per CPU-second "
                  f"({1000 / best:.2f} ms/frame incl. one face search at the start; {lost} lost; "
                  f"filter {1000 * (time.perf_counter() - t1) / len(frames):.3f} ms/frame)")
    torch.set_num_threads(1)
    tr = Tracker(a.model, threads=1)
    t = time.perf_counter()
    for _ in range(5):
        tr.acquire(imgs[0])
    print(f"face search (first frame / after a loss): {1000 * (time.perf_counter() - t) / 5:.0f} ms")


if __name__ == "__main__":
    main()
