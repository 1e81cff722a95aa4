"""Evaluation on held-out takes: synthesize markers, corrupt them, solve them, compare with the take.

``perfcap body evaluate --takes PATHS | --split val|test [--noise paper] [--solver neural|baseline]
[--known-config] [--actor-takes N] --report report.json --plot errors.png``

For each BVH take: read it, FK (ground truth), sample one marker configuration for the take
(:func:`perfcap.body.synth.sample_marker_config`; optionally actor proportions too), synthesize the clean
markers by LBS, corrupt them (``noise``), mark the occluded ones as missing, solve through the whole
pipeline and compare with the take. The neural solver runs :func:`perfcap.body.solve.solve`, the path
``perfcap body solve`` runs, and finds the configuration on the take as a user's solve must
(``known_config`` hands it the sampled one: an oracle figure); the baseline
(:func:`perfcap.body.baseline.solve_baseline`) is given the sampled configuration. Each take's
corruption is seeded from ``seed`` and the take's name, so two solvers evaluated with the same seed see
exactly the same markers.

Noise models (``--noise``):

- ``none``: clean markers, nothing missing;
- ``paper``: Holden 2018 per frame (:func:`perfcap.body.corrupt.paper_noise`, sigma 0.1 for occlusion and
  shift, shifts ``U(-50, 50)^3`` cm) -- the training noise and the accuracy bar's noise;
- ``jitter``: Gaussian jitter, 0.5 cm per axis;
- ``gaps``: occlusion gaps with the real production gap statistics (:func:`perfcap.body.corrupt.gap_mask`);
- ``swaps``: label swaps between nearby markers (within 30 cm), 5 % of frames;
- ``all``: jitter, swaps, paper noise and real gaps together.

JSON report (``--report``; ``evaluate_takes`` returns the same dict). Distances in mm, angles in degrees;
every ``stats`` object is ``{"mean", "median", "p90", "p99", "p99_99", "max"}``:

- ``solver``, ``noise``, ``seed``, ``model`` (path or null), ``layout`` (marker names' count and source),
  ``configuration`` (``"found"``, ``"known"`` or ``"actor"``), ``solve_config`` (the neural solve's
  settings), ``refine``, ``actors`` (with ``actor_takes``), ``proportions`` (bool: actor proportions
  sampled), ``num_takes``, ``frames`` (total);
- ``position_mm``: stats of the joint position error ``|p_solved - p_true|`` over all frames and evaluated
  joints (the root joint and its descendants; a static top root such as Bandai's ``joint_Root`` is left out);
- ``orientation_deg``: stats of the geodesic angle between solved and true global joint rotations;
- ``marker_mm``: stats of the marker reconstruction error, markers re-synthesized by LBS from the solved
  skeleton with the take's configuration against the clean markers;
- ``jitter``: ``{"solved_mm_per_frame2", "truth_mm_per_frame2", "ratio"}``, the mean magnitude of the second
  finite difference of the evaluated joints' positions, solved and ground truth, and solved / truth;
- ``per_joint``: ``{joint name: {"position_mm": stats, "orientation_deg": stats}}``;
- ``missing_fraction``: fraction of marker samples given to the solver as missing;
- ``solve_s``, ``solve_frames_per_s``: wall time of the solver calls only;
- ``takes``: per take ``{"name", "path", "frames", "rate_hz", "actor", "missing_fraction", "solve_s",
  "position_mm", "orientation_deg", "marker_mm", "jitter"}``.

The plot (``--plot``) is the "distribution of errors" pair: histograms of the joint position error (mm)
and the joint orientation error (deg) over all frames and joints, log counts, mean / p90 / p99 marked.

Held-out takes (``--split``): :func:`held_out_take_names` (``docs/body-evaluate.md``).
"""

from __future__ import annotations

import time
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from perfcap.anim.bvh import read_bvh
from perfcap.anim.io import atomic_path
from perfcap.anim.rotations import mat_angle
from perfcap.anim.skeleton import Skeleton, fk
from perfcap.body import corrupt as C
from perfcap.body.baseline import root_joint_of, solve_baseline
from perfcap.body.layout import Layout, read_layout
from perfcap.body.synth import lbs, sample_marker_config, sample_proportions
from perfcap.config import REPO_ROOT, shared_path
from perfcap.errors import PerfcapError, no_such

