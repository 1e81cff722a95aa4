"""The speed of a real capture day (issue 12, item 5): a real 1-minute 120 Hz take, end to end.

The take is the real HDM05 capture (``HDM_mm_01-02_03_120.c3d``, 33 s at 120 Hz, 44 points) played
forward then backward to 7,200 frames (no jump at the seam), written as a C3D. Timed as a user runs it,
a fresh process each time (start-up, reading the C3D, the take plan with its calibration, the solve,
the BVH): ``perfcap body solve``, then ``perfcap body solve --actor`` with an actor calibrated once
on the same take, ``perfcap body solve-batch`` over ``--batch-takes`` copies of the take (a day's takes
in one process, ``--jobs`` 1 and 2, one run each: a second would find them solved), and ``perfcap --help``.
Median of ``--runs`` runs; prints the CPU, the precision and the threads with every figure.

    python benchmarks/body_day.py [--runs 3] [--threads 2] [--model M.pt ...]
"""

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from perfcap.config import cpu_has_fast_bf16, cpu_name, precision_name, shared_path

PERFCAP = [sys.executable, "-m", "perfcap"]


def make_take(out: Path, frames: int = 7200) -> None:
    import ezc3d

    src = ezc3d.c3d(str(shared_path("data", "mocap", "real", "HDM_mm_01-02_03_120.c3d")))
    pts = src["data"]["points"]
    n = pts.shape[2]
    cyc = np.arange(frames) % (2 * n)
    idx = np.where(cyc < n, cyc, 2 * n - 1 - cyc)
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [120.0]
    c["parameters"]["POINT"]["LABELS"]["value"] = list(src["parameters"]["POINT"]["LABELS"]["value"])
    c["parameters"]["POINT"]["UNITS"]["value"] = list(src["parameters"]["POINT"]["UNITS"]["value"])
    c["data"]["points"] = pts[:, :, idx]
    c.write(str(out))


def timed(cmd: list[str], runs: int) -> float:
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--batch-takes", type=int, default=4, help="takes of the batch figure (0: none)")
    ap.add_argument("--model", nargs="*", default=[""], help="model files to time in turn (default: the shipped one)")
    args = ap.parse_args()
    where = f"{cpu_name()}, {args.threads} threads, network {precision_name(cpu_has_fast_bf16())}"
    with tempfile.TemporaryDirectory() as d:
        take, out, actor = Path(d) / "take.c3d", Path(d) / "take.bvh", Path(d) / "actor.json"
        make_take(take)
        frames = 7200
        for model in args.model:
            th = ["--threads", str(args.threads)] + (["--model", model] if model else [])
            name = model or "the shipped model"
            t = timed(PERFCAP + ["body", "solve", str(take), "-o", str(out), *th], args.runs)
            print(f"perfcap body solve ({name}), real 1-minute 120 Hz take ({frames} frames), whole process: "
                  f"{t:.2f} s = {frames / t:,.0f} frames/s ({where})")
            subprocess.run(PERFCAP + ["body", "calibrate", str(take), "-o", str(actor), *th], check=True,
                           capture_output=True)
            t = timed(PERFCAP + ["body", "solve", str(take), "-o", str(out), "--actor", str(actor), *th], args.runs)
            print(f"perfcap body solve --actor ({name}, calibrated once), same take: {t:.2f} s = "
                  f"{frames / t:,.0f} frames/s ({where})")
        if args.batch_takes:
            # A day is many takes: solve-batch pays the start-up once, and with --jobs 2 one take's serial
            # stretches (reading, the plan's small steps) overlap another's network.
            day = Path(d) / "day"
            day.mkdir()
            for i in range(args.batch_takes):
                os.link(take, day / f"take{i + 1}.c3d")
            for jobs in (1, 2):
                outs = Path(d) / f"out{jobs}"
                t = timed(PERFCAP + ["body", "solve-batch", *sorted(map(str, day.iterdir())), "-o", str(outs),
                                     "--jobs", str(jobs)], 1)
                n = args.batch_takes * frames
                print(f"perfcap body solve-batch, {args.batch_takes} such takes, --jobs {jobs}: {t:.2f} s = "
                      f"{n / t:,.0f} frames/s ({cpu_name()}, network {precision_name(cpu_has_fast_bf16())})")
        t = timed(PERFCAP + ["--help"], args.runs)
        print(f"perfcap --help: {t:.2f} s ({cpu_name()})")


if __name__ == "__main__":
    main()
