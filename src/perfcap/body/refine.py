"""The marker fit after the network: the last centimetres, by batched Levenberg-Marquardt.

The network sees through noise and fills in what is occluded, but it cannot see this actor's exact
proportions and marker placement. :func:`refine_pose` fits small corrections of its pose to the inlier
markers, per frame and for all frames at once, staying near the network where the markers say nothing;
:func:`twist_restarts` retries that fit from other forearm rolls where the hand's markers stay off.

Per frame the cost is ``sum_m huber(|LBS(pose)_m - x_m|) + prior_rot |theta|^2 + prior_pos |t|^2`` over
rotation vectors ``theta_j`` (rad) on the right of the network's local rotations,
``R_j = N_j exp([theta_j]x)``, and a root translation correction ``t`` (cm). It is minimized by
Levenberg-Marquardt with iteratively reweighted least squares for the Huber loss, using the analytic
Jacobian: a right perturbation ``exp(eps)`` of joint ``j`` moves a point ``y`` of its subtree by
``(G_j eps) x (y - p_j)``, and ``eps = J_r(theta) dtheta`` with ``J_r`` the right Jacobian of SO(3)
(the same derivation as the baseline's, :mod:`perfcap.body.baseline`, batched over frames in torch;
:func:`perfcap.anim.rotations.rotvec_exp_and_right_jacobian_torch` for both).
Each frame is its own ``3 + 3S``-parameter problem (``S`` joints with markers below them), so the
normal equations are a batch of small solves; a few iterations converge where first-order steps
need hundreds.
"""

from __future__ import annotations

import numpy as np
import torch