NOISES = C.NOISE_KINDS  # none, paper, jitter, gaps, swaps, all
SOLVERS = ("neural", "baseline")
STAT_KEYS = ("mean", "median", "p90", "p99", "p99_99", "max")


def error_stats(x: np.ndarray) -> dict[str, float]:
    """``{"mean", "median", "p90", "p99", "p99_99", "max"}`` of the values ``x`` (any shape)."""
    x = np.asarray(x, dtype=np.float64).ravel()
    if x.size == 0:
        return {k: float("nan") for k in STAT_KEYS}
    q = np.percentile(x, [50.0, 90.0, 99.0, 99.99])
    return {"mean": float(x.mean()), "median": float(q[0]), "p90": float(q[1]), "p99": float(q[2]),
            "p99_99": float(q[3]), "max": float(x.max())}


def take_seed(seed: int, name: str) -> int:
    """The corruption seed of one take: the same for every solver and independent of the take list."""
    return (zlib.crc32(name.encode()) ^ (seed * 2654435761)) % (2**31)


# ---------------------------------------------------------------- synthesis and corruption

@dataclass
class Case:
    """One take made ready for a solver, all in the layout's marker order."""

    name: str
    path: str
    skeleton: Skeleton  # the take's skeleton (proportions applied)
    rate_hz: float
    global_rot: np.ndarray  # [F, J, 3, 3] ground truth
    global_pos: np.ndarray  # [F, J, 3] cm ground truth
    config: np.ndarray  # [M, K, 3] sampled marker offsets, cm
    clean: np.ndarray  # [F, M, 3] clean markers, cm
    positions: np.ndarray  # [F, M, 3] corrupted markers, cm, 0 where missing
    missing: np.ndarray  # [F, M] bool


