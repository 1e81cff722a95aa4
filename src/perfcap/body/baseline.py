"""The classic baseline: per-frame nonlinear least squares of the skeleton pose to the visible markers.

What a traditional optical solver does on uncleaned data, for a side-by-side with the neural solver:
for every frame, find the root position and the joint rotations whose markers, put on the skeleton by
the same layout LBS as the synthesis (:func:`perfcap.body.synth.lbs`), best match the **visible**
markers in plain L2 (``scipy.optimize.least_squares``, Levenberg-Marquardt). No learned prior, no outlier
rejection: a shifted or swapped marker pulls the pose with the full weight of its squared error.

Parametrization per frame: the root joint's local position ``t`` (cm) and, for every joint that carries
a marker or has a descendant that does, a rotation vector ``theta_j`` (rad) on top of the warm start,
``R_j = W_j exp([theta_j]x)``, with ``W_j`` the previous frame's solution (so ``theta`` stays small and
the rotation vector never wraps). A weak damping toward the previous frame (``damping_cm_per_rad``,
``damping_root``) keeps directions that the visible markers do not constrain (a bone twist seen by one
marker, a limb whose markers are all occluded) where they were: the Levenberg-Marquardt damping of any
tracking solver, not a pose prior.

The Jacobian is analytic: a right perturbation ``exp(eps)`` of joint ``j``'s global rotation moves a
point ``y`` of its subtree by ``(G_j eps) x (y - p_j)``, and ``eps = J_r(theta) dtheta`` with ``J_r`` the
right Jacobian of SO(3). A frame costs at most ``max_nfev`` (10) LM iterations of a ``[3V + 3 + 3S, 3 + 3S]``
system (``V`` visible markers, ``S`` solved joints): measured 127 frames per CPU-second on clean markers
and 57 under the paper's noise (a 245-frame take, first-frame restarts included; one thread), which was
30-70 frames/s of wall time on the shared 2-core machine when it was lightly loaded.

First frame: the root is placed by a rigid (Kabsch) fit of the torso markers to their rest-pose
positions (:func:`perfcap.body.frame.kabsch`, dropping badly fitting markers), the other joints start at
the rest pose, with a few random restarts against local minima.
"""

from __future__ import annotations

from typing import Iterable

import numpy as np
import torch
from scipy.optimize import least_squares

from perfcap.anim.skeleton import Skeleton, fk
from perfcap.body.frame import TORSO_MARKERS, kabsch
from perfcap.body.layout import Layout
from perfcap.body.refine import solved_joints
from perfcap.body.synth import lbs
from perfcap.errors import PerfcapError

try:  # the lead's pipeline module; until it lands the baseline defines the same dataclass
    from perfcap.body.solve import Solution
except ImportError:  # pragma: no cover - only while solve.py does not exist
    from dataclasses import dataclass

    @dataclass
    class Solution:  # type: ignore[no-redef]
        skeleton: Skeleton  # the solved actor's skeleton (bone lengths fixed over the take)
        global_rot: np.ndarray  # [F, J, 3, 3]
        global_pos: np.ndarray  # [F, J, 3] cm
        local_rot: np.ndarray  # [F, J, 3, 3]
        root_pos: np.ndarray  # [F, 3] cm, the root joint's local position channels
        rate_hz: float
        inliers: np.ndarray | None = None  # [F, M] markers the solve used


def root_joint_of(skeleton: Skeleton) -> int:
    """The top-most moving joint: walks down static, zero-offset single-child joints from joint 0
    (the Bandai ``joint_Root`` above ``Hips``). Joints above it stay at identity and their offsets."""
    j = 0
    while np.allclose(skeleton.offsets[j], 0.0) and len(skeleton.children(j)) == 1:
        j = skeleton.children(j)[0]
    return j


