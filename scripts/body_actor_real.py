"""An actor calibrated on one part of a real capture, reused on another (issue 12, item 3, on real captures).

``.venv/bin/python scripts/body_actor_real.py [--report reports/body/real_actor.json]``

Each real capture of the standard 41-marker set in ``../shared/data/mocap/real`` (CMU 85_02, HDM05
mm_01-02_03) is cut in two halves, written as marker files (.npz): ``perfcap body calibrate`` on the first half, then
``perfcap body solve`` on the second, once self-calibrated (the default) and once with ``--actor``. No joint
ground truth exists for real markers: the figures are the marker reconstruction error of each solve (mm,
markers re-synthesized from the solved joints and the configuration used, against the observed ones) and
how far the two solves' joints lie apart (mm, mean and p99 over joints and frames). The commands are the
CLI's, run in this process.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from perfcap.anim.bvh import read_bvh
from perfcap.anim.io import write_text_atomic
from perfcap.anim.skeleton import fk
from perfcap.body.c3d import MarkerTake, read_markers, write_markers
from perfcap.cli.main import main as perfcap
from perfcap.config import cpu_name, shared_path

TAKES = ("85_02.c3d", "HDM_mm_01-02_03_120.c3d")


def write_halves(src: Path, first: Path, second: Path) -> tuple[int, int]:
    """The capture's two halves as marker files (:func:`perfcap.body.c3d.write_markers`); their frames."""
    take = read_markers(src)
    n = take.num_frames // 2
    for out, part in ((first, slice(0, n)), (second, slice(n, None))):
        write_markers(out, MarkerTake(take.names, take.positions[part], take.missing[part], take.rate_hz))
    return n, take.num_frames - n


def joints_cm(path: Path) -> np.ndarray:
    """World joint positions ``[F, J, 3]`` cm of a solved BVH."""
    b = read_bvh(path)
    rot, pos = b.local_pose()
    return fk(rot, pos, b.skeleton.parents)[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--report", default=None, help="also write the figures here (.json)")
    a = ap.parse_args()
    doc = {"cpu": cpu_name(), "takes": {}}
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        for name in TAKES:
            stem = Path(name).stem
            src = shared_path("data", "mocap", "real", name)
            cal, test = d / f"{stem}_cal.npz", d / f"{stem}_test.npz"
            n_cal, n_test = write_halves(src, cal, test)
            actor = d / f"{stem}_actor.json"
            assert perfcap(["body", "calibrate", str(cal), "-o", str(actor)]) == 0
            row = {"calibration_frames": n_cal, "solved_frames": n_test}
            for label, extra in (("self_calibrated", []), ("actor", ["--actor", str(actor)])):
                bvh, rep = d / f"{stem}_{label}.bvh", d / f"{stem}_{label}.json"
                assert perfcap(["body", "solve", str(test), "-o", str(bvh), "--report", str(rep), *extra]) == 0
                row[label] = {"marker_error_mm": json.loads(rep.read_text())["marker_error_mm"]}
            dev = np.linalg.norm(joints_cm(d / f"{stem}_actor.bvh") - joints_cm(d / f"{stem}_self_calibrated.bvh"),
                                 axis=-1) * 10.0
            row["joint_deviation_actor_vs_self_mm"] = {"mean": round(float(dev.mean()), 2),
                                                       "p99": round(float(np.percentile(dev, 99)), 2)}
            doc["takes"][stem] = row
            e_s, e_a = row["self_calibrated"]["marker_error_mm"], row["actor"]["marker_error_mm"]
            print(f"{stem}: calibrated on frames 0-{n_cal - 1}, solved {n_test} frames; marker error mean / median"
                  f" / p90 mm: self-calibrated {e_s['mean']:.1f} / {e_s['median']:.1f} / {e_s['p90']:.1f}, actor "
                  f"{e_a['mean']:.1f} / {e_a['median']:.1f} / {e_a['p90']:.1f}; joints apart mean "
                  f"{row['joint_deviation_actor_vs_self_mm']['mean']:.1f} mm, p99 "
                  f"{row['joint_deviation_actor_vs_self_mm']['p99']:.1f}", flush=True)
    if a.report:
        write_text_atomic(a.report, json.dumps(doc, indent=1) + "\n")


if __name__ == "__main__":
    main()
