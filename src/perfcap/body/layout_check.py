"""Check a marker layout against real captures: rigid-segment pair distances, synthetic vs real.

For every pair of markers on the same rigid body segment (:data:`SEGMENTS`) the median pair distance
over frames is measured twice:

* **synthetic**: the layout skinned (LBS, ``X = sum_k w_mk (R_jk @ o_mk + p_jk)``) onto a sample of
  Bandai takes (:func:`default_takes`: evenly spread over both datasets), all frames pooled;
* **real**: a labelled C3D capture (CMU ``85_02``, HDM05 ``HDM_mm_01-02_03_120``), each separately.

Actors differ in size, so the synthetic distances are scaled by ``H_real / H_synth`` before comparing,
where ``H`` is the **marker stature** of :func:`marker_stature`: per frame, the mean height of the four
head markers above the lowest heel/toe marker, its 90th percentile over frames (the actor standing
upright; robust to crouching, lying or jumping frames). The same estimator runs on real and synthetic
markers, so marker placement and floor calibration cancel out. The bar: every pair within 10 % in median.

``perfcap body layout-check [--layout L] [--takes BVH...] [--real C3D...]`` prints the table.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from perfcap.anim.bvh import read_bvh
from perfcap.anim.skeleton import fk
from perfcap.body.layout import Layout, read_layout
from perfcap.errors import PerfcapError

# Markers that sit on one rigid body part (joint markers such as KNE, ANK, ELB, WRA/WRB belong to both
# parts they bridge: they sit on the joint line, so their distances to either part barely change).
SEGMENTS: dict[str, list[str]] = {
    "head": ["LFHD", "RFHD", "LBHD", "RBHD"],
    "torso": ["C7", "T10", "CLAV", "STRN", "RBAC"],
    "pelvis": ["LFWT", "RFWT", "LBWT", "RBWT"],
    "thigh_L": ["LTHI", "LKNE"], "thigh_R": ["RTHI", "RKNE"],
    "shank_L": ["LKNE", "LSHN", "LANK"], "shank_R": ["RKNE", "RSHN", "RANK"],
    "foot_L": ["LANK", "LHEE", "LTOE", "LMT5"], "foot_R": ["RANK", "RHEE", "RTOE", "RMT5"],
    "upperarm_L": ["LSHO", "LUPA", "LELB"], "upperarm_R": ["RSHO", "RUPA", "RELB"],
    "forearm_L": ["LELB", "LFRM", "LWRA", "LWRB"], "forearm_R": ["RELB", "RFRM", "RWRA", "RWRB"],
    "hand_L": ["LWRA", "LWRB", "LFIN"], "hand_R": ["RWRA", "RWRB", "RFIN"],
}
HEAD_MARKERS = ("LFHD", "RFHD", "LBHD", "RBHD")
FOOT_MARKERS = ("LHEE", "RHEE", "LTOE", "RTOE")
REAL_TAKES = ("data/mocap/real/85_02.c3d", "data/mocap/real/HDM_mm_01-02_03_120.c3d")
TOLERANCE = 0.10
STATURE_PERCENTILE = 90.0


@dataclass
class PairStats:
    """Median pair distances ``[pairs]`` (cm) with the pairs ``(segment, a, b)`` and the marker stature (cm)."""

    pairs: list[tuple[str, str, str]]
    medians: np.ndarray
    stature_cm: float
    source: str


def segment_pairs(names: list[str]) -> list[tuple[str, str, str]]:
    """All ``(segment, a, b)`` marker pairs of :data:`SEGMENTS` whose markers are both in ``names``.

    A pair that two segments share (e.g. ``LWRA-LWRB``) is listed once, under the first.
    """
    have = {n.upper() for n in names}
    seen, out = set(), []
    for seg, ms in SEGMENTS.items():
        for a, b in itertools.combinations(ms, 2):
            if a in have and b in have and (a, b) not in seen:
                seen.add((a, b))
                out.append((seg, a, b))
    return out


def marker_stature(pos: np.ndarray, missing: np.ndarray, names: list[str]) -> float:
    """Marker stature (cm) of a take: ``pos`` ``[frames, markers, 3]`` cm Y up, ``missing`` ``[frames, markers]``.

    Per frame: mean Y of the head markers minus the lowest Y of the heel and toe markers; the
    90th percentile over frames where all of them are present.
    """
    up = [n.upper() for n in names]
    try:
        hi = [up.index(n) for n in HEAD_MARKERS]
        lo = [up.index(n) for n in FOOT_MARKERS]
    except ValueError:
        raise PerfcapError(f"marker stature needs {', '.join(HEAD_MARKERS + FOOT_MARKERS)}; "
                           f"have: {', '.join(names)}") from None
    ok = ~missing[:, hi + lo].any(axis=1)
    if not ok.any():
        raise PerfcapError("marker stature: no frame has all head and foot markers")
    h = pos[ok][:, hi, 1].mean(axis=1) - pos[ok][:, lo, 1].min(axis=1)
    return float(np.percentile(h, STATURE_PERCENTILE))


def pair_medians(pos: np.ndarray, missing: np.ndarray, names: list[str],
                 pairs: list[tuple[str, str, str]]) -> np.ndarray:
    """``[pairs]`` median distance (cm) over frames where both markers are present (NaN if never)."""
    up = [n.upper() for n in names]
    out = np.full(len(pairs), np.nan)
    for i, (_, a, b) in enumerate(pairs):
        ia, ib = up.index(a), up.index(b)
        ok = ~(missing[:, ia] | missing[:, ib])
        if ok.any():
            out[i] = float(np.median(np.linalg.norm(pos[ok, ia] - pos[ok, ib], axis=-1)))
    return out


def real_stats(path: str | Path, layout: Layout) -> PairStats:
    """Pair medians and stature of a real labelled capture (C3D, TRC, CSV, npz), in the layout's markers."""
    from perfcap.body.c3d import map_to_layout, read_markers
    take = read_markers(path)
    pos, miss = map_to_layout(take, layout)
    pairs = segment_pairs(layout.names)
    return PairStats(pairs, pair_medians(pos, miss, layout.names, pairs),
                     marker_stature(pos, miss, layout.names), str(path))