def _skew(v: np.ndarray) -> np.ndarray:
    """``[..., 3]`` to cross-product matrices ``[..., 3, 3]``."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = np.zeros_like(x)
    return np.stack([o, -z, y, z, o, -x, -y, x, o], axis=-1).reshape(v.shape + (3,))


def _exp_and_right_jacobian(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation vectors ``[S, 3]`` (rad) to matrices ``exp([theta]x)`` ``[S, 3, 3]`` and the right
    Jacobians ``J_r(theta)`` ``[S, 3, 3]`` (``exp(theta + d) ~ exp(theta) exp(J_r d)``)."""
    a = np.linalg.norm(theta, axis=-1)[:, None, None]
    k = _skew(theta)
    k2 = k @ k
    small = a < 1e-6
    a_safe = np.where(small, 1.0, a)
    s1 = np.where(small, 1.0, np.sin(a_safe) / a_safe)
    c1 = np.where(small, 0.5, (1.0 - np.cos(a_safe)) / a_safe**2)
    s3 = np.where(small, 1.0 / 6.0, (a_safe - np.sin(a_safe)) / a_safe**3)
    eye = np.eye(3)
    return eye + s1 * k + c1 * k2, eye - c1 * k + s3 * k2


class _FrameProblem:
    """Residuals and analytic Jacobian of one frame, with the FK of the last evaluated point cached."""

    def __init__(self, skel: Skeleton, layout: Layout, config: np.ndarray, root: int, solved: np.ndarray,
                 ancestors: np.ndarray, damping_rot: float, damping_root: float):
        self.parents = skel.parents
        self.offsets = skel.offsets
        self.joints = layout.joints  # [M, K]
        self.weights = layout.weights  # [M, K]
        self.config = config  # [M, K, 3]
        self.root = root
        self.solved = solved  # [S] joint indices with rotation parameters
        self.anc = ancestors  # [J, S] float: solved joint s is an ancestor-or-self of joint j
        self.d_rot, self.d_root = damping_rot, damping_root
        self._key: bytes | None = None

    def start(self, warm_rot: np.ndarray, warm_root: np.ndarray, vis: np.ndarray, target: np.ndarray) -> None:
        """Set the warm start (local rotations ``[J, 3, 3]``, root position ``[3]`` cm) and the visible
        markers ``vis [M]`` bool with their positions ``target [V, 3]`` cm."""
        self.warm_rot, self.warm_root = warm_rot, warm_root
        self.vis = np.nonzero(vis)[0]
        self.target = target
        self._key = None

    def pose(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Parameters ``[3 + 3S]`` to (local rot ``[J,3,3]``, local pos ``[J,3]``, global rot, global pos)."""
        key = x.tobytes()
        if key != self._key:
            theta = x[3:].reshape(-1, 3)
            e, jr = _exp_and_right_jacobian(theta)
            l_rot = self.warm_rot.copy()
            l_rot[self.solved] = self.warm_rot[self.solved] @ e
            l_pos = self.offsets.copy()
            l_pos[self.root] = self.warm_root + x[:3]
            g_rot, g_pos = fk(l_rot, l_pos, self.parents)
            self._cache = (l_rot, l_pos, g_rot, g_pos, jr)
            self._key = key
        return self._cache[:4]

    def _points(self, g_rot: np.ndarray, g_pos: np.ndarray) -> np.ndarray:
        """Influence points ``y_mk = G_j o_mk + p_j`` ``[V, K, 3]`` of the visible markers."""
        j = self.joints[self.vis]
        return (g_rot[j] @ self.config[self.vis][..., None])[..., 0] + g_pos[j]

    def residuals(self, x: np.ndarray) -> np.ndarray:
        _, _, g_rot, g_pos = self.pose(x)
        y = self._points(g_rot, g_pos)
        markers = (self.weights[self.vis][..., None] * y).sum(1)
        return np.concatenate([(markers - self.target).ravel(), self.d_root * x[:3], self.d_rot * x[3:]])

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        _, _, g_rot, g_pos = self.pose(x)
        jr = self._cache[4]
        y = self._points(g_rot, g_pos)  # [V, K, 3]
        v, s = len(self.vis), len(self.solved)
        b = np.swapaxes(g_rot[self.solved] @ jr, -1, -2)  # [S, 3(c), 3(xyz)]: columns of G_s J_r
        d = y[:, :, None, :] - g_pos[self.solved][None, None]  # [V, K, S, 3]
        cr = np.cross(b[None, None], d[:, :, :, None, :])  # [V, K, S, c, xyz]
        wa = self.weights[self.vis][..., None] * self.anc[self.joints[self.vis]]  # [V, K, S]
        j_rot = np.einsum("vks,vkscx->vxsc", wa, cr).reshape(3 * v, 3 * s)
        parent = self.parents[self.root]
        g_par = g_rot[parent] if parent >= 0 else np.eye(3)
        j_root = np.broadcast_to(g_par, (v, 3, 3)).reshape(3 * v, 3)
        n = 3 + 3 * s
        jac = np.zeros((3 * v + n, n))
        jac[: 3 * v, :3] = j_root
        jac[: 3 * v, 3:] = j_rot
        jac[3 * v:3 * v + 3, :3] = self.d_root * np.eye(3)
        jac[3 * v + 3:, 3:] = self.d_rot * np.eye(3 * s)
        return jac


def _robust_kabsch(source: np.ndarray, target: np.ndarray, tol_cm: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
    """Rigid fit ``target ~ R source + t`` of points ``[N, 3]`` (N >= 3) by Kabsch
    (:func:`perfcap.body.frame.kabsch`), dropping the worst-fitting point while its residual exceeds
    ``tol_cm`` and more than 3 remain (the rest pose only approximates the torso's shape, and a marker of
    the first frame may be shifted). Returns ``R [3, 3]``, ``t [3]`` (cm)."""
    keep = np.ones(len(source), dtype=bool)
    while True:
        rot, t = kabsch(torch.as_tensor(source[keep]), torch.as_tensor(target[keep]),
                        torch.ones(int(keep.sum()), dtype=torch.float64))
        rot, t = rot.numpy(), t.numpy()
        res = np.linalg.norm(source @ rot.T + t - target, axis=-1)
        res[~keep] = -1.0
        worst = int(np.argmax(res))
        if res[worst] <= tol_cm or keep.sum() <= 3:
            return rot, t
        keep[worst] = False


def _initial_root(skel: Skeleton, layout: Layout, config: np.ndarray, root: int, frame: np.ndarray,
                  vis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Root local rotation ``[3, 3]`` and position ``[3]`` (cm) by a rigid Kabsch fit of the torso markers
    (all markers where fewer than 3 torso markers are visible) to their rest-pose positions."""
    j = skel.num_joints
    rest_rot = np.broadcast_to(np.eye(3), (j, 3, 3)).copy()
    rest_pos = skel.offsets.copy()
    rest_pos[root] = 0.0
    g_rot, g_pos = fk(rest_rot, rest_pos, skel.parents)
    rest_markers = lbs(g_rot, g_pos, layout.joints, layout.weights, config)  # root at the origin
    torso = np.array([layout.names.index(n) for n in TORSO_MARKERS if n in layout.names], dtype=np.int64)
    use = torso if vis[torso].sum() >= 3 else np.arange(layout.num_markers)
    use = use[vis[use]]
    if len(use) >= 3:
        rot, t = _robust_kabsch(rest_markers[use], frame[use])
    else:  # too few markers for a rigid fit: translate the rest pose onto their centroid
        rot = np.eye(3)
        t = frame[vis].mean(0) - rest_markers[vis].mean(0) if vis.any() else np.zeros(3)
    # The root's parent chain is static (identity rotations); express the fit in the parent's frame.
    parent = skel.parents[root]
    p_rot = g_rot[parent] if parent >= 0 else np.eye(3)
    p_pos = g_pos[parent] if parent >= 0 else np.zeros(3)
    return p_rot.T @ rot, p_rot.T @ (t - p_pos)


def _random_rotvec(rng: np.random.Generator, n: int) -> np.ndarray:
    """``[n, 3]`` rotation vectors of uniformly random direction and angle in ``[0, pi]`` rad."""
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    return axis * rng.uniform(0.0, np.pi, (n, 1))


def _limb(parents: np.ndarray, root: int, joint: int) -> list[int]:
    """``joint`` and its ancestors up to, not including, the nearest branching joint (more than one child)
    or ``root``: ``UpperArm_L`` gives ``[UpperArm_L, Shoulder_L]`` (the chest branches)."""
    n_children = np.bincount(parents[parents >= 0], minlength=len(parents))
    if joint == root:
        return []
    out = [joint]
    j = parents[joint]
    while j >= 0 and j != root and n_children[j] == 1:
        out.append(int(j))
        j = parents[j]
    return out


def _first_frame(problem: _FrameProblem, rest_rot: np.ndarray, root_pos: np.ndarray, vis: np.ndarray,
                 target: np.ndarray, restarts: int, rng: np.random.Generator, bad_cm: float = 0.3,
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Fit the first solved frame from the rest pose (root placed rigidly), then up to ``restarts``
    restarts against local minima (a limb bent or twisted the wrong way), two targeted for one global:

    - *targeted*: from the best fit so far, uniformly random rotations on the limb (:func:`_limb`) that
      carries the worst-fitting marker (limbs are nearly independent, so one limb at a time; the Bandai rest
      pose is far from any real pose at the shoulders: local minima there are more than a small turn away);
    - *global*: from the rest pose, ``N(0, 0.6 rad)`` on every non-root joint.

    The fit of lowest marker cost is re-linearized twice so the damping toward its start fades. Restarts
    stop once every marker fits within ``bad_cm``."""
    n_par = 3 + 3 * len(problem.solved)
    n_vis = 3 * int(vis.sum())
    vis_idx = np.nonzero(vis)[0]
    not_root = problem.solved != problem.root

    def fit(rot: np.ndarray, pos: np.ndarray, x: np.ndarray, passes: int
            ) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        for _ in range(passes):
            problem.start(rot, pos, vis, target)
            res = least_squares(problem.residuals, x, jac=problem.jacobian, method="lm", max_nfev=100,
                                xtol=1e-8, ftol=1e-8, x_scale="jac")
            l_rot, l_pos, _, _ = problem.pose(res.x)
            rot, pos = l_rot.copy(), l_pos[problem.root].copy()
            x = np.zeros(n_par)
        per_marker = np.linalg.norm(res.fun[:n_vis].reshape(-1, 3), axis=-1)
        return float(np.sum(per_marker**2)), rot, pos, per_marker

    best = fit(rest_rot, root_pos, np.zeros(n_par), 1)
    for i in range(restarts):
        if best[3].max() < bad_cm:  # every marker fits: no local minimum to escape
            break
        x = np.zeros(n_par)
        worst = vis_idx[int(np.argmax(best[3]))]
        limb = _limb(problem.parents, problem.root, int(problem.joints[worst, np.argmax(problem.weights[worst])]))
        chain = np.isin(problem.solved, limb)
        if i % 3 != 2 and chain.any():
            x[3:] = (_random_rotvec(rng, len(chain)) * chain[:, None]).ravel()
            cand = fit(best[1], best[2], x, 1)
        else:
            x[3:] = (rng.normal(0.0, 0.6, (len(chain), 3)) * not_root[:, None]).ravel()
            cand = fit(rest_rot, root_pos, x, 1)
        if cand[0] < best[0]:
            best = cand
    return fit(best[1], best[2], np.zeros(n_par), 2)[1:3]


def solve_baseline(
    skeleton: Skeleton,
    layout: Layout,
    positions: np.ndarray,
    missing: np.ndarray,
    rate_hz: float,
    config: np.ndarray | None = None,
    progress: bool = False,
    damping_cm_per_rad: float = 0.5,
    damping_root: float = 0.01,
    max_nfev: int = 10,
    restarts: int = 16,
) -> Solution:
    """Solve a marker take frame by frame by nonlinear least squares (see the module docstring).

    ``skeleton``: the actor's skeleton (bone lengths fixed); ``layout``: the marker layout (joint names
    are remapped to the skeleton's); ``positions``: ``[F, M, 3]`` cm in the layout's marker order (values
    of missing markers are ignored, NaN allowed there); ``missing``: ``[F, M]`` bool; ``rate_hz``: frame
    rate; ``restarts``: random restarts of the first frame's fit (it starts from the rest pose, far from
    the take's, and plain least squares has local minima such as a limb bent the wrong way); ``config``: ``[M, K, 3]`` marker offsets (cm), default the layout's mean. ``damping_*``: residual
    weight of the change from the previous frame (cm per rad of joint rotation, cm per cm of root motion).
    Returns a :class:`Solution` on ``skeleton`` (``inliers``: the visible markers, all of which it used).
    """
    positions = np.asarray(positions, dtype=np.float64)
    missing = np.asarray(missing, dtype=bool)
    if positions.ndim != 3 or positions.shape[2] != 3 or positions.shape[1] != layout.num_markers:
        raise PerfcapError(f"marker positions must be [frames, {layout.num_markers}, 3], got {positions.shape}")
    if missing.shape != positions.shape[:2]:
        raise PerfcapError(f"missing mask must be {positions.shape[:2]}, got {missing.shape}")
    missing = missing | ~np.isfinite(positions).all(-1)
    layout = layout.for_skeleton(skeleton.names)
    config = layout.offsets if config is None else np.asarray(config, dtype=np.float64)
    if config.shape != layout.offsets.shape:
        raise PerfcapError(f"marker config must be {layout.offsets.shape}, got {config.shape}")
    n_frames, n_joints = positions.shape[0], skeleton.num_joints
    root = root_joint_of(skeleton)

    # Joints with rotation parameters: every ancestor-or-self (at or below the root) of a marker's joint.
    solved, anc = solved_joints(skeleton, layout, root)
    problem = _FrameProblem(skeleton, layout, config, root, solved, anc.astype(np.float64),
                            damping_cm_per_rad, damping_root)

    local_rot = np.broadcast_to(np.eye(3), (n_frames, n_joints, 3, 3)).copy()
    root_pos = np.zeros((n_frames, 3))
    warm_rot = np.broadcast_to(np.eye(3), (n_joints, 3, 3)).copy()
    warm_root = np.zeros(3)
    started = False
    x0 = np.zeros(3 + 3 * len(solved))
    frames: Iterable[int] = range(n_frames)
    if progress:
        from tqdm import tqdm
        frames = tqdm(frames, desc="baseline", unit="frame", dynamic_ncols=True)
    rng = np.random.default_rng(0)
    for f in frames:
        vis = ~missing[f]
        if not started and vis.sum() >= 3:
            warm_rot[root], warm_root = _initial_root(skeleton, layout, config, root, positions[f], vis)
            warm_rot, warm_root = _first_frame(problem, warm_rot, warm_root, vis, positions[f, vis], restarts, rng)
            started = True
        elif started and vis.any():
            problem.start(warm_rot, warm_root, vis, positions[f, vis])
            res = least_squares(problem.residuals, x0, jac=problem.jacobian, method="lm", max_nfev=max_nfev,
                                xtol=1e-6, ftol=1e-6, x_scale="jac")
            l_rot, l_pos, _, _ = problem.pose(res.x)
            warm_rot, warm_root = l_rot.copy(), l_pos[root].copy()
        local_rot[f] = warm_rot
        root_pos[f] = warm_root
    local_pos = np.broadcast_to(skeleton.offsets, (n_frames, n_joints, 3)).copy()
    local_pos[:, root] = root_pos
    global_rot, global_pos = fk(local_rot, local_pos, skeleton.parents)
    return Solution(skeleton=skeleton, global_rot=global_rot, global_pos=global_pos, local_rot=local_rot,
                    root_pos=root_pos, rate_hz=float(rate_hz), inliers=~missing)
