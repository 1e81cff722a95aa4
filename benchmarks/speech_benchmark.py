"""Speech stage speed and memory: the path `perfcap speech animate` runs (`infer.animate_file`: the file
decoded, resampled, MFCC'd and run through the U-Net block by block, gate, resample to 30 fps; then the
JSON export) on a long file. Prints numbers; no assertions.

    .venv/bin/python benchmarks/speech_benchmark.py [--minutes 60] [--threads 1 2] [--rate 44100]

Wall time depends on what else runs on the machine; the CPU time of the run (user + system) is printed
too, with the load average, so a figure measured on a shared machine can be read for an idle one.
The test file is espeak-ng speech (with pauses) tiled to the length asked, written as 16-bit mono WAV at
``--rate`` in a temporary folder. Each measurement runs in a fresh subprocess, so peak RSS
(``ru_maxrss``) is that run's own.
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

from perfcap.config import cpu_name

CHILD = r"""
import json, resource, sys, time
import torch
torch.set_num_threads(int(sys.argv[2]))
from perfcap.speech import infer, export
from perfcap.config import keep_freed_memory
keep_freed_memory()  # as perfcap speech animate does
ru0 = resource.getrusage(resource.RUSAGE_SELF)
t0 = time.perf_counter()
c = infer.animate_file(sys.argv[1], fps=30, bf16=sys.argv[4] == "bf16")
t2 = time.perf_counter()
export.write(c, sys.argv[3])
t3 = time.perf_counter()
ru1 = resource.getrusage(resource.RUSAGE_SELF)
cpu = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
print(json.dumps({"cpu_s": cpu, "audio_s": c.duration, "animate_s": t2 - t0, "export_s": t3 - t2,
                  "total_s": t3 - t0, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def make_file(path: Path, minutes: float, rate: int) -> float:
    import numpy as np
    import soundfile as sf

    from perfcap.speech import audio, phonemes
    from perfcap.speech.data import sentences

    text = " ".join(sentences("en")[:40])
    a, sr, _ = phonemes.espeak_synth(text, "en-us+m2")
    a = audio.resample(a, sr, rate)
    a = np.concatenate([a, np.zeros(rate // 2, np.float32)])
    n = int(minutes * 60 * rate)
    with sf.SoundFile(str(path), "w", rate, 1, "PCM_16") as f:
        done = 0
        while done < n:
            k = min(len(a), n - done)
            f.write(a[:k])
            done += k
    return n / rate


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--rate", type=int, default=44100)
    ap.add_argument("--precisions", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"],
                    help="the U-Net's precision (perfcap speech animate runs fp32; bf16 autocast timed beside it)")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as td:
        wav = Path(td) / "long.wav"
        t = time.perf_counter()
        dur = make_file(wav, a.minutes, a.rate)
        print(f"test file: {dur / 60:.1f} min, {a.rate} Hz mono, {wav.stat().st_size / 2**20:.0f} MB "
              f"(made in {time.perf_counter() - t:.1f} s); CPU: {cpu_name()}")
        for th, prec in [(th, p) for th in a.threads for p in a.precisions]:
            r = subprocess.run([sys.executable, "-c", CHILD, str(wav), str(th), str(Path(td) / "out.json"), prec],
                               capture_output=True, text=True)
            if r.returncode != 0:
                print(r.stderr[-2000:])
                continue
            m = json.loads(r.stdout.strip().splitlines()[-1])
            print(f"threads={th}, U-Net {prec}: wall {m['total_s']:.2f} s = {m['audio_s'] / m['total_s']:.0f}x real time "
                  f"(streamed decode + animate {m['animate_s']:.2f} s, export {m['export_s']:.2f} s); "
                  f"CPU time {m['cpu_s']:.2f} s = {m['audio_s'] / m['cpu_s']:.0f}x real time per core; "
                  f"peak RSS {m['peak_rss_mb']:.0f} MB; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")


if __name__ == "__main__":
    main()
