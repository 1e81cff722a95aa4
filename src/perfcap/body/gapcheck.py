"""Real gaps on real takes: how far occlusions move the solved joints, for each way of filling them.

``perfcap body evaluate-gaps [--takes C3D...] [--fills none,linear,...] --report r.json``

A complete real take (no sample missing: CMU ``85_02``, HDM05 ``HDM_mm_01-02_03_120``) is solved once
as it is: the reference. Then real occlusion patterns are transplanted onto it, and it is solved again
with each gap filling (:mod:`perfcap.body.gaps`), everything else the same; the figure is the joint
position deviation from the reference solve (mm, every joint and frame), the same measure as the
issue's "a real occlusion pattern moves joints by p99 151 mm". Patterns (:func:`gap_patterns`):

- ``production``: gaps drawn like production captures (:func:`perfcap.body.corrupt.gap_mask`, the
  per-marker gap statistics of 7.4 M production frames);
- ``basket``, ``racing``: the missing-sample masks of the real gappy captures
  ``kinematics_basket_sprint.c3d`` (39 % missing) and ``kinematics_racing_full.c3d`` (20 %): their
  markers that are ever seen (:func:`transplant`) dealt to the layout's markers in a seeded order, time
  resampled to the take's rate and repeated.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from perfcap.body.evaluate import error_stats
from perfcap.errors import PerfcapError

COMPLETE_TAKES = ("data/mocap/real/85_02.c3d", "data/mocap/real/HDM_mm_01-02_03_120.c3d")
GAPPY_TAKES = {"basket": "data/mocap/real/kinematics_basket_sprint.c3d",
               "racing": "data/mocap/real/kinematics_racing_full.c3d"}
# (gap fill, longest gap filled in s): the network alone, the solver's short linear fill, and classic
# fills over long gaps.
FILLS = (("none", 0.0), ("linear", 0.1), ("linear", 1.0), ("spline", 1.0), ("rigid", 2.0))


def transplant(mask: np.ndarray, mask_rate_hz: float, frames: int, markers: int, rate_hz: float,
               seed: int = 0, absent: float = 0.9) -> np.ndarray:
    """A real missing mask ``[f, n]`` at ``mask_rate_hz`` made ``[frames, markers]`` at ``rate_hz``.

    Columns missing in more than ``absent`` of the frames are markers that capture did not have (a
    probe never placed), not occlusions, and are dropped; the rest are dealt to the markers in a seeded
    order (repeated when there are fewer), each sample the nearest in time, repeated in time."""
    cols = np.nonzero(mask.mean(0) <= absent)[0]
    if len(cols) == 0:
        raise PerfcapError("the gap pattern has no marker that is ever seen")
    deal = np.random.default_rng(seed).permutation(np.resize(cols, max(markers, len(cols))))[:markers]
    t = ((np.arange(frames) / rate_hz) * mask_rate_hz).astype(np.int64)
    return mask[t % mask.shape[0]][:, deal]


def gap_patterns(frames: int, markers: int, rate_hz: float, seed: int = 0) -> dict[str, np.ndarray]:
    """``{name: missing [frames, markers] bool}`` (module docstring)."""
    from perfcap.body import corrupt as C
    from perfcap.body.c3d import read_markers
    from perfcap.config import shared_path

    rng = np.random.default_rng(seed)
    out = {"production": C.gap_mask(frames, markers, C.load_gap_statistics(), rng)}
    for name, rel in GAPPY_TAKES.items():
        take = read_markers(shared_path(*rel.split("/")))
        out[name] = transplant(take.missing, take.rate_hz, frames, markers, rate_hz, seed)
    return out


def evaluate_gaps(takes: list[str] | None = None, fills=FILLS, max_frames: int | None = 1200, cfg=None,
                  seed: int = 0, model=None, layout=None, log=None) -> dict:
    """The deviation table (module docstring) as a dict: per take, pattern and fill the stats of the
    joint deviation (mm) and the missing fraction; ``summary`` pools the takes per pattern and fill.
    ``model``, ``layout``: as for ``perfcap body solve`` (default the shipped model and its layout)."""
    from perfcap.body.c3d import map_to_layout, read_markers
    from perfcap.body.solve import SolveConfig, load_solver, solve
    from perfcap.config import shared_path

    cfg = cfg or SolveConfig()
    solver = load_solver(model)
    if layout:
        from perfcap.body.layout import read_layout

        solver.layout = read_layout(layout).matched_to(solver.layout, str(layout))
    paths = takes or [str(shared_path(*p.split("/"))) for p in COMPLETE_TAKES]
    rows, pooled = [], {}
    for path in paths:
        take = read_markers(path)
        pos, miss = map_to_layout(take, solver.layout)
        if max_frames:
            pos, miss = pos[:max_frames], miss[:max_frames]
        if miss.mean() > 0.01:
            raise PerfcapError(f"{path}: {miss.mean():.0%} of samples missing; the reference needs a complete take")
        ref = solve(solver, pos, miss, take.rate_hz, cfg).solution.global_pos
        for pattern, mask in gap_patterns(len(pos), pos.shape[1], take.rate_hz, seed).items():
            for method, gap_s in fills:
                c = replace(cfg, gap_fill=method, max_gap_s=gap_s)
                try:
                    got = solve(solver, pos, miss | mask, take.rate_hz, c).solution.global_pos
                    dev = np.linalg.norm(got - ref, axis=-1)[:, solver.joints] * 10.0
                except PerfcapError as e:  # a pattern can leave too few markers: that is a result too
                    dev, err = None, str(e)
                key = f"{method} {gap_s:g} s"
                row = {"take": Path(path).name, "pattern": pattern, "fill": method, "max_gap_s": gap_s,
                       "missing_fraction": float((miss | mask).mean()),
                       "deviation_mm": error_stats(dev) if dev is not None else None,
                       "error": None if dev is not None else err}
                rows.append(row)
                if dev is not None:
                    pooled.setdefault((pattern, key), []).append(dev.ravel())
                if log:
                    d = row["deviation_mm"]
                    log(f"{row['take']} {pattern:<10} {key:<12} missing {row['missing_fraction']:.0%}: "
                        + (f"mean {d['mean']:.1f} p99 {d['p99']:.1f} mm" if d else row["error"]))
    summary = {f"{p} / {k}": error_stats(np.concatenate(v)) for (p, k), v in pooled.items()}
    return {"takes": [Path(p).name for p in paths], "model": str(model) if model else "models/body/solver.pt",
            "max_frames": max_frames, "seed": seed,
            "solve_config": cfg.to_dict(), "rows": rows, "summary": summary}


def format_gaps(rep: dict) -> str:
    lines = [f"joint deviation from the complete take's solve (mm), takes: {', '.join(rep['takes'])}",
             f"{'pattern / fill':<32} {'mean':>7} {'p90':>7} {'p99':>7} {'max':>7}"]
    for k, s in rep["summary"].items():
        lines.append(f"{k:<32} {s['mean']:7.1f} {s['p90']:7.1f} {s['p99']:7.1f} {s['max']:7.1f}")
    return "\n".join(lines)
