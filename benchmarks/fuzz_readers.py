"""Long fuzz run of every reader (issue 13): >= 10,000 damaged files each, counted, never stopped early.

Each case is a seed file of the reader's format damaged by 1-3 mutations (``perfcap.testing.fuzz``, the
same targets as the CI run in ``tests/test_fuzz.py``). A case ends cleanly when the reader returns a
valid result or raises ``PerfcapError`` naming the file (what the CLI prints as ``perfcap: error:``);
anything else, a hang or a jump in peak memory is an unclean failure. Prints per reader: cases run,
clean errors, accepted, unclean failures with the first few messages, and the wall time; exits 1 when
any case failed.

    python benchmarks/fuzz_readers.py                      # 10,000 cases of every reader
    python benchmarks/fuzz_readers.py --cases 500 c3d bvh  # some readers, fewer cases
    python benchmarks/fuzz_readers.py --save cache/fuzz    # keep the failing files for replay
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path

from perfcap.config import cpu_name
from perfcap.testing.fuzz import TARGETS, fuzz


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("targets", nargs="*", help=f"readers to fuzz (default all: {', '.join(TARGETS)})")
    ap.add_argument("--cases", type=int, default=10_000, help="cases per reader (default 10,000)")
    ap.add_argument("--seed", type=int, default=0, help="hypothesis seed (default 0: reproducible)")
    ap.add_argument("--save", type=Path, help="folder to write the failing cases into")
    args = ap.parse_args(argv)
    unknown = [t for t in args.targets if t not in TARGETS]
    if unknown:
        ap.error(f"unknown targets {', '.join(unknown)}")
    warnings.simplefilter("ignore")  # libraries warn on damaged files; the verdict is what matters
    names = args.targets or list(TARGETS)
    print(f"fuzz {len(names)} readers x {args.cases} cases, seed {args.seed}; {cpu_name()}, "
          f"load {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores", flush=True)
    head = f"{'reader':15s} {'cases':>7s} {'clean err':>9s} {'accepted':>8s} {'unclean':>7s} {'wall s':>7s}"
    rows, total_failed = [], 0
    for name in names:
        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory(prefix=f"fuzz-{name}-") as work:
            tally = fuzz(TARGETS[name], args.cases, Path(work), seed=args.seed)
        wall = time.perf_counter() - t0
        total_failed += tally.failed
        row = f"{name:15s} {tally.cases:7d} {tally.refused:9d} {tally.accepted:8d} {tally.failed:7d} {wall:7.1f}"
        rows.append(row)
        print(row, flush=True)
        for k, (detail, data) in enumerate(tally.failures):
            print(f"    {detail[:240]}", flush=True)
            if args.save:
                args.save.mkdir(parents=True, exist_ok=True)
                (args.save / f"{name}-{k}{TARGETS[name].suffix}").write_bytes(data)
        if tally.kinds:
            print("    failure kinds: " + ", ".join(f"{k} x{n}" for k, n in sorted(tally.kinds.items())), flush=True)
    print("\n" + head + "\n" + "\n".join(rows))
    print(f"\n{'no unclean failures' if not total_failed else f'{total_failed} unclean failures'}")
    return 1 if total_failed else 0


if __name__ == "__main__":
    sys.exit(main())
