"""The solve pipeline: a raw marker take to a clean skeleton animation, no cleaning pass before it.

``take -> labels mapped to the layout -> temporal outliers -> outlier removal (pairwise distance
ranges seen in training) -> short gaps filled -> local frame (robust torso fit) -> network per frame
-> world -> Savitzky-Golay -> SVD orthogonalization -> fixed bone lengths + IK -> marker fit
(:mod:`perfcap.body.refine`) -> BVH``.

A take plan comes first, from a sample of frames: the actor's size, (with ``calibrate``, on by
default) the marker offsets of this actor, read from a first pass by the configuration network
(:mod:`perfcap.body.config_net`; a model file without one measures them from the first pass's joints
by least squares) and fed to the network as the marker configuration, and the bone lengths (limbs
measured from the markers).
"""

from __future__ import annotations

import contextlib
import gzip
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from perfcap.anim import rotations as R
from perfcap.anim.bvh import Bvh, pose_to_channels
from perfcap.anim.filters import savgol
from perfcap.anim.skeleton import Skeleton, fk, local_positions
from perfcap.body import gaps
from perfcap.body.c3d import TakeFrames
from perfcap.body.config_net import ConfigNet, ConfigNetConfig, frame_features
from perfcap.body.frame import TORSO_MARKERS, TorsoReference, drop_violators, fit_frame, to_world
from perfcap.body.layout import Layout, layout_from_dict
from perfcap.body.model import ModelConfig, Solver
from perfcap.body.refine import calibrate_bones, refine_pose, twist_restarts
from perfcap.config import REPO_ROOT
from perfcap.errors import PerfcapError, no_such

DEFAULT_MODEL = REPO_ROOT / "models" / "body" / "solver.pt"
OUTPUT_SUFFIXES = (".bvh", ".bvh.gz", ".glb", ".gltf", ".usd", ".usda", ".usdc", ".fbx")  # solve(out=...), by suffix


@dataclass
class LoadedSolver:
    model: Solver
    layout: Layout
    skeleton: Skeleton  # the training skeleton (joint names, parents, rest offsets)
    root_joint: int  # the joint carrying the root translation (Hips)
    joints: list[int]  # skeleton joints the network predicts, in output order
    reference: TorsoReference  # torso markers in the reference joint's frame
    dist_lo: np.ndarray  # [M, M] pairwise marker distance range seen in training (cm)
    dist_hi: np.ndarray
    config_net: ConfigNet | None = None  # the configuration from many frames (perfcap.body.config_net)
    first_pass: Solver | None = None  # the network whose output config_net reads (default: model)


@dataclass
class Solution:
    skeleton: Skeleton  # the solved actor's skeleton (bone lengths fixed over the take)
    global_rot: np.ndarray  # [F, J, 3, 3]
    global_pos: np.ndarray  # [F, J, 3] cm
    local_rot: np.ndarray  # [F, J, 3, 3]
    root_pos: np.ndarray  # [F, 3] cm, the root joint's local position
    rate_hz: float
    inliers: np.ndarray | None = None  # [F, M] markers the solve used (visible and not outliers)


@dataclass
class SolveConfig:
    """Every constant of the solve, in one place (``perfcap body solve --config FILE.toml`` loads one;
    reports store it). Times are in seconds and converted with each take's frame rate, so a 120 Hz take
    is treated as the same motion as a 30 Hz one, not as four times slower."""

    # The take plan, from a sample of frames (module docstring).
    plan_frames: int = 2000  # frames spread over the take that fix size, configuration and bone lengths
    calibrate: bool = True  # measure this actor's marker offsets (else the layout's mean)
    calibrate_shrink: float = 0.25  # pull of the measured offsets back to the layout mean
    calibrate_max_cm: float = 6.0  # largest change from the mean (what the network saw in training)
    calibrate_rounds: int = 1  # network solve and offset fit, alternated this many times
    calibrate_net: bool = True  # the configuration network reads the offsets where the model has one
    calibrate_net_frames: int = 64  # frames per estimate (what it was trained on); estimates averaged
    # Where the first pass does not know the motion, the network follows it: "fit" also solves with the
    # offsets of the fit and keeps whichever explains the markers better after its second pass.
    calibrate_net_check: str = "fit"
    # How the check compares them: "marker_fit", the mean marker error after one marker fit on the plan's
    # bone frames (the winner's fit then measures the bones); "network", the median error of the
    # network's pose alone (v3's first rule; on half of a real HDM05 take the two tied at 41.3 / 41.0 mm
    # and the fit's offsets, the worse, won: 41.1 mm against 29.0 after the solve).
    calibrate_check_by: str = "marker_fit"
    measure_bones: bool = True  # limb lengths from the markers after one marker fit (with refine)
    bone_frames: int = 500  # of the plan's frames
    # Outliers.
    distance_margin: float = 0.08  # relative widening of the training distance ranges
    temporal_radius_s: float = 0.1  # neighbours in time that predict a sample (3 a side, spread over this)
    temporal_threshold_cm: float = 8.0  # farther than this from every prediction: an outlier
    # Gaps (perfcap.body.gaps), local frame and filter.
    gap_fill: str = "linear"  # none, linear, spline or rigid: how gaps are filled before the network
    max_gap_s: float = 0.1  # longest gap filled
    frame_gap_s: float = 0.1  # pelvis frames not fixed exactly are interpolated over gaps up to this
    smooth_s: float = 0.1  # Savitzky-Golay window over the network's output (at least 5 frames)
    network_batch: int = 4096  # frames per network call
    # Marker fit after the network (perfcap.body.refine).
    refine: bool = True
    refine_hz: float = 30.0  # corrections fitted at about this rate, interpolated between
    refine_iters: int = 4  # Levenberg-Marquardt iterations
    refine_smooth_s: float = 0.3  # Savitzky-Golay window over the corrections
    refine_ref_s: float = 0.23  # median window of a jumping frame's neighbours
    refine_jump_deg: float = 10.0  # a correction this far from its neighbours' median is refitted
    # The fit's pull toward the network: the configuration a solve finds is centimetres off, and fitting
    # the markers exactly with it moves the joints by as much (20 and 2 chosen on validation: p90 21.2
    # -> 20.8 mm, 10.8 -> 8.9 deg with the configuration found; the older 1 and 0.5 suit a known one).
    prior_rot: float = 20.0  # cost per rad^2 of rotation correction
    prior_pos: float = 2.0  # cost per cm^2 of root correction
    huber_cm: float = 2.0  # quadratic below, linear above
    fill_weight: float = 0.3  # weight of a gap-filled sample against a seen one
    twist_trigger_cm: float = 8.0  # forearm restarts where its markers stay this far off ...
    twist_min_fraction: float = 0.1  # ... in at least this share of a chunk's frames
    twist_hold_s: float = 1.0  # a restart's choice is median-filtered over this
    # Execution.
    # network precision: auto (bf16 where the CPU has bf16 units, AMX or AVX-512 BF16: docs/precision.md), bf16, fp32
    precision: str = "auto"
    chunk_frames: int = 8192  # frames solved at once (memory)

    @staticmethod
    def load(path: str | os.PathLike) -> "SolveConfig":
        """A TOML file of any of the fields; unknown keys and wrong types are refused."""
        from perfcap.anim.io import read_document, settings_from

        cfg = settings_from(SolveConfig, read_document(path, "a TOML file of solve settings"), str(path))
        if cfg.precision not in ("auto", "bf16", "fp32"):
            raise PerfcapError(f"{path}: precision must be auto, bf16 or fp32")
        from perfcap.body.gaps import FILLS

        if cfg.gap_fill not in FILLS:
            raise PerfcapError(f"{path}: gap_fill must be one of {', '.join(FILLS)}")
        if cfg.calibrate_net_check not in ("fit", "none"):
            raise PerfcapError(f"{path}: calibrate_net_check must be fit or none")
        if cfg.calibrate_check_by not in ("marker_fit", "network"):
            raise PerfcapError(f"{path}: calibrate_check_by must be marker_fit or network")
        return cfg

    def to_dict(self) -> dict:
        from dataclasses import asdict

        return asdict(self)

    def bf16(self) -> bool:
        """Whether the network runs in bfloat16: ``precision``, or for ``auto`` what the CPU runs fast."""
        from perfcap.config import cpu_has_fast_bf16

        return cpu_has_fast_bf16() if self.precision == "auto" else self.precision == "bf16"


