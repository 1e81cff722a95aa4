"""Large inputs: peak memory and time of the commands a user runs, on hours-long files (issue 13, item 6).

    .venv/bin/python benchmarks/large_inputs.py [--stage speech body face] [--hours H ...] [--keep DIR]

Each stage's input is made from real data in ``../shared`` played again and again to the length asked:
speech ``english.wav`` (with 0.5 s pauses, 16-bit mono 16 kHz WAV), body the HDM05 C3D take
``data/mocap/real`` holds (120 Hz, written with the ``c3d`` package), face ``franck.mp4`` (its stream copied, no re-encoding). Then the
command runs in a fresh process, as a user runs it (``perfcap speech animate``, ``perfcap body solve``,
``perfcap face track``), and its peak resident memory (``ru_maxrss`` of that process alone), wall time
and CPU time are printed, one JSON line per run. Memory that stays flat from the shortest to the longest
input is bounded; what grows is printed as MB per hour of input. Defaults: speech 0.25 and 2 h, body 0.1 and
2 h, face 0.05 and 1 h (the issue's lengths); the long runs take minutes (body: about 8 min at 2 h).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from perfcap.config import cpu_name, shared_path

DEFAULT_HOURS = {"speech": (0.25, 2.0), "body": (0.1, 2.0), "face": (0.05, 1.0)}


def make_wav(out: Path, hours: float) -> Path:
    import soundfile as sf

    from perfcap.speech import audio

    x = audio.load(shared_path("data", "speech", "english.wav"))
    unit = np.concatenate([x, np.zeros(8000, np.float32)])
    n = int(hours * 3600 * audio.SR)
    with sf.SoundFile(out, "w", audio.SR, 1, "PCM_16") as f:  # written block by block
        reps = max(1, (60 * audio.SR) // len(unit))
        block = np.tile(unit, reps)
        done = 0
        while done < n:
            b = block[:n - done]
            f.write(b)
            done += len(b)
    return out


def make_c3d(out: Path, hours: float) -> Path:
    """The real HDM05 take played again and again, written by the ``c3d`` package: past 65,535 frames it
    stores the count as Vicon does (``TRIAL:ACTUAL_END_FIELD``, ``POINT:LONG_FRAMES``)."""
    import warnings

    import c3d

    from perfcap.body.c3d import read_markers

    src = shared_path("data", "mocap", "real", "HDM_mm_01-02_03_120.c3d")
    with open(src, "rb") as h, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = c3d.Reader(h)
        frames = [p[:, :5].astype(np.float32) for _, p, _ in r.read_frames()]
        labels, rate = [str(x).strip() for x in r.point_labels], float(r.point_rate)
    n = int(hours * 3600 * rate)
    w = c3d.Writer(point_rate=rate, point_units="mm")
    empty = np.zeros((0, 0), np.float32)
    w.add_frames([(frames[i % len(frames)], empty) for i in range(n)])
    w.set_point_labels(labels)
    with open(out, "wb") as h, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        w.write(h)
    assert read_markers(out).num_frames == n  # what perfcap reads
    return out


def make_video(out: Path, hours: float) -> Path:
    src = shared_path("data", "face", "franck.mp4")
    subprocess.run(["ffmpeg", "-v", "error", "-y", "-stream_loop", "-1", "-i", str(src), "-t", str(hours * 3600),
                    "-c", "copy", "-an", str(out)], check=True)
    return out


STAGES = {
    "speech": (make_wav, ".wav", lambda i, o: ["speech", "animate", i, "-o", f"{o}.json"]),
    "body": (make_c3d, ".c3d", lambda i, o: ["body", "solve", i, "-o", f"{o}.bvh"]),
    "face": (make_video, ".mp4", lambda i, o: ["face", "track", i, "-o", f"{o}.csv"]),
}


def run(argv: list[str], threads: int) -> dict:
    """One command in a fresh process: its own peak memory (ru_maxrss), wall and CPU seconds."""
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    t0 = time.perf_counter()
    p = subprocess.Popen([sys.executable, "-m", "perfcap", *argv], env=env, stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True)
    err = p.stderr.read()
    _, status, ru = os.wait4(p.pid, 0)
    p.returncode = os.waitstatus_to_exitcode(status)
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} failed ({p.returncode}): {err[-2000:]}")
    return {"wall_s": round(time.perf_counter() - t0, 1), "cpu_s": round(ru.ru_utime + ru.ru_stime, 1),
            "peak_rss_mb": round(ru.ru_maxrss / 1024), "progress_shown": "%|" in err}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--stage", nargs="+", choices=list(STAGES), default=list(STAGES), help="stages to run")
    ap.add_argument("--hours", nargs="+", type=float, default=None,
                    help="input lengths in hours (default: each stage's pair in DEFAULT_HOURS)")
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1, help="threads of each run")
    ap.add_argument("--keep", default=None, help="folder for the made inputs and outputs (default: a temporary one)")
    ap.add_argument("--make", nargs=3, metavar=("STAGE", "HOURS", "PATH"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.make:
        STAGES[args.make[0]][0](Path(args.make[2]), float(args.make[1]))
        return
    print(json.dumps({"cpu": cpu_name(), "threads": args.threads}))
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(args.keep or tmp)
        work.mkdir(parents=True, exist_ok=True)
        for stage in args.stage:
            make, suffix, argv = STAGES[stage]
            rows = []
            for h in args.hours or DEFAULT_HOURS[stage]:
                inp = work / f"{stage}_{h:g}h{suffix}"
                if not inp.exists():  # in its own process: the measured one must not inherit its memory at fork
                    subprocess.run([sys.executable, __file__, "--make", stage, str(h), str(inp)], check=True)
                r = {"stage": stage, "hours": h, "input_mb": round(inp.stat().st_size / 2 ** 20),
                     **run(argv(str(inp), str(work / f"{stage}_{h:g}h_out")), args.threads)}
                r["x_real_time"] = round(h * 3600 / r["wall_s"], 1)
                rows.append(r)
                print(json.dumps(r), flush=True)
            if len(rows) > 1:
                a, b = rows[0], rows[-1]
                print(json.dumps({"stage": stage, "peak_rss_growth_mb_per_hour":
                                  round((b["peak_rss_mb"] - a["peak_rss_mb"]) / (b["hours"] - a["hours"]), 1)}))


if __name__ == "__main__":
    main()