def skin(global_rot: np.ndarray, global_pos: np.ndarray, layout: Layout) -> np.ndarray:
    """Markers ``[..., markers, 3]`` (cm) by LBS from global joint transforms ``[..., joints, 3, 3]``, ``[..., joints, 3]``."""
    try:
        from perfcap.body.synth import lbs_layout
        return np.asarray(lbs_layout(global_rot, global_pos, layout))
    except ImportError:
        r = global_rot[..., layout.joints, :, :]
        p = global_pos[..., layout.joints, :]
        x = (r @ layout.offsets[..., None])[..., 0] + p
        return (layout.weights[..., None] * x).sum(-2)


def load_poses(takes: list[str | Path], frame_step: int = 2) -> list[tuple[list[str], np.ndarray, np.ndarray]]:
    """Per take: joint names, global rotations ``[frames, joints, 3, 3]`` and positions ``[frames, joints, 3]``
    (cm), every ``frame_step``-th frame (FK once, reused for any layout)."""
    out = []
    for t in takes:
        bvh = read_bvh(t)
        lr, lp = bvh.local_pose()
        gr, gp = fk(lr[::frame_step], lp[::frame_step], bvh.skeleton.parents)
        out.append((list(bvh.skeleton.names), gr, gp))
    return out


def synthetic_stats(layout: Layout, takes: list, frame_step: int = 2) -> PairStats:
    """Pair medians and stature with the layout skinned onto ``takes`` (BVH paths, or :func:`load_poses`
    output), all frames pooled."""
    if not takes:
        raise PerfcapError("layout check: no BVH takes to synthesize markers on")
    poses = takes if isinstance(takes[0], tuple) else load_poses(takes, frame_step)
    pos = np.concatenate([skin(gr, gp, layout.for_skeleton(names)) for names, gr, gp in poses])
    miss = np.zeros(pos.shape[:2], dtype=bool)
    pairs = segment_pairs(layout.names)
    return PairStats(pairs, pair_medians(pos, miss, layout.names, pairs),
                     marker_stature(pos, miss, layout.names), f"{len(poses)} BVH takes")


