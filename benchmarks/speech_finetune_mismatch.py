"""How well ``perfcap speech finetune`` tells right transcripts from wrong ones: accept/reject rates of
:func:`perfcap.speech.finetune.transcript_matches` on right and wrong (shuffled) pairs. Prints a table (and
``--json`` the per-pair scores); no assertions.

    .venv/bin/python benchmarks/speech_finetune_mismatch.py [--seeds 2 3] [--n 20] [--json pairs.json]

Per seed, three kinds of ``--n`` lines, each scored with its own transcript and with another line's:

- ``fsdd1``: single FSDD recordings (real speakers, 8 kHz, one digit each, 0.3..1 s);
- ``fsdd4``: four FSDD recordings of one speaker joined with 120 ms gaps ("three seven one four");
- ``tts``: espeak-ng sentences (4..14 words, five voices, random rate and pitch) from the fortune corpus.

Seeds 0 and 1 chose the weights and threshold; seeds 2 and 3 are the held-out measurement.
"""

from __future__ import annotations

import argparse
import csv
import json
import random
import sys
import time

import numpy as np


def pairs(seed: int, n: int) -> list[tuple[str, np.ndarray, str, str]]:
    """``[(kind, audio 16 kHz, right text, wrong text)]`` for one seed."""
    from perfcap.config import shared_path
    from perfcap.speech import audio as A
    from perfcap.speech import data, phonemes as ph

    rng = random.Random(seed)
    fsdd = shared_path("data", "speech", "fsdd")
    rows = list(csv.DictReader(open(fsdd / "transcripts.tsv"), delimiter="\t"))
    out = []
    pick = rng.sample(rows, n)
    for i, r in enumerate(pick):
        j = 1
        while pick[(i + j) % n]["text"] == r["text"]:
            j += 1
        out.append(("fsdd1", A.load(fsdd / r["file"]), r["text"], pick[(i + j) % n]["text"]))
    by_spk: dict[str, list[dict]] = {}
    for r in rows:
        by_spk.setdefault(r["speaker"], []).append(r)
    strings = []
    for _ in range(n):
        rs = rng.sample(by_spk[rng.choice(sorted(by_spk))], 4)
        gap = np.zeros(int(16000 * 0.12), np.float32)
        parts = sum(([A.load(fsdd / r["file"]), gap] for r in rs), [])[:-1]
        strings.append((np.concatenate(parts), " ".join(r["text"] for r in rs)))
    out += [("fsdd4", a, t, strings[(i + 1) % n][1]) for i, (a, t) in enumerate(strings)]
    sents = [s for s in data.sentences("en", 4000, seed=seed + 1) if 4 <= len(s.split()) <= 14][:n]
    voices = ["en-us", "en-us+f3", "en+m3", "en+f2", "en-us+m7"]
    for i, s in enumerate(sents):
        x, sr, _ = ph.espeak_synth(s, voices[i % 5], rate=rng.randint(130, 220), pitch=rng.randint(30, 70))
        out.append(("tts", A.resample(x, sr), s, sents[(i + 7) % n]))
    return out


def main() -> int:
    import torch

    from perfcap.errors import PerfcapError
    from perfcap.speech import finetune as ft

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[2, 3])
    ap.add_argument("--n", type=int, default=20, help="lines per kind and seed")
    ap.add_argument("--json", default=None, help="write the per-pair scores here")
    a = ap.parse_args()
    torch.set_num_threads(1)
    rows, t0 = [], time.time()
    for seed in a.seeds:
        for kind, x, right, wrong in pairs(seed, a.n):
            for text, truth in ((right, True), (wrong, False)):
                try:
                    ok, score = ft.transcript_matches(x, text, "en")
                except PerfcapError as e:  # e.g. a word without a pronunciation: refused, like the CLI
                    ok, score = False, float("nan")
                    print(f"  {kind} {text[:40]!r}: {e}", file=sys.stderr)
                rows.append({"seed": seed, "kind": kind, "right": truth, "accepted": bool(ok), "score": score,
                             "text": text, "seconds": round(len(x) / 16000, 2)})
    print(f"threshold {ft.MATCH_THRESHOLD} (seeds {a.seeds}, {time.time() - t0:.0f} s)")
    print(f"{'kind':7s} {'right accepted':>15s} {'wrong rejected':>15s}")
    for kind in ("fsdd1", "fsdd4", "tts", "all"):
        sel = [r for r in rows if kind in ("all", r["kind"])]
        R = [r["accepted"] for r in sel if r["right"]]
        W = [not r["accepted"] for r in sel if not r["right"]]
        print(f"{kind:7s} {sum(R):>6d}/{len(R):<3d} {np.mean(R):5.0%} {sum(W):>6d}/{len(W):<3d} {np.mean(W):5.0%}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