def frames_of(seconds: float, rate_hz: float, odd: bool = False, minimum: int = 1) -> int:
    """A duration in frames at ``rate_hz`` (rounded, at least ``minimum``; odd when asked, for filters)."""
    n = max(minimum, int(round(seconds * rate_hz)))
    return n | 1 if odd else n


def read_model_file(path: str | os.PathLike) -> dict:
    """A body model file's contents, read with ``weights_only=True``: tensors and plain data, nothing
    that runs code. A file holding other objects (an old export, or a crafted one) is refused."""
    from perfcap.modelfile import load_checkpoint

    p = Path(path)
    if not p.exists():
        raise no_such(p)
    try:
        return load_checkpoint(p, "a perfcap body model")
    except PerfcapError as e:
        if "refused:" in str(e):
            raise PerfcapError(f"{e}; a checkpoint of your own run is re-exported with "
                               "'python -m perfcap.body.export CHECKPOINT OUT'") from None
        raise


def load_solver(path: str | os.PathLike | None = None) -> LoadedSolver:
    import json

    from perfcap.modelfile import build_model, config_from

    p = Path(path) if path else DEFAULT_MODEL
    ck = read_model_file(p)

    def bad(msg: str) -> PerfcapError:
        return PerfcapError(f"{p}: not a perfcap body model ({msg})")

    try:
        cfg = config_from(ModelConfig, ck["model_cfg"], p, "a perfcap body model")
        sk = ck["skeleton"]
        names = [str(n) for n in sk["names"]]
        skel = Skeleton(names, np.asarray(sk["parents"], dtype=np.int64), np.asarray(sk["offsets"], dtype=np.float64))
        layout = layout_from_dict(json.loads(ck["layout_json"]), str(p))
        reference = TorsoReference.from_dict(ck["reference"])
        joints = [int(j) for j in ck["solved_joints"]]
        lo, hi = np.asarray(ck["dist_lo"], dtype=np.float64), np.asarray(ck["dist_hi"], dtype=np.float64)
        root = int(sk["root_joint"])
    except (KeyError, TypeError, RuntimeError, ValueError, OverflowError, RecursionError) as e:
        raise bad(f"{type(e).__name__}: {str(e)[:200]}") from None
    j, m, k = skel.num_joints, layout.num_markers, layout.joints.shape[1]
    if skel.offsets.shape != (j, 3) or not np.isfinite(skel.offsets).all() or len(skel.parents) != j:
        raise bad(f"skeleton offsets of shape {skel.offsets.shape} for {j} joints, or not finite")
    if not 0 <= root < j or any(not 0 <= q < j for q in joints) or len(set(joints)) != len(joints):
        raise bad(f"root joint {root} or solved joints outside the skeleton's {j}")
    if (cfg.num_markers, cfg.num_influences, cfg.num_joints) != (m, k, len(joints)):
        raise bad(f"network for {cfg.num_markers} markers x {cfg.num_influences} influences and {cfg.num_joints} "
                  f"joints, the file's layout has {m} x {k} and {len(joints)} solved joints")
    if lo.shape != (m, m) or hi.shape != (m, m) or not (np.isfinite(lo).all() and np.isfinite(hi).all()):
        raise bad(f"distance ranges of shape {lo.shape} and {hi.shape}, expected ({m}, {m}) finite numbers")
    t = reference.positions.shape[0] if reference.positions.ndim else -1
    shapes = [tuple(x.shape) for x in (reference.positions, reference.weights, reference.lo, reference.hi, reference.rigid)]
    if shapes != [(t, 3), (t,), (t, t), (t, t), (t,)] or not all(
            torch.isfinite(x).all() for x in (reference.positions, reference.weights, reference.lo, reference.hi)):
        raise bad(f"torso reference of shapes {shapes}, or not finite")
    try:
        layout = layout.for_skeleton(skel.names)
    except PerfcapError as e:
        raise bad(str(e)) from None
    model = build_model(lambda: Solver(cfg), ck.get("model"), p, "a perfcap body model")
    net = None
    if "config_net" in ck:
        ncfg = config_from(ConfigNetConfig, ck.get("config_net_cfg"), p, "a perfcap body model")
        if (ncfg.num_markers, ncfg.num_influences) != (m, k):
            raise bad(f"configuration network for {ncfg.num_markers} x {ncfg.num_influences} markers, the layout has {m} x {k}")
        net = build_model(lambda: ConfigNet(ncfg), ck["config_net"], p, "a perfcap body model")
    first = build_model(lambda: Solver(cfg), ck["first_pass"], p, "a perfcap body model") if "first_pass" in ck else None
    return LoadedSolver(model, layout, skel, root, joints, reference, lo, hi, net, first)


# ---------------------------------------------------------------- pipeline pieces

def remove_outliers(positions: torch.Tensor, visible: torch.Tensor, lo: np.ndarray, hi: np.ndarray,
                    margin: float = 0.08, chunk: int = 8192) -> torch.Tensor:
    """Holden's outlier removal: per frame drop the worst pairwise-distance violator until every pair of
    remaining markers lies within the range seen in training (widened by ``margin``). ``[F, M]`` bool."""
    lo_t = torch.as_tensor(lo * (1 - margin) - 1.0, dtype=positions.dtype)
    hi_t = torch.as_tensor(hi * (1 + margin) + 1.0, dtype=positions.dtype)
    out = [drop_violators(positions[s:s + chunk], visible[s:s + chunk], lo_t, hi_t)
           for s in range(0, positions.shape[0], chunk)]
    return torch.cat(out)