from perfcap.anim import rotations as R
from perfcap.anim.filters import interp_frames, running, savgol
from perfcap.anim.skeleton import Skeleton, fk, local_positions
from perfcap.body.layout import Layout


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Cross product over the last axis with broadcasting (``torch.linalg.cross`` is several times
    slower on these many small vectors)."""
    a0, a1, a2 = a.unbind(-1)
    b0, b1, b2 = b.unbind(-1)
    return torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], dim=-1)


def solved_joints(skel: Skeleton, layout: Layout, root_joint: int) -> tuple[np.ndarray, np.ndarray]:
    """Joints that get a rotation correction: every ancestor-or-self, at or below ``root_joint``, of a
    joint that carries a marker. Returns their indices ``[S]`` and ``anc [J, S]`` bool (solved joint
    ``s`` is an ancestor-or-self of joint ``j``)."""
    n = skel.num_joints
    anc = np.zeros((n, n), dtype=bool)
    for a in range(n):
        anc[skel.descendants(a), a] = True
    used = np.unique(layout.joints[layout.weights > 0])
    solved = np.array([a for a in range(n) if anc[used, a].any() and anc[a, root_joint]], dtype=np.int64)
    return solved, anc[:, solved]


def refine_pose(skel: Skeleton, layout: Layout, config: np.ndarray, local_rot: np.ndarray, root_pos: np.ndarray,
                positions: np.ndarray, inliers: np.ndarray, root_joint: int, iters: int = 4,
                prior_rot: float = 1.0, prior_pos: float = 0.5, huber_cm: float = 2.0,
                smooth_frames: int = 9, step: int = 1, ref_frames: int = 7, jump_deg: float = 10.0,
                block: int = 1024, frames: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Fit the network's pose to the inlier markers (module docstring), staying near it where markers
    say nothing.

    ``inliers`` may be weights in [0, 1] (a filled gap counts less than a seen marker). No marker is
    gated on its distance from the network's pose: shifted markers are gone by then (temporal and
    pairwise outlier removal), the Huber loss bounds what a remaining one can pull, and where the
    network is wrong by a half turn the markers far from it are exactly the ones to follow.

    The corrections are smoothed over ``smooth_frames`` (Savitzky-Golay) so the fit adds no jitter;
    because they are that smooth, they are fitted on every ``step``-th frame only (and the last) and
    interpolated in between: a 120 Hz take fitted at 30 Hz costs a quarter. ``iters``
    Levenberg-Marquardt iterations, on blocks of ``block`` frames (memory). A fit frame whose correction
    of any joint differs by more than ``jump_deg`` from the median of the ``ref_frames`` fit frames
    around it is fitted again, its prior centred on that median. ``frames [F]`` bool: fit only there
    (elsewhere the result is not meaningful).

    ``local_rot [F, J, 3, 3]``, ``root_pos [F, 3]`` cm, ``positions [F, M, 3]`` cm, ``inliers [F, M]``.
    Returns the corrected (local_rot, root_pos).
    """
    n = local_rot.shape[0]
    fit = np.unique(np.r_[np.arange(0, n, max(1, step)), n - 1])  # the frames the corrections are fitted on
    if frames is not None:
        fit = fit[np.asarray(frames, bool)[fit]]
        if len(fit) == 0:
            return np.asarray(local_rot, dtype=np.float64).copy(), np.asarray(root_pos, dtype=np.float64).copy()
    solved, anc = solved_joints(skel, layout, root_joint)
    s = len(solved)
    m = layout.num_markers
    dt = torch.float32
    r0 = torch.as_tensor(local_rot[fit], dtype=dt)
    p0 = torch.as_tensor(root_pos[fit], dtype=dt)
    target = torch.as_tensor(positions[fit], dtype=dt)
    mask = torch.as_tensor(inliers[fit], dtype=dt)
    offsets = torch.as_tensor(skel.offsets, dtype=dt)
    w = torch.as_tensor(layout.weights, dtype=dt)  # [M, K]
    cfg = torch.as_tensor(config, dtype=dt)  # [M, K, 3]
    joints = torch.as_tensor(layout.joints)
    wa = w[..., None] * torch.as_tensor(anc[layout.joints], dtype=dt)  # [M, K, S]
    w_sum = wa.sum(1)  # [M, S]
    # Only (marker, joint) pairs where the joint moves the marker have Jacobian entries: about a quarter.
    pair_m, pair_s = torch.nonzero(w_sum > 0, as_tuple=True)
    wa_pair = wa[pair_m, :, pair_s]  # [P, K]
    # where each pair's 3x3 block of rotation entries sits in a frame's flattened Jacobian [3M, 3 + 3S]
    xyz, col = torch.meshgrid(torch.arange(3), torch.arange(3), indexing="ij")
    at_pair = (((3 * pair_m[:, None, None] + xyz) * (3 + 3 * s)) + 3 + 3 * pair_s[:, None, None] + col).reshape(-1)
    solved_t = torch.as_tensor(solved)
    parent = int(skel.parents[root_joint])
    prior = torch.cat([torch.full((3,), prior_pos), torch.full((3 * s,), prior_rot)]).to(dt)  # [P]

    def pose(theta: torch.Tensor, t: torch.Tensor, rot0: torch.Tensor, pos0: torch.Tensor):
        e, jr = R.rotvec_exp_and_right_jacobian_torch(theta)
        rot = rot0.clone()
        rot[:, solved_t] = rot0[:, solved_t] @ e
        lp = offsets.expand(rot.shape[0], -1, -1).clone()
        lp[:, root_joint] = pos0 + t
        g_rot, g_pos = fk(rot, lp, skel.parents)
        y = (g_rot[:, joints] @ cfg[..., None])[..., 0] + g_pos[:, joints]  # [f, M, K, 3] influence points
        return g_rot, g_pos, y, (w[..., None] * y).sum(-2), jr

    def robust(res: torch.Tensor) -> torch.Tensor:
        return torch.where(res < huber_cm, 0.5 * res ** 2, huber_cm * (res - 0.5 * huber_cm))

    def cost(x, theta, t, tgt, msk, theta_c, t_c):  # [f]
        data = (robust((x - tgt).norm(dim=-1)) * msk).sum(-1)
        return data + prior_rot * ((theta - theta_c) ** 2).sum((-1, -2)) + prior_pos * ((t - t_c) ** 2).sum(-1)

    with torch.no_grad():
        def lm(rows: torch.Tensor, theta: torch.Tensor, t: torch.Tensor):
            """Levenberg-Marquardt on fit frames ``rows``, from and with the prior centred on
            ``theta [f, S, 3]``, ``t [f, 3]``; returns them fitted."""
            rot0, pos0, tgt, msk = r0[rows], p0[rows], target[rows], mask[rows]
            f = rot0.shape[0]
            centre = torch.cat([t, theta.reshape(f, -1)], dim=-1)
            theta_c, t_c = theta, t
            lam = torch.full((f, 1), 1e-2, dtype=dt)
            g_rot, g_pos, y, x, jr = pose(theta, t, rot0, pos0)
            c = cost(x, theta, t, tgt, msk, theta_c, t_c)
            # Jacobian [f, 3M, 3 + 3S]: root translation (through the root's parent), then rotations. One
            # buffer for all iterations: each rewrites the same entries, the rest stay 0 (a fresh 30 MB
            # of zeros per iteration cost as much as the product below).
            jac = torch.zeros(f, 3 * m, 3 + 3 * s, dtype=dt)
            wj = torch.empty_like(jac)
            for _ in range(iters):
                r = x - tgt  # [f, M, 3]
                res = r.norm(dim=-1)
                irls = msk * torch.where(res < huber_cm, torch.ones_like(res), huber_cm / res.clamp_min(1e-9))
                b = (g_rot[:, solved_t] @ jr).transpose(-1, -2)  # [f, S, 3 (column), 3]
                ybar = (torch.einsum("pk,fpkx->fpx", wa_pair, y[:, pair_m])
                        - w_sum[pair_m, pair_s][None, :, None] * g_pos[:, solved_t[pair_s]])  # [f, P, 3]
                g_par = g_rot[:, parent] if parent >= 0 else torch.eye(3, dtype=dt).expand(f, 3, 3)
                jac[:, :, :3] = g_par[:, None].expand(-1, m, -1, -1).reshape(f, 3 * m, 3)
                j_pair = _cross(b[:, pair_s], ybar[:, :, None, :]).transpose(-1, -2)  # [f, P, 3 (xyz), 3 (column)]
                jac.view(f, -1).index_copy_(1, at_pair, j_pair.reshape(f, -1))
                torch.mul(jac, irls.repeat_interleave(3, dim=1)[..., None], out=wj)
                params = torch.cat([t, theta.reshape(f, -1)], dim=-1)
                h = jac.transpose(1, 2) @ wj
                h.diagonal(dim1=1, dim2=2).add_(2.0 * prior)  # in place: no [f, P, P] diagonal matrices
                g = (wj.transpose(1, 2) @ r.reshape(f, -1, 1))[..., 0] + 2.0 * prior * (params - centre)
                # Positive definite, and the prior bounds its conditioning: a float32 solve suffices (a
                # frame where it still fails takes no step and is damped harder). LU, not Cholesky: on these
                # batches of small matrices torch's batched LU solve is the faster of the two.
                diag = h.diagonal(dim1=1, dim2=2)
                diag.add_(lam * diag)  # Marquardt's damping: lam x the diagonal
                step_, info = torch.linalg.solve_ex(h, -g)
                step_ = torch.where((info == 0)[:, None] & torch.isfinite(step_), step_, torch.zeros_like(step_))
                t_new, theta_new = t + step_[:, :3], theta + step_[:, 3:].reshape(f, s, 3)
                cand = pose(theta_new, t_new, rot0, pos0)
                c_new = cost(cand[3], theta_new, t_new, tgt, msk, theta_c, t_c)
                ok = c_new < c
                theta = torch.where(ok[:, None, None], theta_new, theta)
                t = torch.where(ok[:, None], t_new, t)
                g_rot, g_pos, y, x, jr = (torch.where(ok.view(-1, *[1] * (a.dim() - 1)), a, b_)
                                          for a, b_ in zip(cand, (g_rot, g_pos, y, x, jr)))
                c = torch.where(ok, c_new, c)
                lam = torch.where(ok[:, None], lam / 3.0, lam * 4.0).clamp(1e-6, 1e6)
            return theta, t

        nf = len(fit)
        theta_all, t_all = torch.zeros(nf, s, 3, dtype=dt), torch.zeros(nf, 3, dtype=dt)
        for b0 in range(0, nf, block):
            rows = torch.arange(b0, min(nf, b0 + block))
            theta_all[rows], t_all[rows] = lm(rows, theta_all[rows], t_all[rows])
        # Where a frame's correction jumps away from its neighbours', that frame's markers leave the
        # pose ambiguous (a hand with two markers left, fitted from a network pose turned half round):
        # fit it again with the prior centred on the neighbours' median correction instead of on the
        # network, so time decides what this frame's markers cannot.
        if nf >= 3 and ref_frames > 1:
            theta_ref = torch.as_tensor(running(theta_all.numpy(), ref_frames, "median"))
            t_ref = torch.as_tensor(running(t_all.numpy(), ref_frames, "median"))
            jump = (theta_all - theta_ref).norm(dim=-1).amax(-1)  # [nf] rad
            bad = torch.nonzero(jump > np.radians(jump_deg))[:, 0]
            for b0 in range(0, len(bad), block):
                rows = bad[b0:b0 + block]
                theta_all[rows], t_all[rows] = lm(rows, theta_ref[rows].clone(), t_ref[rows].clone())
        every = np.arange(n)
        theta_f = interp_frames(savgol(theta_all.numpy(), smooth_frames, 2), fit, every)
        t_f = interp_frames(savgol(t_all.numpy(), smooth_frames, 2), fit, every)
        e, _ = R.rotvec_exp_and_right_jacobian_torch(torch.as_tensor(theta_f, dtype=torch.float64))
        rot = np.asarray(local_rot, dtype=np.float64).copy()
        rot[:, solved] = rot[:, solved] @ e.numpy()
        return rot, root_pos + t_f


