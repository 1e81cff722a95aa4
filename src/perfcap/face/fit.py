"""The classic retargeting path: tracked iBUG-68 landmarks -> ICT-FaceKit expression weights and head pose,
by regularised least squares (no learning), to compare frame by frame with the image-to-rig CNN.

Model of one frame: the 68 landmark vertices of the ICT head (:func:`landmark_basis`),
``X = neutral + sum_k b_k identity_k + offsets + sum_j w_j expression_j`` (head frame, cm), posed and
projected with the one convention of :mod:`perfcap.face.pose` (``x_cam = FRONTAL @ R_head @ X + t``,
pinhole :class:`~perfcap.face.pose.Camera`). The cost of a frame, residuals converted from pixels to
centimetres at the head's depth (``px * z / f``: the tracker's error scales with the face, so the weights
below hold for any image size or distance)::

    E = 1/2 sum_i omega_i^2 |proj_i - obs_i|^2 (z/f)^2                   landmarks, cm^2
      + 1/2 ridge sum_j w_j^2 + l1 sum_j w_j                              pull to 0 (w >= 0: L1 is linear)
      + 1/2 temporal sum_j (w_j - w_prev_j)^2                             when frame i - 1 was found

with ``0 <= w_j <= 1`` (defaults in :class:`FitSettings`: ridge 0.002, l1 0.03, temporal 0.01). Landmark
weights ``omega``: 1, except the jaw contour 0-16, which slides over the cheek as the head turns (a
silhouette, not a fixed vertex): :data:`JAW_WEIGHT` = 0.3 (0.09 in the squared cost); a NaN point of a
found frame weighs 0. Of each :data:`EXCLUSIVE` pair (mouthLeft/Right, jawLeft/Right) one stays at 0.

Two stages per video (:func:`fit_video`):

1. shape, over ~30 frames spread through the video, alternating with those frames' pose and expression
   (their expression pull x10, so what every frame shares goes into the shape): the first ``K`` = 10
   identity PCA shapes (each one standard deviation: 0.19 cm RMS over the landmarks for the first, 0.01 to
   0.08 for the next nine; ridge 0.1) and per-landmark offsets ``[68, 3]`` (ridge 1 per cm^2, no
   similarity part). The offsets take up where the tracker's landmarks sit on this face differently from
   the ICT vertices (MediaPipe-derived labels of franck: 2.2 px median residual with identity alone, 0.7
   with offsets; without them the difference is fitted as expressions held on every frame). The ridges
   also settle the head-size / camera-distance ambiguity at a head of average size.
2. per frame, in order: Gauss-Newton on (rotation increment, translation, weights) together, each step a
   box-constrained quadratic program (:func:`box_qp`, a primal active set that starts from the weights at
   their bounds), warm-started from the previous frame; the first frame and a frame after a loss start
   from ``cv2.solvePnP`` (SQPnP) on the rigid landmarks with ``w = 0``.

Held at 0 (:data:`HELD`): the gaze controls ``eyeLook*`` (no iris point; they also move the lids and would
trade against blinks), ``cheekPuff_L/R`` (a puffed cheek moves no landmark but the lip corners, which the
mouth controls explain) and ``mouthClose`` (lips together with the jaw open: with the chin on a low-weight
contour point it trades against ``jawOpen``, which then no longer follows the lip gap). ICT has no tongue.
Blinks come from the lid points 37, 38, 40, 41 (``eyeBlink_R``) and 43, 44, 46, 47 (``eyeBlink_L``).
Known limit: the depth profile of the face trades against pitch (about 1 degree of pitch bias on the
synthetic test, none with the average head).
"""

from __future__ import annotations

import functools
import json
import time
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from perfcap.anim.filters import hold_last
from perfcap.config import shared_path
from perfcap.errors import PerfcapError
from perfcap.face.pose import FRONTAL, POSE_NAMES, Camera, head_angles

if TYPE_CHECKING:
    from perfcap.face.ict import FaceModel

N_POINTS = 68
JAW = tuple(range(17))
JAW_WEIGHT = 0.3
UNOBSERVED: tuple[str, ...] = ("cheekPuff_L", "cheekPuff_R", "eyeLookDown_L", "eyeLookDown_R", "eyeLookIn_L",
                               "eyeLookIn_R", "eyeLookOut_L", "eyeLookOut_R", "eyeLookUp_L", "eyeLookUp_R")