def temporal_outliers(positions: np.ndarray, visible: np.ndarray, frames: np.ndarray | None = None,
                      radius: int = 3, threshold_cm: float = 8.0, step: int = 1) -> np.ndarray:
    """Samples that no straight line through two visible neighbours in time comes near: ``[n, M]`` bool.

    For each frame of ``frames`` (default: all) and marker, every pair of its visible samples within
    ``radius`` neighbours (every ``step``-th frame: the same span of time at any rate) predicts it by
    linear inter- or extrapolation; a sample farther than
    ``threshold_cm`` from the best prediction is an outlier. A ghost or a shifted marker jumps away
    from its own track for a frame, which the pairwise distance test misses when the marker's few
    neighbours on the body (a hand's two) are occluded. The best of many pairs is robust to neighbours
    that are themselves shifted, and at 30 Hz a real hand's acceleration stays under 2 cm of
    prediction error in 99 % of samples. A sample with one visible neighbour only is an outlier when it
    lies more than ``threshold_cm`` per frame of distance, plus one, from it; with none, it is kept.
    ``positions [F, M, 3]`` cm, ``visible [F, M]`` bool.
    """
    f = positions.shape[0]
    t = torch.arange(f) if frames is None else torch.as_tensor(np.asarray(frames))
    x, vis = torch.as_tensor(positions), torch.as_tensor(visible)  # torch: about twice numpy's speed here
    offsets = [k * step for k in range(-radius, radius + 1) if k]
    here = x[t]
    at = [x[(t + a).clamp(0, f - 1)] for a in offsets]  # each neighbour's track, gathered once
    seen = [vis[(t + a).clamp(0, f - 1)] & ((t + a >= 0) & (t + a < f))[:, None] for a in offsets]
    best = torch.full(here.shape[:2], float("inf"), dtype=here.dtype)  # best pair's prediction error, cm
    near = best.clone()  # nearest single neighbour, cm per frame of distance + 1
    for i, a in enumerate(offsets):
        d = torch.linalg.vector_norm(here - at[i], dim=-1) / (1 + abs(a) / step)
        near = torch.where(seen[i], torch.minimum(near, d), near)
        for j in range(i + 1, len(offsets)):
            pred = at[i] + (at[j] - at[i]) * (-a / (offsets[j] - a))
            best = torch.where(seen[i] & seen[j], torch.minimum(best, torch.linalg.vector_norm(here - pred, dim=-1)),
                               best)
    # With one neighbour only (the end of a take, a marker coming back from a gap) the test is how far
    # it moved: more than threshold_cm per frame of distance, plus one, is no hand at 30 Hz.
    off = torch.where(torch.isfinite(best), best > threshold_cm, torch.isfinite(near) & (near > threshold_cm))
    return (vis[t] & off).numpy()


def _runs(frames: np.ndarray) -> list[tuple[int, int]]:
    """Sorted unique frame indices as ``(start, stop)`` runs of consecutive frames."""
    cut = np.flatnonzero(np.diff(frames) != 1) + 1
    return [(int(r[0]), int(r[-1]) + 1) for r in np.split(frames, cut) if len(r)]