# Bones whose length the markers measure well: a limb segment with markers near both of its joints.
# The spine's and neck's lengths trade off against the torso markers' offsets, so those stay as solved.
LIMB_BONES = ("LowerArm_L", "Hand_L", "LowerArm_R", "Hand_R", "LowerLeg_L", "Foot_L", "LowerLeg_R", "Foot_R")


def calibrate_bones(skel: Skeleton, layout: Layout, config: np.ndarray, local_rot: np.ndarray,
                    root_pos: np.ndarray, positions: np.ndarray, inliers: np.ndarray, root_joint: int,
                    bones: tuple[str, ...] = LIMB_BONES, max_res_cm: float = 5.0, ridge: float = 10.0,
                    max_change: float = 0.2) -> Skeleton:
    """This actor's limb lengths, measured from the markers given a fitted pose.

    With the global rotations fixed, every marker is linear in the bone lengths (``p_j = p_root +
    sum_a L_a G_parent(a) u_a`` over the bones ``a`` above joint ``j``, ``u_a`` the bone's direction),
    so the lengths of ``bones`` (named by their child joint) that best explain the inlier markers over
    all frames are one small least-squares problem; a free translation per frame is taken out by centring
    each frame. The network's median bone lengths (:func:`perfcap.body.solve.actor_skeleton`) lean to
    the database's: centimetres short on an actor with long forearms, and a fit with a short forearm
    turns the hand to reach its markers. Markers off by more than ``max_res_cm`` are left out; ``ridge``
    (cm^2 of squared residual per cm^2 of change) keeps what the markers barely see; no bone changes by
    more than ``max_change`` of its length. ``local_rot [F, J, 3, 3]``, ``root_pos [F, 3]`` cm,
    ``positions [F, M, 3]`` cm, ``inliers [F, M]`` (bool or weights). Returns the skeleton with them.
    """
    from perfcap.body.synth import lbs_layout

    pick = np.array([skel.names.index(b) for b in bones if b in skel.names], dtype=np.int64)
    length0 = np.linalg.norm(skel.offsets[pick], axis=-1)
    pick, length0 = pick[length0 > 1e-6], length0[length0 > 1e-6]
    if len(pick) == 0:
        return skel
    g_rot, g_pos = fk(local_rot, local_positions(skel.offsets, root_pos, root_joint), skel.parents)
    r = positions - lbs_layout(g_rot, g_pos, layout, config)  # [F, M, 3]
    use = np.asarray(inliers, np.float64) * (np.linalg.norm(r, axis=-1) < max_res_cm)
    below = np.zeros((skel.num_joints, len(pick)))  # [J, B]: joint j moves with bone b's length
    for i, b in enumerate(pick):
        below[skel.descendants(b), i] = 1.0
    u = skel.offsets[pick] / length0[:, None]  # [B, 3]
    dirs = np.einsum("fbxy,by->fbx", g_rot[:, skel.parents[pick]], u)  # [F, B, 3]
    w_below = (layout.weights[..., None] * below[layout.joints]).sum(1)  # [M, B]
    a = w_below[None, :, :, None] * dirs[:, None]  # [F, M, B, 3]: d marker / d length
    n = np.maximum(use.sum(1), 1e-9)[:, None, None]
    a_c = a - (use[..., None, None] * a).sum(1, keepdims=True) / n[..., None]
    r_c = r - (use[..., None] * r).sum(1, keepdims=True) / n
    ata = np.einsum("fmbx,fm,fmcx->bc", a_c, use, a_c) + ridge * np.eye(len(pick))
    atb = np.einsum("fmbx,fm,fmx->b", a_c, use, r_c)
    delta = np.clip(np.linalg.solve(ata, atb), -max_change * length0, max_change * length0)
    offsets = skel.offsets.copy()
    offsets[pick] = u * (length0 + delta)[:, None]
    return Skeleton(list(skel.names), skel.parents.copy(), offsets, dict(skel.end_sites))


