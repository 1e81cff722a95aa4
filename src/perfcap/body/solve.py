"""The solve pipeline: a raw marker take to a clean skeleton animation, no cleaning pass before it.

``take -> labels mapped to the layout -> outlier removal (pairwise distance ranges seen in training)
-> local frame (robust torso fit) -> network per frame -> world -> Savitzky-Golay -> SVD
orthogonalization -> fixed bone lengths + IK -> BVH``.

Optionally (``calibrate``, on by default) a second pass: the marker offsets of this actor are
measured from the first pass's solved joints and fed to the network as the marker configuration.
"""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from perfcap.anim import rotations as R
from perfcap.anim.bvh import Bvh, pose_to_channels, write_bvh
from perfcap.anim.filters import savgol
from perfcap.anim.skeleton import Skeleton, fk
from perfcap.body.frame import TORSO_MARKERS, TorsoReference, drop_violators, fit_frame, to_world
from perfcap.body.layout import Layout, layout_from_dict
from perfcap.body.model import ModelConfig, Solver
from perfcap.config import REPO_ROOT
from perfcap.errors import PerfcapError

DEFAULT_MODEL = REPO_ROOT / "models" / "body" / "solver.pt"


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


@dataclass
class Solution:
    skeleton: Skeleton  # the solved actor's skeleton (bone lengths fixed over the take)
    global_rot: np.ndarray  # [F, J, 3, 3]
    global_pos: np.ndarray  # [F, J, 3] cm
    local_rot: np.ndarray  # [F, J, 3, 3]
    root_pos: np.ndarray  # [F, 3] cm, the root joint's local position
    rate_hz: float
    inliers: np.ndarray | None = None  # [F, M] markers the solve used (visible and not outliers)


def load_solver(path: str | os.PathLike | None = None) -> LoadedSolver:
    p = Path(path) if path else DEFAULT_MODEL
    try:
        ck = torch.load(p, map_location="cpu", weights_only=False)
        model = Solver(ModelConfig(**ck["model_cfg"]))
        model.load_state_dict({k: v.float() for k, v in ck["model"].items()})
    except FileNotFoundError:
        raise PerfcapError(f"{p}: no such model file") from None
    except (KeyError, RuntimeError, ValueError, EOFError) as e:
        raise PerfcapError(f"{p}: not a perfcap body model ({e})") from None
    import json

    model.eval()
    sk = ck["skeleton"]
    skel = Skeleton(sk["names"], np.array(sk["parents"]), np.array(sk["offsets"]))
    layout = layout_from_dict(json.loads(ck["layout_json"]), str(p))
    return LoadedSolver(model, layout.for_skeleton(skel.names), skel, int(sk["root_joint"]), list(ck["solved_joints"]),
                        TorsoReference.from_dict(ck["reference"]),
                        np.asarray(ck["dist_lo"]), np.asarray(ck["dist_hi"]))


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


def torso_scale(positions: torch.Tensor, inliers: torch.Tensor, torso: np.ndarray, reference: TorsoReference) -> float:
    """Actor size relative to the training reference: median ratio of torso pair distances."""
    d = torch.cdist(positions[:, torso], positions[:, torso])
    ref_d = torch.cdist(reference.positions, reference.positions)
    ok = inliers[:, torso, None] & inliers[:, None, torso] & (ref_d > 5.0)
    ratio = (d / ref_d.clamp_min(1e-6))[ok]
    return float(ratio.median()) if ratio.numel() else 1.0