def default_takes(n: int = 30) -> list[Path]:
    """``n`` Bandai takes spread evenly over dataset-1 and dataset-2 (sorted names; deterministic)."""
    from perfcap.config import shared_path
    root = shared_path("data", "mocap", "bandai-namco")
    out: list[Path] = []
    for k, ds in enumerate(("dataset-1", "dataset-2")):
        files = sorted((root / ds).glob("*.bvh*"))
        m = n // 2 + (n % 2 if k == 0 else 0)
        if files and m:
            out += [files[int(i)] for i in np.linspace(0, len(files) - 1, m).round().astype(int)]
    if not out:
        raise PerfcapError(f"{root}: no BVH takes found")
    return out


def compare(synth: PairStats, real: PairStats) -> np.ndarray:
    """``[pairs]`` relative difference of the height-scaled synthetic median to the real one."""
    scaled = synth.medians * (real.stature_cm / synth.stature_cm)
    return scaled / real.medians - 1.0


def format_table(synth: PairStats, reals: list[PairStats], tol: float = TOLERANCE) -> str:
    """The pair-distance table (cm, real actor's scale) with relative differences and a pass/fail summary."""
    lines = [f"synthetic: {synth.source}, marker stature {synth.stature_cm:.1f} cm"]
    for i, r in enumerate(reals):
        lines.append(f"real[{i}]: {Path(r.source).name}, marker stature {r.stature_cm:.1f} cm "
                     f"(synthetic scaled by {r.stature_cm / synth.stature_cm:.3f})")
    head = f"{'segment':<11} {'pair':<11} {'synth':>6}"
    for i in range(len(reals)):
        head += f" | {'real' + str(i):>6} {'scaled':>6} {'diff':>7}"
    lines += ["", head, "-" * len(head)]
    diffs = [compare(synth, r) for r in reals]
    for p, (seg, a, b) in enumerate(synth.pairs):
        row = f"{seg:<11} {a + '-' + b:<11} {synth.medians[p]:6.1f}"
        for r, d in zip(reals, diffs):
            flag = " " if abs(d[p]) < tol else "*"
            row += f" | {r.medians[p]:6.1f} {synth.medians[p] * r.stature_cm / synth.stature_cm:6.1f} {d[p]:+6.1%}{flag}"
        lines.append(row)
    lines.append("")
    for r, d in zip(reals, diffs):
        bad = int(np.sum(~(np.abs(d) < tol)))
        w = int(np.nanargmax(np.abs(d)))
        seg, a, b = synth.pairs[w]
        lines.append(f"{Path(r.source).name}: {len(d) - bad}/{len(d)} pairs within {tol:.0%}; worst {a}-{b} "
                     f"({seg}) {d[w]:+.1%}; median |diff| {np.nanmedian(np.abs(d)):.1%}")
    return "\n".join(lines)


def check(layout: Layout, takes: list[str | Path], real_paths: list[str | Path], frame_step: int = 2
          ) -> tuple[PairStats, list[PairStats], list[np.ndarray]]:
    """Synthetic and real pair stats and the relative differences (one ``[pairs]`` array per real take)."""
    synth = synthetic_stats(layout, takes, frame_step)
    reals = [real_stats(p, layout) for p in real_paths]
    return synth, reals, [compare(synth, r) for r in reals]


def run_check(layout_path=None, takes=None, num_takes: int = 30, real=None, frame_step: int = 2,
              tolerance: float = TOLERANCE) -> tuple[str, bool]:
    """The table, and whether every pair is within ``tolerance`` for every real take."""
    from perfcap.config import shared_path

    layout = read_layout(layout_path)
    takes = takes or default_takes(num_takes)
    real = real or [shared_path(*p.split("/")) for p in REAL_TAKES]
    synth, reals, diffs = check(layout, takes, real, max(1, frame_step))
    return format_table(synth, reals, tolerance), all(bool(np.all(np.abs(d) < tolerance)) for d in diffs)