def on_track(take: TakeFrames, frames: np.ndarray, rate_hz: float = 30.0, cfg: SolveConfig = SolveConfig()
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The samples of sorted unique ``frames`` that are visible and on their own track in time
    (:func:`temporal_outliers`, judged with the take around them: each run of consecutive frames is seen
    with the test's reach on both sides), ``[n, M]`` bool, with the frames' positions ``[n, M, 3]`` and
    ``missing [n, M]``."""
    step = frames_of(cfg.temporal_radius_s / 3, rate_hz)
    reach, f = 3 * step, len(take)
    # One test over all the runs, not one per run (a plan's 2,000 scattered frames are 2,000 runs): the
    # runs' windows, merged where they touch, are read once each and laid end to end. No frame reaches
    # into the next window: each window holds the test's reach around its runs, or ends where the take
    # does, which only the first and the last window can.
    windows: list[list[int]] = []
    for a, b in _runs(np.asarray(frames)):
        w0, w1 = max(0, a - reach), min(f, b + reach)
        if windows and w0 <= windows[-1][1]:
            windows[-1][1] = max(windows[-1][1], w1)
        else:
            windows.append([w0, w1])
    ps, ms = zip(*(take.read(w0, w1) for w0, w1 in windows))
    w_start, fr = np.array([w[0] for w in windows]), np.asarray(frames)
    at = np.cumsum([0] + [len(p) for p in ps])[:-1]  # where each window starts when laid out
    w_of = np.searchsorted(w_start, fr, side="right") - 1
    t = fr - w_start[w_of] + at[w_of]
    p_all, v_all = np.concatenate(ps), ~np.concatenate(ms)
    out = temporal_outliers(p_all, v_all, t, radius=3, threshold_cm=cfg.temporal_threshold_cm, step=step)
    return v_all[t] & ~out, p_all[t], ~v_all[t]


def find_inliers(take: TakeFrames, frames: np.ndarray, lo: np.ndarray, hi: np.ndarray, rate_hz: float = 30.0,
                 cfg: SolveConfig = SolveConfig()) -> tuple[torch.Tensor, np.ndarray, np.ndarray]:
    """The samples of sorted unique ``frames`` a solve may trust, ``[n, M]`` bool: on their own track
    (:func:`on_track`) and within the pairwise distance ranges ``lo``, ``hi`` (:func:`remove_outliers`).
    Also returns the frames' positions ``[n, M, 3]`` and ``missing``."""
    vis, x, miss = on_track(take, frames, rate_hz, cfg)
    return remove_outliers(torch.as_tensor(x, dtype=torch.float32), torch.as_tensor(vis), lo, hi,
                           cfg.distance_margin), x, miss


def take_distance_ranges(positions: np.ndarray, missing: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                         min_frames: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """Distance ranges ``[M, M]`` (cm) widened for this take: each pair's training range, united with the
    same range re-centred on the take's median distance of that pair. Another studio places markers its
    own way (a back-waist marker 10 cm lower, a shin marker near the ankle); without this every frame of
    its takes would lose those markers as outliers. Real outliers are rare per pair, so the median
    ignores them. ``positions [F, M, 3]``, ``missing [F, M]`` (a sample of frames is enough)."""
    x = torch.as_tensor(positions, dtype=torch.float32)
    both = ~missing[:, :, None] & ~missing[:, None, :]
    d = torch.where(torch.as_tensor(both), torch.cdist(x, x), torch.tensor(float("nan")))
    # torch's nanmedian (the lower median of an even count) is many times numpy's; pairs never seen
    # together give NaN and keep the training range.
    med = torch.nanmedian(d, dim=0).values.double().numpy()
    shift = np.where((both.sum(0) >= min_frames) & np.isfinite(med), med - (lo + hi) / 2, 0.0)
    return np.minimum(lo, lo + shift), np.maximum(hi, hi + shift)


def torso_scale(positions: torch.Tensor, inliers: torch.Tensor, torso: np.ndarray, reference: TorsoReference) -> float:
    """Actor size relative to the training reference: median ratio of torso pair distances."""
    d = torch.cdist(positions[:, torso], positions[:, torso])
    ref_d = torch.cdist(reference.positions, reference.positions)
    ok = inliers[:, torso, None] & inliers[:, None, torso] & (ref_d > 5.0)
    ratio = (d / ref_d.clamp_min(1e-6))[ok]
    return float(ratio.median()) if ratio.numel() else 1.0


def local_frames(positions: torch.Tensor, inliers: torch.Tensor, torso: np.ndarray, reference: TorsoReference,
                 max_gap: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-frame local frame ``R [F, 3, 3]``, ``t [F, 3]`` of consecutive frames.

    Frames the pelvis markers could not fix exactly are interpolated between the nearest exact frames
    when those are at most ``max_gap`` frames apart (short occlusions), else keep their fallback fit;
    frames with no fit at all take the nearest fitted frame.
    """
    rot, t, quality = fit_frame(positions[:, torso], inliers[:, torso], reference)
    if not bool((quality > 0).any()):
        raise PerfcapError("too few torso markers to solve: no frame has 3 consistent torso markers "
                           f"({', '.join(TORSO_MARKERS)})")
    f = len(quality)
    frames = torch.arange(f)
    good = torch.nonzero(quality > 0)[:, 0]
    nearest = good[torch.searchsorted(good, frames).clamp_max(len(good) - 1)]
    rot, t = rot[nearest].clone(), t[nearest].clone()
    exact = torch.nonzero(quality == 2)[:, 0]
    if max_gap > 0 and len(exact) >= 2:
        nxt = torch.searchsorted(exact, frames).clamp(1, len(exact) - 1)
        a, b = exact[nxt - 1], exact[nxt]
        fill = (quality < 2) & (a < frames) & (frames < b) & (b - a <= max_gap + 1)
        if bool(fill.any()):
            i, a, b = frames[fill], a[fill], b[fill]
            w = ((i - a).float() / (b - a).float())[:, None]
            qa = torch.as_tensor(R.mat_to_quat(rot[a].double().numpy()))
            qb = torch.as_tensor(R.mat_to_quat(rot[b].double().numpy()))
            qb = torch.where((qa * qb).sum(-1, keepdim=True) < 0, -qb, qb)
            q = (1 - w.double()) * qa + w.double() * qb
            rot[i] = torch.as_tensor(R.quat_to_mat(q.numpy()), dtype=rot.dtype)
            t[i] = (1 - w) * t[a] + w * t[b]
    return rot, t


def run_network(solver: LoadedSolver, local_markers: torch.Tensor, inliers: torch.Tensor, config: torch.Tensor,
                chunk: int = 4096, bf16: bool = True, first: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """Network on frames: local markers ``[F, M, 3]``, inliers ``[F, M]``, config ``[M, K, 3]`` (pre-weighted);
    ``first``: the first-pass network where the model file has one."""
    model = solver.first_pass if first and solver.first_pass is not None else solver.model
    rots, poss = [], []
    vis = inliers.float()
    with torch.no_grad():
        for s in range(0, local_markers.shape[0], chunk):
            x = local_markers[s:s + chunk] * vis[s:s + chunk, :, None]
            c = config.expand(x.shape[0], -1, -1, -1)
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                y = model(Solver.pack_input(x, vis[s:s + chunk], c))
            r, p = model.denormalize(y)
            rots.append(r)
            poss.append(p)
    return torch.cat(rots), torch.cat(poss)


def _align(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Minimal rotations ``[..., 3, 3]`` taking directions ``a`` to ``b`` ``[..., 3]``."""
    a = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-9)
    b = b / np.maximum(np.linalg.norm(b, axis=-1, keepdims=True), 1e-9)
    axis = np.cross(a, b)
    s = np.linalg.norm(axis, axis=-1)
    c = np.sum(a * b, axis=-1)
    return R.quat_to_mat(R.quat_from_axis_angle(axis + (s < 1e-9)[..., None] * np.array([1.0, 0, 0]),
                                                np.arctan2(s, c)))


def actor_skeleton(template: Skeleton, global_pos: np.ndarray, root_joint: int) -> Skeleton:
    """The template with each bone's length set to the median solved parent-child distance
    (``global_pos [F, J, 3]`` cm over all skeleton joints), along the template's bone directions."""
    offsets = template.offsets.copy()
    for j, p in enumerate(template.parents):
        if p < 0 or j == root_joint:
            continue
        length = float(np.median(np.linalg.norm(global_pos[:, j] - global_pos[:, p], axis=-1)))
        norm = np.linalg.norm(template.offsets[j])
        if norm > 1e-6:
            offsets[j] = template.offsets[j] / norm * length
    return Skeleton(list(template.names), template.parents.copy(), offsets, dict(template.end_sites))


def ik(skel: Skeleton, global_rot: np.ndarray, global_pos: np.ndarray, root_joint: int
       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Local rotations for a skeleton of fixed bone lengths that follows solved joints.

    Each single-child joint is turned by the smallest rotation that points its bone at the solved child
    position; every other rotation is the solved one. ``global_rot [F, J, 3, 3]``, ``global_pos [F, J, 3]``.
    Returns (local_rot, root_pos [F, 3], global_rot, global_pos) of the fixed-length skeleton.
    """
    parents, offsets, n = skel.parents, skel.offsets, skel.num_joints
    g_rot = global_rot.copy()
    g_pos = np.zeros_like(global_pos)
    children = [skel.children(j) for j in range(n)]
    for j in range(n):
        p = parents[j]
        if p < 0 or j == root_joint:
            g_pos[:, j] = global_pos[:, j] if j == root_joint else 0.0
            continue
        if len(children[p]) == 1 and p != root_joint and np.linalg.norm(offsets[j]) > 1e-6:
            cur = np.einsum("fab,b->fa", g_rot[:, p], offsets[j])
            g_rot[:, p] = _align(cur, global_pos[:, j] - g_pos[:, p]) @ g_rot[:, p]
        g_pos[:, j] = np.einsum("fab,b->fa", g_rot[:, p], offsets[j]) + g_pos[:, p]
    local = g_rot.copy()
    for j in range(n):
        if parents[j] >= 0:
            local[:, j] = np.swapaxes(g_rot[:, parents[j]], -1, -2) @ g_rot[:, j]
    pr = parents[root_joint]
    root_pos = g_pos[:, root_joint] if pr < 0 else \
        np.einsum("fba,fb->fa", g_rot[:, pr], g_pos[:, root_joint] - g_pos[:, pr])
    g_rot2, g_pos2 = fk(local, local_positions(offsets, root_pos, root_joint), parents)
    return local, root_pos, g_rot2, g_pos2


def calibrate_config(layout: Layout, global_rot: np.ndarray, global_pos: np.ndarray, positions: np.ndarray,
                     inliers: np.ndarray, shrink: float = 0.25, max_cm: float = 6.0) -> np.ndarray:
    """This actor's marker offsets ``[M, K, 3]`` measured in the solved joints' frames.

    Per marker, the offsets that best explain its inlier samples by least squares over frames
    (``x - sum_k w_k p_k = sum_k w_k R_k o_k``, linear in the offsets, so blended markers calibrate too;
    a single-joint marker uses the median for robustness), pulled ``shrink`` of the way back to the
    layout mean and clamped to ``max_cm`` from it (what the network saw in training).
    """
    cfg = layout.offsets.copy()
    for m in range(layout.num_markers):
        v = inliers[:, m]
        ks = np.nonzero(layout.weights[m] > 0)[0]
        if v.sum() < 10:
            continue
        js, ws = layout.joints[m, ks], layout.weights[m, ks]
        r = global_rot[v][:, js]  # [n, k, 3, 3]
        rest = positions[v, m] - np.einsum("k,nkc->nc", ws, global_pos[v][:, js])
        if len(ks) == 1:
            est = np.median(np.einsum("nba,nb->na", r[:, 0], rest), axis=0)[None]
        else:
            a = np.concatenate([w * r[:, i] for i, w in enumerate(ws)], axis=-1).reshape(-1, 3 * len(ks))
            est = np.linalg.lstsq(a, rest.reshape(-1), rcond=None)[0].reshape(len(ks), 3)
        delta = (1 - shrink) * (est - layout.offsets[m, ks])
        norm = np.linalg.norm(delta, axis=-1, keepdims=True)
        cfg[m, ks] = layout.offsets[m, ks] + delta * np.minimum(1.0, max_cm / np.maximum(norm, 1e-9))
    return cfg


@dataclass
class TakePlan:
    """What a take's solve fixes once for all frames: actor size, marker configuration, bone lengths,
    and the marker distance ranges for outlier removal."""

    reference: TorsoReference
    config: np.ndarray  # [M, K, 3] cm
    skeleton: Skeleton
    dist_lo: np.ndarray  # [M, M] cm
    dist_hi: np.ndarray


def _raw_solve(solver: LoadedSolver, x: torch.Tensor, inl: torch.Tensor, reference: TorsoReference,
               config: np.ndarray, bf16: bool, max_gap: int = 0, batch: int = 4096, first: bool = False,
               local: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Local frames and the network on frames ``x [F, M, 3]`` with outlier-free ``inl [F, M]``: world
    transforms of all skeleton joints ``[F, J, 3, 3]``, ``[F, J, 3]`` (unfiltered). ``first``: the take
    plan's first pass (the model file's first-pass network where it has one); ``local``: a dict that
    also receives the local frames (``rot [F, 3, 3]``, ``t [F, 3]``)."""
    torso = solver.layout.indices(list(TORSO_MARKERS))
    rigid = torso[reference.rigid.numpy()]
    ref = reference.with_offsets(torch.as_tensor(config[rigid, 0], dtype=torch.float32))
    f_rot, f_t = local_frames(x, inl, torso, ref, max_gap)
    cfg_t = torch.as_tensor(solver.layout.weights[..., None] * config, dtype=torch.float32)
    rot_l, pos_l = run_network(solver, (x - f_t[:, None]) @ f_rot, inl, cfg_t, chunk=batch, bf16=bf16, first=first)
    g_rot, g_pos = all_joints(solver, f_rot[:, None] @ rot_l, to_world(f_rot, f_t, pos_l))
    if local is not None:
        local.update(rot=f_rot, t=f_t)
    return g_rot.double().numpy(), g_pos.double().numpy()


def all_joints(solver: LoadedSolver, rot: torch.Tensor, pos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The network's solved joints ``rot [F, J', 3, 3]``, ``pos [F, J', 3]`` placed among all skeleton
    joints ``[F, J, 3, 3]``, ``[F, J, 3]``; the joints it does not solve (a static top root) are the
    identity at the origin."""
    n = solver.skeleton.num_joints
    out_r = torch.eye(3, dtype=rot.dtype).expand(len(rot), n, 3, 3).clone()
    out_p = torch.zeros(len(pos), n, 3, dtype=pos.dtype)
    out_r[:, solver.joints], out_p[:, solver.joints] = rot, pos
    return out_r, out_p


def estimate_config(solver: LoadedSolver, x: torch.Tensor, inl: torch.Tensor, g_rot: np.ndarray, g_pos: np.ndarray,
                    frame: dict, frames: int = 64, bf16: bool = True) -> np.ndarray:
    """The configuration network's offsets ``[M, K, 3]`` cm from a first pass (given the layout's mean):
    markers ``x [F, M, 3]``, inliers ``inl [F, M]``, its joints ``g_rot``, ``g_pos`` (world, all skeleton
    joints) and local ``frame`` (``rot``, ``t``). The frames are dealt into sets of ``frames``, the set
    size it was trained on (its max pooling grows with the count), and the sets' estimates averaged."""
    lay, f_rot, f_t = solver.layout, frame["rot"], frame["t"]
    n = len(x)
    vis = inl.float()
    local = ((x - f_t[:, None]) @ f_rot) * vis[..., None]
    r = f_rot.double().transpose(-1, -2)[:, None] @ torch.as_tensor(g_rot)
    p = ((torch.as_tensor(g_pos) - f_t[:, None].double()) @ f_rot.double())
    mu = torch.as_tensor(lay.offsets[:, 0], dtype=torch.float32)
    feats = frame_features(local, vis, r.float(), p.float(), torch.as_tensor(lay.joints),
                           torch.as_tensor(lay.weights, dtype=torch.float32), mu)
    sets = max(1, n // frames)
    order = np.random.default_rng(0).permutation(n)[:sets * frames] if n >= frames else \
        np.random.default_rng(0).choice(n, size=frames)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        delta = solver.config_net.estimate(feats[torch.as_tensor(order)].reshape(sets, frames, -1)).mean(0)
    return (lay.offsets + delta.double().numpy()) * (lay.weights > 0)[..., None]


def _refine_kw(cfg: SolveConfig, rate_hz: float) -> dict:
    """The marker fit's settings in frames of a take at ``rate_hz``."""
    step = max(1, int(round(rate_hz / cfg.refine_hz)))
    fit_hz = rate_hz / step
    return {"step": step, "iters": cfg.refine_iters, "prior_rot": cfg.prior_rot, "prior_pos": cfg.prior_pos,
            "huber_cm": cfg.huber_cm, "jump_deg": cfg.refine_jump_deg,
            "smooth_frames": frames_of(cfg.refine_smooth_s, fit_hz, odd=True, minimum=3),
            "ref_frames": frames_of(cfg.refine_ref_s, fit_hz)}


def plan_take(solver: LoadedSolver, take: TakeFrames, rate_hz: float, cfg: SolveConfig = SolveConfig(),
              config: np.ndarray | None = None, actor=None) -> TakePlan:
    """Actor scale, marker configuration and bone lengths, from up to ``cfg.plan_frames`` frames spread
    over the take, so a long take needs one pass of this and one streaming pass.

    The configuration: ``config [M, K, 3]`` when known; an ``actor``'s (:mod:`perfcap.body.actor`, with
    its bone lengths); else the layout's mean, calibrated on the take with ``cfg.calibrate`` (by the
    configuration network with ``cfg.calibrate_net`` where the file has one, :func:`estimate_config`; with
    ``cfg.calibrate_net_check``, the fit's offsets tried beside it and the better kept, compared as
    ``cfg.calibrate_check_by`` says). Bone
    lengths (without an actor): the network's medians (:func:`actor_skeleton`), then with
    ``cfg.measure_bones`` and ``cfg.refine`` the limbs measured from the markers after one marker fit
    on up to ``cfg.bone_frames`` of those frames (:func:`perfcap.body.refine.calibrate_bones`; one
    round: a second, from the same network start, measured no better)."""
    f = len(take)
    bf16 = cfg.bf16()
    idx = np.unique(np.linspace(0, f - 1, min(f, cfg.plan_frames)).astype(np.int64))
    vis_idx, x_idx, miss_idx = on_track(take, idx, rate_hz, cfg)
    vis_count = (~miss_idx).sum(1)
    if vis_count.max() < 4:
        raise PerfcapError(f"too few markers to solve: at most {vis_count.max()} visible in any frame")
    x = torch.as_tensor(x_idx, dtype=torch.float32)
    torso = solver.layout.indices(list(TORSO_MARKERS))
    lo, hi = take_distance_ranges(x_idx, miss_idx, solver.dist_lo, solver.dist_hi)
    inl = remove_outliers(x, torch.as_tensor(vis_idx), lo, hi, cfg.distance_margin)
    reference = solver.reference.scaled(torso_scale(x, inl, torso, solver.reference))
    if actor is not None:
        return TakePlan(reference, actor.config.copy(), actor.skeleton, lo, hi)
    calibrate = config is None and cfg.calibrate
    cfg_z = solver.layout.offsets if config is None else np.asarray(config, dtype=np.float64)
    # Spread-out sample frames are no sequence: no smoothing of the corrections across them; and eight
    # lengths (or a choice between two configurations) need far fewer frames than the plan's sample.
    b = np.unique(np.linspace(0, len(idx) - 1, min(len(idx), cfg.bone_frames)).astype(np.int64))
    x_b, inl_b = x_idx[b], inl.numpy()[b]
    kw = {**_refine_kw(cfg, rate_hz), "step": 1, "smooth_frames": 1, "ref_frames": 1}

    def sample_fit(z: np.ndarray, g_rot: np.ndarray, g_pos: np.ndarray, at=b):
        """The network's bone lengths and one marker fit of its pose on the bone frames (``at``: where
        they lie in ``g_rot``, ``g_pos``)."""
        skel = actor_skeleton(solver.skeleton, g_pos, solver.root_joint)
        local, root_pos, _, _ = ik(skel, g_rot[at], g_pos[at], solver.root_joint)
        return skel, refine_pose(skel, solver.layout, z, local, root_pos, x_b, inl_b, solver.root_joint, **kw)

    frame: dict = {}
    g_rot, g_pos = _raw_solve(solver, x, inl, reference, cfg_z, bf16, batch=cfg.network_batch, first=True,
                              local=frame)
    fitted = None  # the chosen configuration's (skeleton, fit), where the check made one
    by_net = calibrate and cfg.calibrate_net and solver.config_net is not None
    if by_net:
        z_net = estimate_config(solver, x, inl, g_rot, g_pos, frame, cfg.calibrate_net_frames, bf16)
        tried = [z_net]
        if cfg.calibrate_net_check == "fit":
            tried.append(calibrate_config(solver.layout, g_rot, g_pos, x_idx, inl.numpy(), cfg.calibrate_shrink,
                                          cfg.calibrate_max_cm))
        after_fit = len(tried) > 1 and cfg.refine and cfg.calibrate_check_by == "marker_fit"
        best = None
        for z in tried:
            # A check by marker fit reads the bone frames only: the network runs on those alone.
            on = b if after_fit else slice(None)
            r, p = _raw_solve(solver, x[on], inl[on], reference, z, bf16, batch=cfg.network_batch)
            fit = sample_fit(z, r, p, at=slice(None)) if after_fit else None  # (skeleton, (local_rot, root_pos))
            if fit is not None:
                sk, (lr, rp) = fit
                gr, gp = fk(lr, local_positions(sk.offsets, rp, solver.root_joint), sk.parents)
                err = float(np.mean(marker_errors(solver.layout, z, gr, gp, x_b, ~inl_b)))
            else:
                err = float(np.median(marker_errors(solver.layout, z, r, p, x_idx, ~inl.numpy())))
            if best is None or err < best[0]:
                best = (err, z, r, p, fit)
        _, cfg_z, g_rot, g_pos, fitted = best
    for _ in range(cfg.calibrate_rounds if calibrate and not by_net else 0):
        cfg_z = calibrate_config(solver.layout, g_rot, g_pos, x_idx, inl.numpy(), cfg.calibrate_shrink,
                                 cfg.calibrate_max_cm)
        g_rot, g_pos = _raw_solve(solver, x, inl, reference, cfg_z, bf16, batch=cfg.network_batch)
    skel = actor_skeleton(solver.skeleton, g_pos, solver.root_joint)
    if cfg.measure_bones and cfg.refine:
        skel, fit = fitted or sample_fit(cfg_z, g_rot, g_pos)
        skel = calibrate_bones(skel, solver.layout, cfg_z, *fit, x_b, inl_b, solver.root_joint)
    return TakePlan(reference, cfg_z, skel, lo, hi)


@dataclass
class SolvedChunk:
    start: int  # first frame of the chunk in the take
    local_rot: np.ndarray  # [n, J, 3, 3]
    root_pos: np.ndarray  # [n, 3] cm
    global_rot: np.ndarray  # [n, J, 3, 3]
    global_pos: np.ndarray  # [n, J, 3] cm
    inliers: np.ndarray  # [n, M] bool
    positions: np.ndarray  # [n, M, 3] cm, the observed markers of these frames
    missing: np.ndarray  # [n, M] bool


def solve_chunks(solver: LoadedSolver, take: TakeFrames, rate_hz: float, plan: TakePlan,
                 cfg: SolveConfig = SolveConfig(), progress: bool = False):
    """Yield :class:`SolvedChunk` over the take. Each chunk is solved with a filter window of context on
    both sides so the Savitzky-Golay filter sees no seams; memory stays bounded for any take length.

    Per chunk: temporal and pairwise outlier removal, gaps up to ``cfg.max_gap_s`` filled
    (:func:`perfcap.body.gaps.fill`, ``cfg.gap_fill``), network, Savitzky-Golay, SVD, IK. With ``cfg.refine``: then fit the pose to the
    markers (:func:`perfcap.body.refine.refine_pose`, corrections fitted at about ``cfg.refine_hz``), the
    filled samples weighted ``cfg.fill_weight`` (interpolated, so less sure than a seen marker, but where
    a hand has lost its markers for a frame they are all the fit has), and forearm twist restarts."""
    from tqdm import tqdm

    f = len(take)
    bf16 = cfg.bf16()
    window = max(5, int(round(cfg.smooth_s * rate_hz)) | 1)
    max_gap = frames_of(cfg.max_gap_s, rate_hz, minimum=0)
    frame_gap = frames_of(cfg.frame_gap_s, rate_hz, minimum=0)
    pad = max(window, max_gap + 1)  # a chunk sees the whole of a gap it fills and the filter's reach
    kw = _refine_kw(cfg, rate_hz)
    twist = {"trigger_cm": cfg.twist_trigger_cm, "min_fraction": cfg.twist_min_fraction,
             "hold_frames": frames_of(cfg.twist_hold_s, rate_hz, odd=True)}
    bar = tqdm(total=f, desc="solve", unit="frame", disable=not progress, dynamic_ncols=True)
    for s in range(0, f, cfg.chunk_frames):
        e = min(f, s + cfg.chunk_frames)
        lo, hi = max(0, s - pad), min(f, e + pad)
        inl, x, miss = find_inliers(take, np.arange(lo, hi), plan.dist_lo, plan.dist_hi, rate_hz, cfg)
        x_filled, filled = gaps.fill(x, inl.numpy(), cfg.gap_fill, max_gap)
        g_rot, g_pos = _raw_solve(solver, torch.as_tensor(x_filled, dtype=torch.float32),
                                  inl | torch.as_tensor(filled), plan.reference, plan.config, bf16,
                                  max_gap=frame_gap, batch=cfg.network_batch)
        g_rot = R.mat_orthogonalize(savgol(g_rot, window, 2))
        g_pos = savgol(g_pos, window, 2)
        keep = slice(s - lo, s - lo + (e - s))
        local, root_pos, gr, gp = ik(plan.skeleton, g_rot[keep], g_pos[keep], solver.root_joint)
        if cfg.refine:
            weight = np.where(inl.numpy(), 1.0, cfg.fill_weight * filled)[keep]  # [n, M]
            args = (plan.skeleton, solver.layout, plan.config)
            local, root_pos = refine_pose(*args, local, root_pos, x_filled[keep], weight, solver.root_joint, **kw)
            local, root_pos = twist_restarts(*args, local, root_pos, x_filled[keep], weight, solver.root_joint,
                                             **twist, **kw)
            gr, gp = fk(local, local_positions(plan.skeleton.offsets, root_pos, solver.root_joint),
                        plan.skeleton.parents)
        bar.update(e - s)
        yield SolvedChunk(s, local, root_pos, gr, gp, inl[keep].numpy(), x[keep], miss[keep])
    bar.close()


def clean_markers(positions: np.ndarray, missing: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Non-finite samples made missing, missing ones 0: ``[n, M, 3]`` float32 cm, ``[n, M]`` bool."""
    missing = np.asarray(missing, dtype=bool) | ~np.isfinite(positions).all(-1)
    return np.where(missing[..., None], 0.0, positions).astype(np.float32), missing


def _check_take(solver: LoadedSolver, positions: np.ndarray | TakeFrames,
                missing: np.ndarray | None = None) -> TakeFrames:
    """The take as :class:`TakeFrames` (arrays ``[F, M, 3]`` cm and ``[F, M]``, or frames read on demand),
    checked against the model's layout."""
    take = positions if isinstance(positions, TakeFrames) else TakeFrames(*clean_markers(np.asarray(positions), missing))
    m = take.read(0, 1)[1].shape[1]
    if m != solver.layout.num_markers:
        raise PerfcapError(f"take has {m} markers, the model's layout has {solver.layout.num_markers}")
    if len(take) == 0:
        raise PerfcapError("take has no frames")
    return take


class ErrorStats:
    """Mean and percentiles of marker errors (mm), gathered chunk by chunk in fixed memory: a histogram of
    0.01 mm bins up to 2 m (larger errors count in the last bin), so percentiles are exact to 0.01 mm."""

    BIN_MM, BINS = 0.01, 200_000

    def __init__(self) -> None:
        self.counts = np.zeros(self.BINS + 1, np.int64)
        self.sum_mm, self.n = 0.0, 0

    def add(self, errors_mm: np.ndarray) -> None:
        e = np.asarray(errors_mm, np.float64).ravel()
        self.counts += np.bincount(np.minimum(e / self.BIN_MM, self.BINS).astype(np.int64), minlength=self.BINS + 1)
        self.sum_mm += float(e.sum())
        self.n += len(e)

    def mean(self) -> float:
        return self.sum_mm / self.n if self.n else float("nan")

    def percentile(self, q: float) -> float:
        if not self.n:
            return float("nan")
        k = int(np.searchsorted(np.cumsum(self.counts), q / 100 * self.n))
        return (min(k, self.BINS) + 0.5) * self.BIN_MM


def bvh_layout(skel: Skeleton, root_joint: int) -> list[list[str]]:
    """Channels of a solved BVH: position and rotation on the root joints, rotation only elsewhere (Z X Y,
    the Bandai source's order)."""
    return [["Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation"]
            if j == root_joint or skel.parents[j] < 0 else ["Zrotation", "Xrotation", "Yrotation"]
            for j in range(skel.num_joints)]


def marker_error_frames(layout: Layout, config: np.ndarray, global_rot: np.ndarray, global_pos: np.ndarray,
                        positions: np.ndarray) -> np.ndarray:
    """Marker reconstruction error (mm) ``[F, M]``: markers re-synthesized from the solved joints
    (``[F, J, 3, 3]``, ``[F, J, 3]`` cm) and the configuration ``[M, K, 3]``, against the positions
    ``[F, M, 3]`` (missing samples included: mask them)."""
    from perfcap.body.synth import lbs_layout

    f32 = lambda a: np.asarray(a, dtype=np.float32)  # noqa: E731 - mm of error need no float64
    x = lbs_layout(f32(global_rot), f32(global_pos), layout, f32(config))
    return (np.linalg.norm(x - positions, axis=-1) * 10.0).astype(np.float32)


def marker_errors(layout: Layout, config: np.ndarray, global_rot: np.ndarray, global_pos: np.ndarray,
                  positions: np.ndarray, missing: np.ndarray) -> np.ndarray:
    """:func:`marker_error_frames` of the observed samples, ``[n]`` mm (not ``missing [F, M]``)."""
    return marker_error_frames(layout, config, global_rot, global_pos, positions)[~missing]


@dataclass
class SolveResult:
    """What :func:`solve` did: the take's figures, the plan it fixed, and (when kept) the solution."""

    frames: int
    used: float  # fraction of marker samples the solve kept (visible and not outliers)
    marker_error_mm: ErrorStats  # reconstruction error of the observed samples
    plan: TakePlan  # the configuration and skeleton the take was solved with
    cfg: SolveConfig
    solution: Solution | None  # None unless kept
    # Mean reconstruction error (mm) of each marker's observed samples, by name (NaN: never seen). A
    # marker far above the rest is usually placed elsewhere than the layout says (real HDM05: its right
    # shin marker 108 mm against 20-25 for most).
    marker_error_by_marker_mm: dict[str, float] = field(default_factory=dict)

    @property
    def skeleton(self) -> Skeleton:
        return self.plan.skeleton

    def summary(self) -> dict:
        from perfcap.config import precision_name

        e = self.marker_error_mm
        return {"frames": self.frames, "used_fraction": self.used,
                "marker_error_mm": {"mean": e.mean(), "median": e.percentile(50), "p90": e.percentile(90),
                                    "p99": e.percentile(99)},
                "marker_error_by_marker_mm": {k: (round(v, 2) if np.isfinite(v) else None)
                                              for k, v in self.marker_error_by_marker_mm.items()},
                "precision": precision_name(self.cfg.bf16()), "solve_config": self.cfg.to_dict()}

    def worst_markers(self, n: int = 3) -> list[tuple[str, float]]:
        """The ``n`` markers of highest mean reconstruction error, ``(name, mm)``, worst first."""
        seen = [(k, v) for k, v in self.marker_error_by_marker_mm.items() if np.isfinite(v)]
        return sorted(seen, key=lambda kv: -kv[1])[:n]


class _BvhStream:
    """A BVH written chunk by chunk into an open text file: the header with the first chunk (the root's
    rest offset is its first frame), then the motion rows."""

    def __init__(self, fh, skeleton: Skeleton, root_joint: int, frames: int, rate_hz: float):
        self.fh, self.root, self.frames, self.dt = fh, root_joint, frames, 1.0 / rate_hz
        self.skel = Skeleton(list(skeleton.names), skeleton.parents.copy(), skeleton.offsets.copy(),
                             dict(skeleton.end_sites))
        self.chans = bvh_layout(self.skel, root_joint)

    def write(self, c: SolvedChunk) -> None:
        from perfcap.anim.bvh import format_bvh

        part = Bvh(self.skel, self.chans, np.zeros((len(c.root_pos), 1)), self.dt)
        part.motion = pose_to_channels(part, c.local_rot, local_positions(self.skel.offsets, c.root_pos, self.root))
        if c.start == 0:
            self.skel.offsets[self.root] = c.root_pos[0]
            head = format_bvh(Bvh(self.skel, self.chans, part.motion[:0], self.dt))
            self.fh.write(head.replace("Frames: 0", f"Frames: {self.frames}"))
        fmt = " ".join(["%.6f"] * part.motion.shape[1])
        self.fh.write("\n".join(fmt % tuple(row) for row in part.motion) + "\n")


def solve(solver: LoadedSolver, positions: np.ndarray | TakeFrames, missing: np.ndarray | None, rate_hz: float,
          cfg: SolveConfig | None = None, config: np.ndarray | None = None, actor=None,
          out: str | os.PathLike | None = None, inputs: tuple = (), keep: bool = True,
          progress: bool = False) -> SolveResult:
    """Solve a take: the one entry point of ``perfcap body solve``, ``solve-batch``, ``evaluate`` and the
    benchmarks.

    ``positions [F, M, 3]`` cm, Y up, in the model layout's marker order; ``missing [F, M]`` bool; or
    ``positions`` a :class:`TakeFrames` read on demand and ``missing`` ``None`` (an hours-long file in
    bounded memory with ``keep=False``: the marker errors are kept as a histogram, :class:`ErrorStats`).
    ``config [M, K, 3]``: known marker offsets (evaluation's ``--known-config``; users have none);
    ``actor``: a calibrated actor (:mod:`perfcap.body.actor`); neither: the offsets are found on the take
    (``cfg.calibrate``). ``out``: also write the solved take there, atomically, by suffix
    (:data:`OUTPUT_SUFFIXES`): a BVH chunk by chunk (``.bvh.gz`` gzipped); glTF (:mod:`perfcap.anim.gltf`)
    USD (:mod:`perfcap.anim.usd`) or FBX (:mod:`perfcap.anim.fbx`, through Blender) once solved; ``keep``: keep the whole solution in memory (``False`` for hour-long takes written to a
    BVH). Returns what was used, the marker reconstruction error and the solution.
    """
    from perfcap.anim import fbx, gltf, usd
    from perfcap.anim.io import atomic_path

    cfg = cfg or SolveConfig()
    out = Path(out) if out is not None else None
    writer_of = {s: m.write_skeleton for m in (gltf, usd, fbx) for s in m.SUFFIXES}
    whole = writer_of.get(out.suffix.lower()) if out is not None else None  # written from the whole solution
    keep = keep or whole is not None
    take = _check_take(solver, positions, missing)
    plan = plan_take(solver, take, rate_hz, cfg, config, actor)
    f = len(take)
    used, errs, chunks = 0, ErrorStats(), []
    m = solver.layout.num_markers
    err_sum, err_n = np.zeros(m), np.zeros(m, np.int64)
    with contextlib.ExitStack() as stack:
        writer = None
        if out is not None and whole is None:
            tmp = stack.enter_context(atomic_path(out, inputs))
            fh = stack.enter_context(gzip.open(tmp, "wt", compresslevel=6) if out.suffix == ".gz" else open(tmp, "w"))
            writer = _BvhStream(fh, plan.skeleton, solver.root_joint, f, rate_hz)
        for c in solve_chunks(solver, take, rate_hz, plan, cfg, progress=progress):
            if writer:
                writer.write(c)
            used += int(c.inliers.sum())
            e = marker_error_frames(solver.layout, plan.config, c.global_rot, c.global_pos, c.positions)
            errs.add(e[~c.missing])
            err_sum += np.where(c.missing, 0.0, e).sum(0)
            err_n += (~c.missing).sum(0)
            if keep:
                chunks.append(c)
    sol = None
    if keep:
        cat = lambda name: np.concatenate([getattr(c, name) for c in chunks])  # noqa: E731
        sol = Solution(plan.skeleton, cat("global_rot"), cat("global_pos"), cat("local_rot"), cat("root_pos"),
                       rate_hz, cat("inliers"))
    if whole is not None:
        kw = {"used": (solver.layout.names, sol.inliers)} if whole is gltf.write_skeleton else {}  # for the viewer
        whole(out, sol.skeleton, sol.local_rot, local_positions(sol.skeleton.offsets, sol.root_pos, solver.root_joint),
              rate_hz, inputs, **kw)
    by_marker = np.where(err_n > 0, err_sum / np.maximum(err_n, 1), np.nan)
    return SolveResult(f, used / (f * m), errs, plan, cfg, sol, dict(zip(solver.layout.names, by_marker.tolist())))
