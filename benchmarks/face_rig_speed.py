"""Speed of ``perfcap face rig`` (the CNN path): decode + crop + rig network + tracking + translation solve +
smoothing, the whole loop the CLI runs, on franck's test split.

    .venv/bin/python benchmarks/face_rig_speed.py [--model M] [--frames 600] [--threads 1 2]

Prints frames/s per thread count (wall clock, best of ``--repeat`` runs on a shared machine) and frames per
CPU-second (what the loop costs by itself), with the CPU's name.
"""

from __future__ import annotations

import argparse
import os
import time

from perfcap.config import cpu_has_fast_bf16, cpu_name, precision_name, shared_path
from perfcap.face.rig import DEFAULT_RIG, rig_video
from perfcap.face.train import time_split


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default=str(DEFAULT_RIG))
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--method", default="cnn", choices=["cnn", "fit"])
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--no-eyes", action="store_true", help="the face network's own eye readings (perfcap face rig --no-eyes)")
    ap.add_argument("--no-mouth", action="store_true", help="the face network's own mouth readings (--no-mouth)")
    ap.add_argument("--no-mirror", action="store_true", help="each crop read once (perfcap face rig --no-mirror)")
    a = ap.parse_args()
    video = shared_path("data", "face", "franck.mp4")
    s0 = time_split(4800)["test"][0]
    print(f"cpu: {cpu_name()}, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}; face network fp32 "
          f"(bf16 is slower at batch 1, benchmarks/precision.py), part networks {precision_name(cpu_has_fast_bf16())}")
    for th in a.threads:
        best, best_cpu = 0.0, 0.0
        for _ in range(a.repeat):
            t, c = time.perf_counter(), time.process_time()
            r = rig_video(video, a.model, method=a.method, start=s0, stop=s0 + a.frames, threads=th, eyes=not a.no_eyes,
                          mirror=not a.no_mirror, mouth=not a.no_mouth)
            wall, cpu = time.perf_counter() - t, time.process_time() - c
            best, best_cpu = max(best, len(r.frames) / wall), max(best_cpu, len(r.frames) / cpu)
        flags = "".join(f" --no-{k}" for k in ("eyes", "mouth", "mirror") if getattr(a, f"no_{k}"))
        print(f"face rig --method {a.method}{flags}, threads {th}: {best:.0f} frames/s wall (model load included), "
              f"{best_cpu:.0f} frames per CPU-second; found {int(r.found.sum())}/{len(r.frames)}")


if __name__ == "__main__":
    main()