HELD: tuple[str, ...] = UNOBSERVED + ("mouthClose",)  # held at 0 by default (module docstring)
# opposite directions of one motion: at most one of each pair is non-zero (both at once would make a
# wider mouth or a shorter chin out of two sideways shifts)
EXCLUSIVE: tuple[tuple[str, str], ...] = (("mouthLeft", "mouthRight"), ("jawLeft", "jawRight"))
# pose initialisation: the json's rigid landmarks (jaw ends, eye corners, nose) plus the nose bridge
_PNP_EXTRA = (27, 29, 30, 33)


# ---------------------------------------------------------------- the landmark basis

@dataclass
class LandmarkBasis:
    """The 68 landmark vertices of the ICT head: ``neutral`` ``[68, 3]`` cm, ``expressions`` ``[53, 68, 3]``
    cm per unit weight (``names`` order), ``identity`` ``[K, 68, 3]`` cm per unit coefficient (each a
    standard deviation), ``rigid`` the landmark indices that no expression moves much (pose start)."""

    neutral: np.ndarray
    expressions: np.ndarray
    identity: np.ndarray
    names: list[str]
    rigid: tuple[int, ...]

    def shape(self, identity: np.ndarray | None = None) -> np.ndarray:
        """Neutral landmarks of an identity ``[K]`` -> ``[68, 3]`` cm."""
        if identity is None or len(identity) == 0:
            return self.neutral.copy()
        return self.neutral + np.tensordot(np.asarray(identity, float), self.identity[:len(identity)], 1)


@functools.lru_cache(maxsize=2)
def _ict_landmarks(k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[str, ...], tuple[int, ...]]:
    d = json.loads(shared_path("data", "face", "ict-facekit", "vertex_indices.json").read_text())
    idx = np.asarray(d["idx_to_landmark_verts"], np.int64)
    if len(idx) != N_POINTS:
        raise PerfcapError(f"vertex_indices.json: idx_to_landmark_verts has {len(idx)} vertices, not 68")
    z = np.load(shared_path("data", "face", "ict-facekit", "ict_facekit.npz"))
    neutral = z["neutral"][idx].astype(np.float64)
    expr = z["expression_deltas"][:, idx].astype(np.float64)
    ident = z["identity_deltas"][:k][:, idx].astype(np.float64) if k else np.zeros((0, N_POINTS, 3))
    rigid = tuple(sorted(set(int(i) for i in d["idx_to_rigid_landmark_idx"]) | set(_PNP_EXTRA)))
    return neutral, expr, ident, tuple(str(n) for n in z["expression_names"]), rigid


def landmark_basis(model: FaceModel | None = None, identity: int = 10) -> LandmarkBasis:
    """The landmark vertices of ``model`` (a :class:`perfcap.face.ict.FaceModel`; ``None``: read from the
    shared npz without loading the full mesh) and the first ``identity`` identity shapes (0..100).
    :class:`~perfcap.face.ict.FaceModel` keeps no identity shapes, so those always come from the npz."""
    if not 0 <= identity <= 100:
        raise PerfcapError(f"identity shapes: {identity} asked, the ICT model has 0..100")
    neutral, expr, ident, names, rigid = _ict_landmarks(int(identity))
    if model is not None:
        idx = np.asarray(json.loads(shared_path("data", "face", "ict-facekit", "vertex_indices.json")
                                    .read_text())["idx_to_landmark_verts"])
        neutral = np.asarray(model.neutral, np.float64)[idx]
        expr = np.asarray(model.deltas, np.float64)[:, idx]
        names = tuple(model.names)
    return LandmarkBasis(neutral.copy(), expr.copy(), ident.copy(), list(names), rigid)


# ---------------------------------------------------------------- settings and result