def local_frames(positions: torch.Tensor, inliers: torch.Tensor, torso: np.ndarray, reference: TorsoReference
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-frame local frame ``R [F, 3, 3]``, ``t [F, 3]``; frames where the fit fails take the nearest good one."""
    rot, t, ok = fit_frame(positions[:, torso], inliers[:, torso], reference)
    if not bool(ok.any()):
        raise PerfcapError("too few torso markers to solve: no frame has 3 consistent torso markers "
                           f"({', '.join(TORSO_MARKERS)})")
    good = torch.nonzero(ok)[:, 0]
    nearest = good[torch.searchsorted(good, torch.arange(len(ok))).clamp_max(len(good) - 1)]
    return rot[nearest], t[nearest]


def run_network(solver: LoadedSolver, local_markers: torch.Tensor, inliers: torch.Tensor, config: torch.Tensor,
                chunk: int = 4096, bf16: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """Network on frames: local markers ``[F, M, 3]``, inliers ``[F, M]``, config ``[M, K, 3]`` (pre-weighted)."""
    rots, poss = [], []
    vis = inliers.float()
    with torch.no_grad():
        for s in range(0, local_markers.shape[0], chunk):
            x = local_markers[s:s + chunk] * vis[s:s + chunk, :, None]
            c = config.expand(x.shape[0], -1, -1, -1)
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                y = solver.model(Solver.pack_input(x, vis[s:s + chunk], c))
            r, p = solver.model.denormalize(y)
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


def fit_skeleton(template: Skeleton, global_rot: np.ndarray, global_pos: np.ndarray, root_joint: int
                 ) -> tuple[Skeleton, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Fixed bone lengths from the solved joints, then IK so each bone points at its solved child.

    ``global_rot [F, J, 3, 3]``, ``global_pos [F, J, 3]`` (all skeleton joints). Bone lengths are the
    median over the take of the solved parent-child distances, along the template's bone directions.
    Each single-child joint's rotation is turned by the smallest rotation that points its bone at the
    solved child position. Returns (skeleton, local_rot, root_pos, global_rot, global_pos).
    """
    parents = template.parents
    n = template.num_joints
    offsets = template.offsets.copy()
    for j in range(n):
        p = parents[j]
        if p < 0 or j == root_joint:
            continue
        length = float(np.median(np.linalg.norm(global_pos[:, j] - global_pos[:, p], axis=-1)))
        d = template.offsets[j]
        norm = np.linalg.norm(d)
        offsets[j] = d / norm * length if norm > 1e-6 else d
    skel = Skeleton(list(template.names), parents.copy(), offsets, dict(template.end_sites))
    g_rot = global_rot.copy()
    children = [skel.children(j) for j in range(n)]
    f = global_rot.shape[0]
    g_pos = np.zeros_like(global_pos)
    for j in range(n):
        p = parents[j]
        if p < 0:
            g_pos[:, j] = global_pos[:, j] if j == root_joint else 0.0
            continue
        if j == root_joint:
            g_pos[:, j] = global_pos[:, j]
            continue
        if len(children[p]) == 1 and p != root_joint and np.linalg.norm(offsets[j]) > 1e-6:
            cur = np.einsum("fab,b->fa", g_rot[:, p], offsets[j])
            want = global_pos[:, j] - g_pos[:, p]
            turn = _align(cur, want)
            g_rot[:, p] = turn @ g_rot[:, p]
            # keep the parent's descendants' solved orientation: only the parent turns
        g_pos[:, j] = np.einsum("fab,b->fa", g_rot[:, p], offsets[j]) + g_pos[:, p]
    local = g_rot.copy()
    for j in range(n):
        p = parents[j]
        if p >= 0:
            local[:, j] = np.swapaxes(g_rot[:, p], -1, -2) @ g_rot[:, j]
    root_pos = g_pos[:, root_joint] if parents[root_joint] < 0 else \
        np.einsum("fba,fb->fa", g_rot[:, parents[root_joint]], g_pos[:, root_joint] - g_pos[:, parents[root_joint]])
    lp = np.broadcast_to(offsets, (f, n, 3)).copy()
    lp[:, root_joint] = root_pos
    g_rot2, g_pos2 = fk(local, lp, parents)
    return skel, local, root_pos, g_rot2, g_pos2


def calibrate_config(layout: Layout, global_rot: np.ndarray, global_pos: np.ndarray, positions: np.ndarray,
                     inliers: np.ndarray, shrink: float = 0.5, max_cm: float = 4.0) -> np.ndarray:
    """This actor's marker offsets ``[M, K, 3]`` measured in the solved joints' frames.

    For single-influence markers the median local offset over inlier frames, pulled ``shrink`` of the way
    back to the layout mean and clamped to ``max_cm`` from it (what the network saw in training);
    blended markers keep the mean.
    """
    cfg = layout.offsets.copy()
    for m in range(layout.num_markers):
        if (layout.weights[m] > 0).sum() != 1 or inliers[:, m].sum() < 10:
            continue
        j = layout.joints[m, 0]
        v = inliers[:, m]
        loc = np.einsum("fba,fb->fa", global_rot[v, j], positions[v, m] - global_pos[v, j])
        est = np.median(loc, axis=0)
        delta = (1 - shrink) * (est - layout.offsets[m, 0])
        norm = np.linalg.norm(delta)
        cfg[m, 0] = layout.offsets[m, 0] + delta * min(1.0, max_cm / max(norm, 1e-9))
    return cfg


def _pass(solver: LoadedSolver, x: torch.Tensor, inl: torch.Tensor, f_rot, f_t, config: np.ndarray,
          bf16: bool) -> tuple[np.ndarray, np.ndarray]:
    cfg_t = torch.as_tensor(solver.layout.weights[..., None] * config, dtype=torch.float32)
    local = (x - f_t[:, None]) @ f_rot
    rot_l, pos_l = run_network(solver, local, inl, cfg_t, bf16=bf16)
    g_rot = (f_rot[:, None] @ rot_l).numpy().astype(np.float64)
    g_pos = to_world(f_rot, f_t, pos_l).numpy().astype(np.float64)
    return g_rot, g_pos


def solve_markers(solver: LoadedSolver, positions: np.ndarray, missing: np.ndarray, rate_hz: float,
                  config: np.ndarray | None = None, calibrate: bool | None = None, smooth_s: float = 0.1,
                  bf16: bool = True, chunk_frames: int = 20000, progress: bool = False) -> Solution:
    """Solve a take. ``positions [F, M, 3]`` cm, Y up, in the layout's marker order; ``missing [F, M]``.

    ``config`` ``[M, K, 3]``: known marker offsets (default: the layout's mean, then calibrated on the
    take unless ``calibrate=False``). Long takes go through in chunks of ``chunk_frames``.
    """
    positions = np.asarray(positions, dtype=np.float64)
    f, m = positions.shape[:2]
    if m != solver.layout.num_markers:
        raise PerfcapError(f"take has {m} markers, the model's layout has {solver.layout.num_markers}")
    if f == 0:
        raise PerfcapError("take has no frames")
    missing = np.asarray(missing, dtype=bool) | ~np.isfinite(positions).all(-1)
    positions = np.where(missing[..., None], 0.0, positions)
    vis_count = (~missing).sum(1)
    if vis_count.max() < 4:
        raise PerfcapError(f"too few markers to solve: at most {vis_count.max()} visible in any frame")
    if calibrate is None:
        calibrate = config is None
    layout, skel = solver.layout, solver.skeleton
    torso = layout.indices(list(TORSO_MARKERS))
    x_all = torch.as_tensor(positions, dtype=torch.float32)
    inl_all = remove_outliers(x_all, torch.as_tensor(~missing), solver.dist_lo, solver.dist_hi)
    scale = torso_scale(x_all, inl_all, torso, solver.reference)
    reference = solver.reference.scaled(scale)
    config = layout.offsets if config is None else np.asarray(config, dtype=np.float64)

    from tqdm import tqdm

    g_rot = np.zeros((f, len(solver.joints), 3, 3))
    g_pos = np.zeros((f, len(solver.joints), 3))
    starts = range(0, f, chunk_frames)
    for s in tqdm(starts, desc="solve", unit="chunk", disable=not progress or len(starts) == 1):
        sl = slice(s, min(f, s + chunk_frames))
        f_rot, f_t = local_frames(x_all[sl], inl_all[sl], torso, reference)
        g_rot[sl], g_pos[sl] = _pass(solver, x_all[sl], inl_all[sl], f_rot, f_t, config, bf16)
    all_rot = np.broadcast_to(np.eye(3), (f, skel.num_joints, 3, 3)).copy()
    all_pos = np.zeros((f, skel.num_joints, 3))

    def assemble(gr, gp):
        all_rot[:, solver.joints], all_pos[:, solver.joints] = gr, gp
        return all_rot.copy(), all_pos.copy()

    if calibrate:
        gr, gp = assemble(g_rot, g_pos)
        cal = calibrate_config(layout, gr, gp, positions, inl_all.numpy())
        for s in starts:
            sl = slice(s, min(f, s + chunk_frames))
            f_rot, f_t = local_frames(x_all[sl], inl_all[sl], torso, reference)
            g_rot[sl], g_pos[sl] = _pass(solver, x_all[sl], inl_all[sl], f_rot, f_t, cal, bf16)
    window = max(5, int(round(smooth_s * rate_hz)) | 1)
    g_rot = R.mat_orthogonalize(savgol(g_rot, window, 2))
    g_pos = savgol(g_pos, window, 2)
    gr, gp = assemble(g_rot, g_pos)
    actor, local, root_pos, gr2, gp2 = fit_skeleton(skel, gr, gp, solver.root_joint)
    return Solution(actor, gr2, gp2, local, root_pos, rate_hz, inl_all.numpy())


def solution_to_bvh(sol: Solution, root_joint: int) -> Bvh:
    """A BVH of the solution: the root joint with position and rotation channels, others rotation only
    (Z X Y order, as the Bandai source), at the take's frame rate."""
    names = sol.skeleton.names
    chans = []
    for j in range(len(names)):
        if j == root_joint or sol.skeleton.parents[j] < 0:
            chans.append(["Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation"])
        else:
            chans.append(["Zrotation", "Xrotation", "Yrotation"])
    skel = Skeleton(list(names), sol.skeleton.parents.copy(), sol.skeleton.offsets.copy(), dict(sol.skeleton.end_sites))
    skel.offsets[root_joint] = sol.root_pos[0]
    bvh = Bvh(skel, chans, np.zeros((sol.global_rot.shape[0], sum(len(c) for c in chans))), 1.0 / sol.rate_hz)
    lp = np.broadcast_to(skel.offsets, sol.global_pos.shape).copy()
    lp[:, root_joint] = sol.root_pos
    bvh.motion = pose_to_channels(bvh, sol.local_rot, lp)
    return bvh


# ---------------------------------------------------------------- CLI

def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("take", help="marker take: .c3d, .trc, .csv or .npz")
    p.add_argument("-o", "--output", required=True, help="output .bvh (or .bvh.gz)")
    p.add_argument("--model", help="solver model file (default: the shipped model)")
    p.add_argument("--layout", help="marker layout JSON (default: the model's layout)")
    p.add_argument("--up", choices=["x", "y", "z"], help="up axis of the take (default: from the file type)")
    p.add_argument("--no-calibrate", action="store_true", help="use the layout's mean marker offsets")
    p.add_argument("--fp32", action="store_true", help="run the network in float32 instead of bfloat16")


def run(args: argparse.Namespace) -> int:
    from perfcap.anim.io import check_output
    from perfcap.body.c3d import map_to_layout, read_markers
    from perfcap.body.layout import read_layout

    check_output(args.output, [args.take])
    solver = load_solver(args.model)
    if args.layout:
        solver.layout = read_layout(args.layout).for_skeleton(solver.skeleton.names)
        if solver.layout.num_markers != solver.model.cfg.num_markers:
            raise PerfcapError(f"{args.layout}: {solver.layout.num_markers} markers, the model takes "
                               f"{solver.model.cfg.num_markers}")
    take = read_markers(args.take, up=args.up)
    positions, missing = map_to_layout(take, solver.layout)
    sol = solve_markers(solver, positions, missing, take.rate_hz, calibrate=not args.no_calibrate,
                        bf16=not args.fp32, progress=True)
    write_bvh(args.output, solution_to_bvh(sol, solver.root_joint), inputs=(args.take,))
    used = sol.inliers.mean() * 100
    print(f"wrote {args.output}: {positions.shape[0]} frames at {take.rate_hz:g} Hz, {used:.1f} % of marker samples used")
    return 0