def corrupt_markers(clean: np.ndarray, noise: str, seed: int, gaps: C.GapStatistics | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Corrupt clean markers ``[F, M, 3]`` (cm) with one of :data:`NOISES`
    (:func:`perfcap.body.corrupt.corrupt_sequence`, seeded with ``seed``).

    Returns positions ``[F, M, 3]`` (cm, 0 where missing) and the missing mask ``[F, M]`` bool.
    """
    if noise not in NOISES:
        raise PerfcapError(f"unknown noise {noise!r}; choose one of {', '.join(NOISES)}")
    x, missing = C.corrupt_sequence(torch.as_tensor(clean, dtype=torch.float32), noise, seed, gaps)
    missing = missing.numpy()
    positions = np.where(missing[..., None], 0.0, x.numpy().astype(np.float64))
    return positions, missing


def make_case(path: str | Path, layout: Layout, noise: str, seed: int = 0, max_frames: int | None = None,
              proportions: bool = False, gaps: C.GapStatistics | None = None, config: np.ndarray | None = None,
              scale: np.ndarray | None = None) -> Case:
    """Read a BVH take and make its ground truth, sampled configuration, clean and corrupted markers.
    ``config [M, K, 3]`` and ``scale [J]`` (bone scales): this actor's, instead of sampling them (the
    takes of one actor share both)."""
    path = str(path)
    name = Path(path).name.split(".")[0]
    bvh = read_bvh(path)
    if bvh.num_frames < 1:
        raise PerfcapError(f"{path}: no frames")
    skel = bvh.skeleton
    lay = layout.for_skeleton(skel.names)
    l_rot, l_pos = bvh.local_pose()
    if max_frames:
        l_rot, l_pos = l_rot[:max_frames], l_pos[:max_frames]
    s = take_seed(seed, name)
    gen = torch.Generator().manual_seed(s)
    if proportions and scale is None:
        scale = sample_proportions(skel, 1, gen)[0].numpy().astype(np.float64)  # [J]
    if scale is not None:
        l_pos = l_pos * scale[:, None]
        skel = Skeleton(list(skel.names), skel.parents.copy(), skel.offsets * scale[:, None], dict(skel.end_sites))
    g_rot, g_pos = fk(l_rot, l_pos, skel.parents)
    sampled = sample_marker_config(lay, 1, gen)[0].numpy().astype(np.float64)
    config = sampled if config is None else np.asarray(config, dtype=np.float64)
    clean = lbs(g_rot, g_pos, lay.joints, lay.weights, config)
    positions, missing = corrupt_markers(clean, noise, s + 1, gaps)
    return Case(name, path, skel, float(bvh.fps), g_rot, g_pos, config, clean, positions, missing)


# ---------------------------------------------------------------- comparison

def evaluated_joints(skel: Skeleton) -> list[int]:
    """The root joint (:func:`perfcap.body.baseline.root_joint_of`) and its descendants."""
    return skel.descendants(root_joint_of(skel))


def second_difference_mm(pos_cm: np.ndarray) -> np.ndarray:
    """``|p[t+1] - 2 p[t] + p[t-1]|`` in mm per frame squared, ``[F-2, ...]`` from ``[F, ..., 3]`` cm."""
    if pos_cm.shape[0] < 3:
        return np.zeros((0,) + pos_cm.shape[1:-1])
    return np.linalg.norm(pos_cm[2:] - 2 * pos_cm[1:-1] + pos_cm[:-2], axis=-1) * 10.0


def compare(case: Case, sol, layout: Layout) -> dict[str, np.ndarray]:
    """Errors of a solution against its case: ``position_mm`` and ``orientation_deg`` ``[F, E]`` over the
    evaluated joints, ``marker_mm`` ``[F, M]``, second differences ``jitter_solved`` / ``jitter_truth``."""
    joints = evaluated_joints(case.skeleton)
    names = [case.skeleton.names[j] for j in joints]
    try:
        sj = [sol.skeleton.names.index(n) for n in names]
    except ValueError as e:
        raise PerfcapError(f"{case.name}: the solved skeleton lacks a joint of the take ({e})") from None
    pos = np.linalg.norm(sol.global_pos[:, sj] - case.global_pos[:, joints], axis=-1) * 10.0
    rot = np.degrees(mat_angle(sol.global_rot[:, sj], case.global_rot[:, joints]))
    lay = layout.for_skeleton(sol.skeleton.names)
    markers = lbs(sol.global_rot, sol.global_pos, lay.joints, lay.weights, case.config)
    marker = np.linalg.norm(markers - case.clean, axis=-1) * 10.0
    return {"position_mm": pos, "orientation_deg": rot, "marker_mm": marker, "joint_names": names,
            "jitter_solved": second_difference_mm(sol.global_pos[:, sj]),
            "jitter_truth": second_difference_mm(case.global_pos[:, joints])}


def _jitter(solved: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    s = float(solved.mean()) if solved.size else float("nan")
    t = float(truth.mean()) if truth.size else float("nan")
    return {"solved_mm_per_frame2": s, "truth_mm_per_frame2": t, "ratio": s / t if t > 0 else float("nan")}


# ---------------------------------------------------------------- the evaluation

def evaluate_takes(paths: list[str], solver: str = "neural", noise: str = "paper", model_path=None, seed: int = 0,
                   max_frames: int | None = None, layout_path=None, proportions: bool = False,
                   progress: bool = False, log=None, keep_errors: bool = False, known_config: bool = False,
                   solve_config=None, actor_takes: int = 0) -> dict:
    """Evaluate ``solver`` on BVH takes ``paths`` under ``noise``; returns the report dict (module docstring).

    The neural solver runs :func:`perfcap.body.solve.solve`, the path ``perfcap body solve`` runs, and
    finds the marker configuration on each take as a user's solve must; ``known_config``: it is handed
    the sampled configuration instead (an oracle figure, labelled so in the report). ``solve_config``: a
    :class:`perfcap.body.solve.SolveConfig` (default the defaults). ``actor_takes`` ``N > 1``: the takes are
    dealt (seeded) to actors of ``N`` takes sharing one sampled configuration and proportions; each
    actor is calibrated on its longest take (:func:`perfcap.body.actor.calibrate_actor`) and its other
    takes are solved with that actor, the calibration takes left out of the figures.

    ``model_path``: the neural model (default the shipped one); ``layout_path``: the baseline's layout
    (default: the model's layout where a model is loaded, else the default layout); ``max_frames``: solve
    only the first frames of each take; ``proportions``: also sample actor proportions per take.
    ``keep_errors``: add the raw error arrays under ``"_errors"`` (for the plot; not JSON).
    """
    if solver not in SOLVERS:
        raise PerfcapError(f"unknown solver {solver!r}; choose one of {', '.join(SOLVERS)}")
    if noise not in NOISES:
        raise PerfcapError(f"unknown noise {noise!r}; choose one of {', '.join(NOISES)}")
    if not paths:
        raise PerfcapError("no takes to evaluate")
    loaded = None
    if solver == "neural":
        from perfcap.body.actor import calibrate_actor
        from perfcap.body.solve import SolveConfig, load_solver, solve

        loaded = load_solver(model_path)
        layout = loaded.layout
        solve_config = solve_config or SolveConfig()
        if layout_path:
            raise PerfcapError("--layout is for the baseline; the neural solver uses its model's layout")
    else:
        layout = read_layout(layout_path) if layout_path else read_layout()
        if actor_takes > 1:
            raise PerfcapError("actor calibration is the neural solver's (--solver neural)")
    gaps = C.load_gap_statistics() if noise in ("gaps", "all") else None

    # (path, config, scale, actor group) per take; actors share a configuration and proportions.
    plan: list[tuple[str, np.ndarray | None, np.ndarray | None, int]] = [(p, None, None, -1) for p in paths]
    calibration: dict[int, str] = {}
    if actor_takes > 1:
        plan, calibration = deal_actors(paths, layout, actor_takes, seed)

    takes, errs = [], []
    solve_s, frames = 0.0, 0
    actors: dict[int, object] = {}
    for g, cal_path in calibration.items():
        p, cfg_z, scale, _ = next(x for x in plan if x[3] == g and x[0] == cal_path)
        case = make_case(p, layout, noise, seed, max_frames, True, gaps, config=cfg_z, scale=scale)
        actors[g] = calibrate_actor(loaded, case.positions, case.missing, case.rate_hz, solve_config, source=case.name)
    for i, (p, cfg_z, scale, g) in enumerate(plan):
        if g >= 0 and calibration.get(g) == p:
            continue  # the actor's calibration take: not a test of itself
        case = make_case(p, layout, noise, seed, max_frames, proportions or g >= 0, gaps, config=cfg_z, scale=scale)
        t0 = time.perf_counter()
        if loaded is not None:
            sol = solve(loaded, case.positions, case.missing, case.rate_hz, solve_config,
                        config=case.config if known_config else None, actor=actors.get(g)).solution
        else:
            sol = solve_baseline(case.skeleton, layout, case.positions, case.missing, case.rate_hz,
                                 config=case.config, progress=progress)
        dt = time.perf_counter() - t0
        e = compare(case, sol, layout)
        n = case.positions.shape[0]
        solve_s += dt
        frames += n
        errs.append(e)
        takes.append({"name": case.name, "path": case.path, "frames": n, "rate_hz": case.rate_hz,
                      "actor": g if g >= 0 else None,
                      "missing_fraction": float(case.missing.mean()), "solve_s": dt,
                      "position_mm": error_stats(e["position_mm"]), "orientation_deg": error_stats(e["orientation_deg"]),
                      "marker_mm": error_stats(e["marker_mm"]), "jitter": _jitter(e["jitter_solved"], e["jitter_truth"])})
        if log:
            t = takes[-1]
            log(f"[{len(takes)}/{len(plan) - len(calibration)}] {case.name}: {n} frames, {n / max(dt, 1e-9):.0f} frames/s, "
                f"position {t['position_mm']['mean']:.1f} mm, orientation {t['orientation_deg']['mean']:.2f} deg")
    names = errs[0]["joint_names"]
    pos = np.concatenate([e["position_mm"] for e in errs])
    rot = np.concatenate([e["orientation_deg"] for e in errs])
    if solver == "baseline":
        configuration = "known"
    elif actor_takes > 1:
        configuration = "actor"
    else:
        configuration = "known" if known_config else "found"
    report = {
        "solver": solver, "noise": noise, "seed": seed,
        "model": str(model_path or "models/body/solver.pt") if solver == "neural" else None,
        "configuration": configuration,
        "refine": solve_config.refine if solver == "neural" else None,
        "solve_config": solve_config.to_dict() if solver == "neural" else None,
        "layout": {"markers": layout.num_markers, "source": str(layout_path) if layout_path else
                   ("model" if solver == "neural" else "default")},
        "proportions": proportions or actor_takes > 1, "num_takes": len(takes), "frames": frames,
        "actors": ({str(g): {"calibration_take": Path(c).name.split(".")[0],
                             "takes": [Path(x[0]).name.split(".")[0] for x in plan if x[3] == g and x[0] != c]}
                    for g, c in calibration.items()} if calibration else None),
        "position_mm": error_stats(pos), "orientation_deg": error_stats(rot),
        "marker_mm": error_stats(np.concatenate([e["marker_mm"].ravel() for e in errs])),
        "jitter": _jitter(np.concatenate([e["jitter_solved"].ravel() for e in errs]),
                          np.concatenate([e["jitter_truth"].ravel() for e in errs])),
        "per_joint": {n: {"position_mm": error_stats(pos[:, k]), "orientation_deg": error_stats(rot[:, k])}
                      for k, n in enumerate(names)},
        "missing_fraction": float(np.average([t["missing_fraction"] for t in takes],
                                             weights=[t["frames"] for t in takes])),
        "solve_s": solve_s, "solve_frames_per_s": frames / max(solve_s, 1e-9),
        "takes": takes,
    }
    if keep_errors:
        report["_errors"] = {"position_mm": pos, "orientation_deg": rot}
    return report


def deal_actors(paths: list[str], layout: Layout, per_actor: int, seed: int):
    """Deal takes to actors of ``per_actor`` takes (seeded): each actor one sampled configuration and
    proportions, calibrated on its longest take. Returns the plan ``[(path, config, scale, actor)]`` and
    ``{actor: calibration path}``; a last actor of one take joins the one before."""
    rng = np.random.default_rng(seed + 17)
    order = [paths[i] for i in rng.permutation(len(paths))]
    groups = [order[i:i + per_actor] for i in range(0, len(order), per_actor)]
    if len(groups) > 1 and len(groups[-1]) < 2:
        groups[-2] += groups.pop()
    if len(groups[0]) < 2:
        raise PerfcapError("actor calibration needs at least 2 takes (one to calibrate, one to solve)")
    plan, calibration = [], {}
    for g, members in enumerate(groups):
        gen = torch.Generator().manual_seed(take_seed(seed, f"actor-{g}"))
        takes = {p: read_bvh(p) for p in members}
        skel = takes[members[0]].skeleton
        scale = sample_proportions(skel, 1, gen)[0].numpy().astype(np.float64)
        cfg_z = sample_marker_config(layout.for_skeleton(skel.names), 1, gen)[0].numpy().astype(np.float64)
        calibration[g] = max(members, key=lambda p: takes[p].num_frames)
        plan += [(p, cfg_z, scale, g) for p in members]
    return plan, calibration


def plot_errors(position_mm: np.ndarray, orientation_deg: np.ndarray, out: str | Path, title: str = "") -> Path:
    """The "distribution of errors" pair of histograms (joint position mm, joint orientation deg), written
    atomically (format from the suffix: .png, .pdf, .svg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for ax, x, unit, color in ((axes[0], position_mm, "mm", "tab:blue"), (axes[1], orientation_deg, "deg", "tab:orange")):
        x = np.asarray(x).ravel()
        s = error_stats(x)
        ax.hist(x, bins=80, range=(0.0, max(s["max"], 1e-6)), color=color, alpha=0.85)
        ax.set_yscale("log")
        for k, ls in (("mean", "-"), ("p90", "--"), ("p99", ":")):
            ax.axvline(s[k], color="k", ls=ls, lw=1, label=f"{k} {s[k]:.1f} {unit}")
        ax.set_xlabel(f"joint {'position' if unit == 'mm' else 'orientation'} error ({unit})")
        ax.set_ylabel("joint-frames")
        ax.legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    with atomic_path(out) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    return Path(out)


# ---------------------------------------------------------------- held-out takes

def _resolve(path: str | Path) -> Path:
    p = Path(path)
    return p if p.is_absolute() or p.exists() else REPO_ROOT / p


def held_out_take_names(model_path=None, database=None, split: str = "test") -> list[str]:
    """Names of the takes a model's training run held out: ``split`` ``"val"`` (chosen on) or ``"test"``
    (reported on; models trained with ``test_fraction > 0`` only). The run's config (checkpoint key
    ``cfg``) and its split function (:func:`perfcap.body.data.split_groups`, or
    :func:`perfcap.body.data.split_takes` for older models) on that database cache give the names."""
    from perfcap.body.data import load_database, split_groups, split_takes

    if split not in ("val", "test"):
        raise PerfcapError(f"unknown split {split!r}; choose val or test")
    cfg: dict = {}
    mp = _resolve(model_path) if model_path else REPO_ROOT / "models" / "body" / "solver.pt"
    if mp.exists():
        from perfcap.body.solve import read_model_file

        cfg = dict(read_model_file(mp).get("cfg") or {})
    elif model_path:
        raise no_such(mp)
    db = load_database(_resolve(database or cfg.get("database", "cache/bandai.npz")))
    val_fraction, seed = float(cfg.get("val_fraction", 0.05)), int(cfg.get("seed", 0))
    test_fraction = float(cfg.get("test_fraction", 0.0))
    if test_fraction > 0:
        frames = split_groups(db, val_fraction, test_fraction, seed)[split]
    elif split == "test":
        raise PerfcapError(f"{mp}: this model was trained without a test split (test_fraction 0); "
                           "evaluate --split val, or --takes")
    else:
        frames = split_takes(db, val_fraction, seed=seed)[1]
    return [db.take_names[i] for i in np.unique(db.take[frames])]


def find_takes(names: list[str], root: str | Path | None = None) -> list[str]:
    """BVH files (``NAME.bvh`` or ``NAME.bvh.gz``) of take names under ``root`` (default: the Bandai data)."""
    root = Path(root) if root else shared_path("data", "mocap", "bandai-namco")
    index = {p.name.split(".")[0]: str(p) for p in sorted(root.rglob("*.bvh*"))
             if p.name.endswith((".bvh", ".bvh.gz"))}
    lost = [n for n in names if n not in index]
    if lost:
        raise PerfcapError(f"{len(lost)} held-out takes not found under {root}: {', '.join(lost[:5])}"
                           + (" ..." if len(lost) > 5 else ""))
    return [index[n] for n in names]


def pick_evenly(items: list, n: int | None) -> list:
    """``n`` items spread evenly over the list (all when ``n`` is None or not smaller)."""
    if not n or n >= len(items):
        return list(items)
    return [items[int(i)] for i in np.linspace(0, len(items) - 1, n).round().astype(int)]


def format_report(rep: dict) -> str:
    """The evaluation's table as printed: position, orientation and marker error stats and the jitter."""
    conf = {"found": "configuration found by the solve (what users get)", "known": "configuration given (oracle)",
            "actor": "configuration from the actor's calibration take"}[rep["configuration"]]
    lines = [f"{rep['solver']} / noise {rep['noise']} / {conf}: {rep['num_takes']} takes, {rep['frames']} frames, "
             f"{rep['solve_frames_per_s']:.0f} frames/s",
             "                 mean  median     p90     p99  p99.99     max"]
    for label, key in (("position mm", "position_mm"), ("orientation deg", "orientation_deg"), ("marker mm", "marker_mm")):
        lines.append(f"{label:<15}" + "".join(f"{rep[key][k]:8.2f}" for k in STAT_KEYS))
    j = rep["jitter"]
    lines.append(f"jitter mm/frame^2: solved {j['solved_mm_per_frame2']:.3f}, truth {j['truth_mm_per_frame2']:.3f}")
    return "\n".join(lines)