@dataclass
class FitSettings:
    """Weights of the cost (module docstring; cm^2 units, residuals in cm at the head) and iteration counts."""

    identity_k: int = 10  # identity shapes fitted (0: the average head)
    identity_frames: int = 30  # frames spread through the video for the identity
    identity_rounds: int = 8  # alternations identity <-> those frames' pose and expression
    identity_ridge: float = 0.1  # 1/2 r |b|^2
    offsets: bool = True  # fit the per-landmark offsets too
    offset_ridge: float = 1.0  # 1/2 r |c|^2, per cm^2 of offset
    identity_pull: float = 10.0  # expression ridge and l1 x this while fitting the identity
    ridge: float = 0.002  # per weight, 1/2 r w^2
    l1: float = 0.03  # per weight, l1 * w
    temporal: float = 0.01  # 1/2 t |w - w_prev|^2
    jaw_weight: float = JAW_WEIGHT
    iters: int = 3  # Gauss-Newton steps per frame (warm start)
    cold_iters: int = 10  # after a loss (and the first frame)
    min_points: int = 30  # a found frame with fewer finite landmarks is treated as lost
    hold_zero: tuple[str, ...] = HELD  # controls kept at 0
    pull: dict[str, float] = field(default_factory=dict)  # per-control factor on ridge and l1 (name -> x)


@dataclass
class FitResult:
    """Per frame: ``weights`` ``[N, 53]`` in ``names`` (ICT) order, 0..1; ``pose`` ``[N, 6]`` in
    :data:`~perfcap.face.pose.POSE_NAMES` order (deg, deg, deg, cm, cm, cm); ``found`` ``[N]`` bool;
    ``residual_px`` ``[N]`` RMS reprojection error over the finite landmarks (unweighted, jaw included);
    rows of lost frames are NaN. ``identity`` ``[K]`` the coefficients fitted for the video."""

    weights: np.ndarray
    pose: np.ndarray
    found: np.ndarray
    residual_px: np.ndarray
    identity: np.ndarray
    offsets: np.ndarray
    names: list[str]
    fps: float
    camera: Camera
    meta: dict = field(default_factory=dict)
    held: tuple[str, ...] = ()  # the controls held at 0

    def to_curves(self, lost: str = "hold"):
        """The 53 ICT weights, the 6 pose channels and ``found`` (1/0) as :class:`perfcap.anim.curves.Curves`.
        A lost frame has ``found = 0`` and, with ``lost="hold"``, the values of the last found frame before
        it (the first found one before any; 0 when none is found), because curve files hold no NaN (their
        reader refuses it); ``lost="nan"``: NaN, for use in memory."""
        from perfcap.anim.curves import Curves

        if lost not in ("hold", "nan"):
            raise PerfcapError(f"face fit curves: lost={lost!r} (hold or nan)")
        values = np.concatenate([self.weights, self.pose], axis=1)
        if lost == "hold":
            values = hold_last(values, self.found, before="first")
        values = np.concatenate([values, self.found[:, None].astype(float)], axis=1)
        meta = {"source": "perfcap.face.fit", "camera": asdict(self.camera),
                "identity": [round(float(b), 4) for b in self.identity], "held_at_zero": list(self.held),
                "lost_frames": "found = 0, " + ("values of the last found frame" if lost == "hold" else "NaN"),
                **self.meta}
        return Curves(list(self.names) + list(POSE_NAMES) + ["found"], values, self.fps, meta)


# ---------------------------------------------------------------- the solver pieces

def box_qp(h: np.ndarray, g: np.ndarray, lo: np.ndarray, hi: np.ndarray, max_iter: int = 60) -> np.ndarray:
    """``argmin 1/2 x^T h x + g^T x`` subject to ``lo <= x <= hi`` (``[n]``, ``lo <= 0 <= hi``: ``x = 0`` is
    feasible; infinite bounds allowed), ``h`` ``[n, n]`` positive definite. Primal active set: the
    variables with a zero-width side (``lo = 0`` or ``hi = 0``: a weight already at 0 or 1) start fixed,
    so a warm-started frame usually needs one or two solves."""
    n = len(g)
    x = np.zeros(n)
    free = ~((lo >= 0) | (hi <= 0))
    for _ in range(max_iter):
        f = np.flatnonzero(free)
        xs = x.copy()
        if len(f):
            b = np.flatnonzero(~free)
            rhs = -g[f] - (h[np.ix_(f, b)] @ x[b] if len(b) else 0.0)
            xs[f] = np.linalg.solve(h[np.ix_(f, f)], rhs)
        d = xs - x
        with np.errstate(divide="ignore", invalid="ignore"):
            step = np.where(d > 1e-14, (hi - x) / d, np.where(d < -1e-14, (lo - x) / d, np.inf))
        k = int(np.argmin(step))
        if step[k] < 1.0:  # walk to the first bound in the way and hold that variable there
            x = x + max(step[k], 0.0) * d
            x[k] = hi[k] if d[k] > 0 else lo[k]
            free[k] = False
            continue
        x = xs
        grad = h @ x + g
        release = ~free & (lo < hi) & (((x <= lo) & (grad < -1e-12)) | ((x >= hi) & (grad > 1e-12)))
        if not release.any():
            return x
        free |= release
    return np.clip(x, lo, hi)