# Joints whose roll about their own bone the markers pin down only through the segment below (the
# forearm: its one marker sits near the bone line, the wrist bar is on the hand). The network can get
# that roll wrong by a half turn on poses far from the database, and the refinement, a local fit, then
# stays in that minimum; restarts from other rolls find the fit the markers ask for.
TWIST_JOINTS = ("LowerArm_L", "LowerArm_R")


def twist_restarts(skel: Skeleton, layout: Layout, config: np.ndarray, local_rot: np.ndarray,
                   root_pos: np.ndarray, positions: np.ndarray, inliers: np.ndarray, root_joint: int,
                   trigger_cm: float = 8.0, min_fraction: float = 0.1,
                   angles_deg: tuple[float, ...] = (90.0, 180.0, 270.0), hold_frames: int = 31,
                   **refine_kw) -> tuple[np.ndarray, np.ndarray]:
    """Retry the refinement from other rolls of each :data:`TWIST_JOINTS` joint where its segment's
    markers stay off after the first fit (a mean residual above ``trigger_cm`` in at least
    ``min_fraction`` of the chunk's frames).

    ``local_rot``/``root_pos``: the result of :func:`refine_pose` (same arguments as it takes). Per frame
    the roll whose fit leaves the segment's markers closest wins; the choice is median-filtered over
    ``hold_frames`` so it switches only where a whole stretch of the take asks for it.
    Returns the chosen (local_rot, root_pos).
    """

    from perfcap.body.synth import lbs_layout

    best_rot, best_pos = local_rot.copy(), root_pos.copy()
    vis = np.asarray(inliers, bool)
    every = np.ones(len(best_rot), bool)

    def marker_error(rot, pos, rows):  # [n, M] cm over the frames ``rows``
        g_rot, g_pos = fk(rot[rows].astype(np.float32), local_positions(skel.offsets, pos[rows], root_joint)
                          .astype(np.float32), skel.parents)  # float32: a residual in cm needs no more
        return np.linalg.norm(lbs_layout(g_rot, g_pos, layout, config.astype(np.float32)) - positions[rows], axis=-1)

    def residual(err, seg, rows):  # [F] cm: the segment's mean over seen markers; inf where none or not fitted
        w = vis[rows][:, seg]
        out = np.full(len(best_rot), np.inf)
        out[rows] = np.where(w.any(1), (err[:, seg] * w).sum(1) / np.maximum(w.sum(1), 1), np.inf)
        return out

    err_now = marker_error(best_rot, best_pos, every)
    for name in TWIST_JOINTS:
        if name not in skel.names or len(skel.children(skel.names.index(name))) != 1:
            continue
        j = skel.names.index(name)
        seg = np.nonzero(np.isin(layout.primary_joint(), skel.descendants(j)[1:]))[0]
        if len(seg) == 0:
            continue
        res = [residual(err_now, seg, every)]
        seen = res[0][np.isfinite(res[0])]
        if len(seen) == 0 or np.mean(seen > trigger_cm) < min_fraction:
            continue
        # The choice is median-filtered over hold_frames, so a restart can only win where most of a
        # window is off: only those stretches (and the filter's reach around them) are fitted again.
        off = running((res[0] > trigger_cm).astype(np.float64), hold_frames, "mean") >= 0.5
        if not off.any():
            continue
        redo = running(off, 2 * hold_frames + 1, "max")
        axis = skel.offsets[skel.children(j)[0]] / np.linalg.norm(skel.offsets[skel.children(j)[0]])
        tries = [(best_rot, best_pos)]
        for a in angles_deg:
            start = best_rot.copy()
            start[:, j] = best_rot[:, j] @ R.quat_to_mat(R.quat_from_axis_angle(axis, np.radians(a)))
            tries.append(refine_pose(skel, layout, config, start, best_pos, positions, inliers, root_joint,
                                     frames=redo, **refine_kw))
            res.append(residual(marker_error(*tries[-1], redo), seg, redo))
        choice = np.argmin(np.nan_to_num(np.stack(res), posinf=1e9), axis=0)
        choice = running(choice, hold_frames, "median")
        for c in np.unique(choice):
            sel = choice == c
            best_rot[sel], best_pos[sel] = tries[c][0][sel], tries[c][1][sel]
        err_now = marker_error(best_rot, best_pos, every)
    return best_rot, best_pos
