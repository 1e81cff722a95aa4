"""Body solving on motions unlike the training set's (a validation check of issue 12, 2026-12-17).

``.venv/bin/python scripts/body_ood_check.py [--model M] [--config F.toml] [--seeds 3]``

The real captures in ``../shared/data/mocap/real`` (CMU 85_02: jumps and spins; HDM05 mm_01-02_03) are
solved with the v2 solver file (``--truth-model``, default ``runs/body-found/model.pt``), the result taken
every 4th frame (30 Hz, as the Bandai takes) and cut into takes of about 200 frames: 6 takes of motions
the Bandai database does not have, with a ground truth (the solved motion) to evaluate against. Each is
then evaluated as ``perfcap body evaluate --takes`` does (a configuration sampled per take and seed,
paper noise, the configuration found), over ``--seeds`` seeds; the figures are pooled means of the
seeds' statistics. Real motion, synthetic markers; the solved motion may hold poses a person would not.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from perfcap.anim.bvh import Bvh, read_bvh, write_bvh
from perfcap.body.evaluate import evaluate_takes
from perfcap.body.solve import SolveConfig
from perfcap.cli.main import main as perfcap
from perfcap.config import shared_path

TAKES = (("85_02.c3d", 1), ("HDM_mm_01-02_03_120.c3d", 5))  # (take, pieces of about 200 frames at 30 Hz)


def ood_takes(out: Path, truth_model: str) -> list[str]:
    paths = []
    for name, pieces in TAKES:
        bvh = out / (Path(name).stem + ".bvh")
        assert perfcap(["body", "solve", str(shared_path("data", "mocap", "real", name)), "-o", str(bvh),
                        "--model", truth_model]) == 0
        solved = read_bvh(bvh)
        motion = solved.motion[::4]
        n = len(motion) // pieces
        for i in range(pieces):
            p = out / f"ood_{Path(name).stem}_{i}.bvh"
            write_bvh(p, Bvh(solved.skeleton, solved.joint_channels, motion[i * n:(i + 1) * n], 4 * solved.frame_time_s))
            paths.append(str(p))
    return paths


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default=None)
    ap.add_argument("--config", default=None)
    ap.add_argument("--truth-model", default="runs/body-found/model.pt")
    ap.add_argument("--seeds", type=int, default=3)
    a = ap.parse_args()
    cfg = SolveConfig.load(a.config) if a.config else SolveConfig()
    with tempfile.TemporaryDirectory() as d:
        paths = ood_takes(Path(d), a.truth_model)
        reps = [evaluate_takes(paths, model_path=a.model, seed=s, solve_config=cfg) for s in range(a.seeds)]
    f = lambda k, q: float(np.mean([r[k][q] for r in reps]))  # noqa: E731
    print(f"{len(paths)} takes x {a.seeds} seeds, model {a.model or 'shipped'}, config {a.config or 'defaults'}: "
          f"position mean / p90 / p99 {f('position_mm', 'mean'):.2f} / {f('position_mm', 'p90'):.2f} / "
          f"{f('position_mm', 'p99'):.1f} mm, orientation {f('orientation_deg', 'mean'):.2f} / "
          f"{f('orientation_deg', 'p90'):.2f} / {f('orientation_deg', 'p99'):.1f} deg")


if __name__ == "__main__":
    main()