def _rodrigues(v: np.ndarray) -> np.ndarray:
    """Rotation vector ``[3]`` rad -> ``[3, 3]``."""
    a = float(np.linalg.norm(v))
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    if a < 1e-12:
        return np.eye(3) + k
    return np.eye(3) + np.sin(a) / a * k + (1 - np.cos(a)) / a ** 2 * (k @ k)


def _project(x_head: np.ndarray, r_head: np.ndarray, t: np.ndarray, cam: Camera
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Head-frame points ``[68, 3]`` -> pixels ``[68, 2]``, d(pixels)/d(camera point) ``[68, 2, 3]`` and
    d(pixels)/d(head point) ``[68, 2, 3]``."""
    m = FRONTAL @ r_head
    p = x_head @ m.T + t
    iz = 1.0 / np.maximum(p[:, 2], 1e-3)
    uv = p[:, :2] * (cam.f_px * iz)[:, None] + np.array([cam.cx, cam.cy])
    d = np.zeros((len(p), 2, 3))
    d[:, 0, 0] = d[:, 1, 1] = cam.f_px * iz
    d[:, :, 2] = -cam.f_px * p[:, :2] * (iz ** 2)[:, None]
    return uv, d, d @ m


@dataclass
class _Problem:
    """What every frame shares: the (identity-shaped) basis of the fitted controls and the cost weights."""

    x0: np.ndarray  # [68, 3] neutral of the identity, cm
    b: np.ndarray  # [68, 3, A] expression deltas of the A fitted controls, cm
    ridge: np.ndarray  # [A]
    l1: np.ndarray  # [A]
    temporal: float
    omega: np.ndarray  # [68] landmark weights
    cam: Camera
    pairs: np.ndarray  # [P, 2] exclusive pairs, indices into the fitted controls


def _gn_frame(pr: _Problem, obs: np.ndarray, ok: np.ndarray, r_head: np.ndarray, t: np.ndarray,
              w: np.ndarray, w_prev: np.ndarray | None, iters: int, fit_expression: bool = True
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gauss-Newton steps on one frame: ``obs`` ``[68, 2]`` px (``ok`` ``[68]`` the finite ones), from
    ``r_head`` ``[3, 3]``, ``t`` ``[3]`` cm, ``w`` ``[A]`` -> the same three, refined."""
    a = pr.b.shape[2]
    om = pr.omega * ok
    obs = np.where(ok[:, None], obs, 0.0)
    n = 6 + (a if fit_expression else 0)
    lo, hi = np.full(n, -np.inf), np.full(n, np.inf)
    for _ in range(iters):
        x = pr.x0 + pr.b @ w
        uv, d, dm = _project(x, r_head, t, pr.cam)
        s = om * (max(t[2], 1e-3) / pr.cam.f_px)  # px -> cm at the head, times the landmark weight
        res = ((uv - obs) * s[:, None]).reshape(-1)
        jac = np.empty((N_POINTS, 2, n))
        jac[:, :, 0:3] = np.cross(x[:, None, :], dm)  # right-multiplied rotation increment, rad
        jac[:, :, 3:6] = d
        if fit_expression:
            jac[:, :, 6:] = np.einsum("ikc,icn->ikn", dm, pr.b)
        jac = (jac * s[:, None, None]).reshape(-1, n)
        h = jac.T @ jac
        g = jac.T @ res
        h[np.diag_indices(6)] += 1e-6  # keeps a frame with few points solvable
        if fit_expression:
            ia = np.arange(6, n)
            h[ia, ia] += pr.ridge
            g[6:] += pr.ridge * w + pr.l1
            if w_prev is not None:
                h[ia, ia] += pr.temporal
                g[6:] += pr.temporal * (w - w_prev)
            lo[6:], hi[6:] = -w, 1.0 - w
            _exclusive_bounds(pr.pairs, w, g[6:], lo[6:], hi[6:])
        step = box_qp(h, g, lo, hi)
        r_head = r_head @ _rodrigues(step[:3])
        t = t + step[3:6]
        if fit_expression:
            w = np.clip(w + step[6:], 0.0, 1.0)
        if np.abs(step).max() < 1e-5:
            break
    return r_head, t, w


def _exclusive_bounds(pairs: np.ndarray, w: np.ndarray, g: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
    """Step bounds (in place, ``[A]``) that keep one control of each exclusive pair at 0: the smaller one
    (may only fall); both at 0, the one the cost gradient ``g`` pulls up less."""
    for a, b in pairs:
        keep_a = w[a] > w[b] or (w[a] == w[b] and g[a] <= g[b])
        hold = b if keep_a else a
        hi[hold] = 0.0
        if w[hold] == 0.0:
            lo[hold] = 0.0


def _residual_px(pr: _Problem, obs: np.ndarray, ok: np.ndarray, r_head: np.ndarray, t: np.ndarray,
                 w: np.ndarray) -> float:
    uv, _, _ = _project(pr.x0 + pr.b @ w, r_head, t, pr.cam)
    e = ((uv - obs)[ok] ** 2).sum(1)
    return float(np.sqrt(e.mean())) if len(e) else float("nan")


def _pnp_start(pr: _Problem, obs: np.ndarray, ok: np.ndarray, rigid: tuple[int, ...]
               ) -> tuple[np.ndarray, np.ndarray]:
    """Head pose from the rigid landmarks by ``cv2.solvePnP`` (SQPnP: global, needs no start), then refined
    with all landmarks by pose-only Gauss-Newton -> ``R_head`` ``[3, 3]``, ``t`` ``[3]`` cm."""
    import cv2

    cam = pr.cam
    sel = [i for i in rigid if ok[i]]
    k = np.array([[cam.f_px, 0, cam.cx], [0, cam.f_px, cam.cy], [0, 0, 1.0]])
    r_head, t = None, None
    if len(sel) >= 4:
        good, rvec, tvec = cv2.solvePnP(pr.x0[sel].astype(np.float64), obs[sel].astype(np.float64), k, None,
                                        flags=cv2.SOLVEPNP_SQPNP)
        if good and float(tvec[2, 0]) > 0:
            r_head, t = FRONTAL @ cv2.Rodrigues(rvec)[0], tvec[:, 0].astype(float)
    if r_head is None:  # frontal, at the distance where the eye corners are as far apart as observed
        p = obs[ok]
        span = np.ptp(p, axis=0).max()
        z = cam.f_px * np.ptp(pr.x0[:, 0]) / max(span, 1.0)
        c = p.mean(0)
        r_head, t = np.eye(3), np.array([(c[0] - cam.cx) * z / cam.f_px, (c[1] - cam.cy) * z / cam.f_px, z])
    w0 = np.zeros(pr.b.shape[2])
    r_head, t, _ = _gn_frame(pr, obs, ok, r_head, t, w0, None, 6, fit_expression=False)
    return r_head, t


def _problem(basis: LandmarkBasis, identity: np.ndarray, offsets: np.ndarray, active: np.ndarray,
             st: FitSettings, cam: Camera, pull_scale: float = 1.0) -> _Problem:
    x0 = basis.shape(identity) + offsets
    b = np.ascontiguousarray(basis.expressions[active].transpose(1, 2, 0))
    pull = pull_scale * np.array([st.pull.get(basis.names[j], 1.0) for j in active])
    omega = np.ones(N_POINTS)
    omega[list(JAW)] = st.jaw_weight
    where = {basis.names[j]: i for i, j in enumerate(active)}
    pairs = [(where[left], where[right]) for left, right in EXCLUSIVE if left in where and right in where]
    pairs = np.array(pairs, int).reshape(-1, 2)
    return _Problem(x0, b, st.ridge * pull, st.l1 * pull, st.temporal, omega, cam, pairs)


# ---------------------------------------------------------------- the two stages

def _shape_only(x: np.ndarray) -> np.ndarray:
    """An orthonormal basis ``[204, 197]`` of the landmark offsets that are no similarity motion of ``x``
    ``[68, 3]`` (shift, small rotation, scale): those are the head pose's and the camera distance's, and
    free offsets would trade against them."""
    c = x - x.mean(0)
    gens = [np.tile(e, (len(x), 1)) for e in np.eye(3)] + [np.cross(e, c) for e in np.eye(3)] + [c]
    g = np.stack([v.reshape(-1) for v in gens], 1)
    u, _, _ = np.linalg.svd(g, full_matrices=True)
    return u[:, g.shape[1]:]


def _fit_identity(basis: LandmarkBasis, active: np.ndarray, st: FitSettings, cam: Camera, pts: np.ndarray,
                  ok: np.ndarray, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Identity coefficients ``[K]`` and landmark offsets ``[68, 3]`` cm fitted over ``frames`` (indices into
    ``pts`` ``[N, 68, 2]``), alternating per-frame pose + expression (shape fixed) with one ridge
    Gauss-Newton step on the shape (poses and expressions fixed)."""
    k = st.identity_k
    n_off = 3 * N_POINTS if st.offsets else 0
    b, off = np.zeros(k), np.zeros((N_POINTS, 3))
    if (k == 0 and not n_off) or len(frames) == 0:
        return b, off
    ident = basis.identity[:k].transpose(1, 2, 0)  # [68, 3, K]
    pts_i = np.arange(N_POINTS)
    q = _shape_only(basis.neutral) if n_off else np.zeros((0, 0))  # offsets = q @ z
    z = np.zeros(q.shape[1])
    state = {}
    for rnd in range(st.identity_rounds):
        # a stronger pull on these frames' expressions: what all the frames share goes into the shape,
        # only what one frame has alone into its expression (with the per-frame pull, the alternation
        # settles with a mouth wider than the model's held as a smile on every frame)
        pr = _problem(basis, b, off, active, st, cam, st.identity_pull)
        hbb, gb = np.eye(k) * st.identity_ridge, st.identity_ridge * b
        hbc, hcc = np.zeros((k, N_POINTS, 3)), np.zeros((N_POINTS, 3, 3))
        gc = np.zeros((N_POINTS, 3))
        for i in frames:
            if i not in state:
                r0, t0 = _pnp_start(pr, pts[i], ok[i], basis.rigid)
                state[i] = (r0, t0, np.zeros(len(active)))
            r_head, t, w = _gn_frame(pr, pts[i], ok[i], *state[i], None, st.cold_iters if rnd == 0 else st.iters)
            state[i] = (r_head, t, w)
            uv, _, dm = _project(pr.x0 + pr.b @ w, r_head, t, cam)
            s = pr.omega * ok[i] * (t[2] / cam.f_px)
            res = (np.where(ok[i][:, None], uv - pts[i], 0.0) * s[:, None])  # [68, 2] cm
            jb = np.einsum("ikc,icn->ikn", dm, ident) * s[:, None, None]  # [68, 2, K]
            hbb += np.einsum("ikn,ikm->nm", jb, jb)
            gb += np.einsum("ikn,ik->n", jb, res)
            if n_off:  # an offset moves its own landmark only: 3 x 3 blocks per landmark
                jc = dm * s[:, None, None]  # [68, 2, 3]
                hcc += np.einsum("ika,ikb->iab", jc, jc)
                hbc += np.einsum("ikn,ika->nia", jb, jc)
                gc += np.einsum("ika,ik->ia", jc, res)
        if n_off:
            hc = np.zeros((N_POINTS, 3, N_POINTS, 3))
            hc[pts_i, :, pts_i] = hcc
            nz = q.shape[1]
            h = np.zeros((k + nz, k + nz))
            h[:k, :k] = hbb
            h[:k, k:] = hbc.reshape(k, n_off) @ q
            h[k:, :k] = h[:k, k:].T
            h[k:, k:] = q.T @ hc.reshape(n_off, n_off) @ q + np.eye(nz) * st.offset_ridge
            gz = q.T @ gc.reshape(-1) + st.offset_ridge * z
            step = np.linalg.solve(h, np.concatenate([gb, gz]))
            b, z = b - step[:k], z - step[k:]
            off = (q @ z).reshape(N_POINTS, 3)
        else:
            b = b - np.linalg.solve(hbb, gb)
    return b, off


def _check_inputs(points: np.ndarray, found: np.ndarray, width: int, height: int, fps: float
                  ) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(points, np.float64)
    if p.ndim != 3 or p.shape[1:] != (N_POINTS, 2):
        raise PerfcapError(f"face fit: points must be [N, 68, 2] (iBUG-68 pixels), got {list(p.shape)}")
    f = np.asarray(found, bool).reshape(-1)
    if len(f) != len(p):
        raise PerfcapError(f"face fit: found has {len(f)} entries for {len(p)} frames")
    if np.isinf(p).any():
        raise PerfcapError("face fit: a landmark coordinate is infinite")
    if not (width > 0 and height > 0 and fps > 0):
        raise PerfcapError(f"face fit: image size {width}x{height} and fps {fps} must be positive")
    return p, f


def fit_video(points: np.ndarray, found: np.ndarray, width: int, height: int, fps: float,
              camera: Camera | None = None, settings: FitSettings | None = None,
              basis: LandmarkBasis | None = None) -> FitResult:
    """Fit ICT expression weights and head pose to tracked landmarks.

    ``points`` ``[N, 68, 2]`` px (iBUG-68, NaN where lost), ``found`` ``[N]``, the image size in pixels and
    the frame rate; ``camera`` defaults to :meth:`Camera.default` for the image size. Frames must be
    consecutive (the temporal prior ties frame ``i`` to ``i - 1``). Returns a :class:`FitResult`."""
    from threadpoolctl import threadpool_limits

    # the systems are 50 x 50: BLAS threads only add contention (x10 slower next to a training run)
    with threadpool_limits(1):
        return _fit_video(points, found, width, height, fps, camera, settings, basis)


def _fit_video(points: np.ndarray, found: np.ndarray, width: int, height: int, fps: float,
               camera: Camera | None, settings: FitSettings | None, basis: LandmarkBasis | None) -> FitResult:
    st = settings or FitSettings()
    pts, fnd = _check_inputs(points, found, width, height, fps)
    cam = camera or Camera.default(int(width), int(height))
    basis = basis or landmark_basis(None, st.identity_k)
    if basis.identity.shape[0] < st.identity_k:
        raise PerfcapError(f"face fit: the basis has {basis.identity.shape[0]} identity shapes, "
                           f"{st.identity_k} asked")
    n = len(pts)
    ok = np.isfinite(pts).all(2)
    fnd = fnd & (ok.sum(1) >= st.min_points)
    unknown = sorted((set(st.hold_zero) | set(st.pull)) - set(basis.names))
    if unknown:
        raise PerfcapError(f"face fit: no ICT expression named {', '.join(map(repr, unknown))}")
    active = np.array([j for j, nm in enumerate(basis.names) if nm not in st.hold_zero], int)

    t0 = time.perf_counter()
    idx = np.flatnonzero(fnd)
    sel = idx[np.unique(np.linspace(0, len(idx) - 1, min(st.identity_frames, len(idx))).round().astype(int))] \
        if len(idx) else idx
    ident, offsets = _fit_identity(basis, active, st, cam, pts, ok, sel)
    t1 = time.perf_counter()

    pr = _problem(basis, ident, offsets, active, st, cam)
    weights = np.full((n, len(basis.names)), np.nan)
    pose = np.full((n, 6), np.nan)
    rots = np.tile(np.eye(3), (n, 1, 1))
    resid = np.full(n, np.nan)
    prev = None  # (R, t, w) of frame i - 1 when it was found
    for i in range(n):
        if not fnd[i]:
            prev = None
            continue
        if prev is None:
            r_head, t = _pnp_start(pr, pts[i], ok[i], basis.rigid)
            r_head, t, w = _gn_frame(pr, pts[i], ok[i], r_head, t, np.zeros(len(active)), None, st.cold_iters)
        else:
            r_head, t, w = _gn_frame(pr, pts[i], ok[i], *prev, prev[2], st.iters)
        prev = (r_head, t, w)
        weights[i] = 0.0
        weights[i, active] = w
        rots[i] = r_head
        pose[i, 3:] = t
        resid[i] = _residual_px(pr, pts[i], ok[i], r_head, t, w)
    pose[fnd, :3] = head_angles(rots[fnd])  # once for all: per frame it cost as much as the fit
    t2 = time.perf_counter()
    meta = {"identity_s": round(t1 - t0, 3), "frames_s": round(t2 - t1, 3),
            "frames_per_s": round(int(fnd.sum()) / max(t2 - t1, 1e-9), 1), "settings": asdict(st)}
    return FitResult(weights, pose, fnd, resid, ident, offsets, list(basis.names), float(fps), cam, meta,
                     tuple(basis.names[j] for j in range(len(basis.names)) if j not in set(active.tolist())))
