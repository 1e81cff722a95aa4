#!/usr/bin/env python
"""Build the default 41-marker CMU/HDM05 layout on the Bandai skeleton from anatomical descriptions.

    .venv/bin/python scripts/make_default_layout.py [-o src/perfcap/data/layouts/cmu41_bandai.json] [--no-fit]

1. **Reference pose.** One upright frame of a Bandai take (:data:`REF_TAKE`), FK'd to global joint
   transforms. A body frame is read off it: up ``U`` = +Y, left ``L`` = the horizontal direction from
   the right hip joint to the left one, forward ``F = L x U``.
2. **Segment frames.** Bandai bones lie along each joint's local X (the right side along -X). Limb
   frames are the bone direction plus the joint's *flexion axis*, found from data: the principal axis
   of the child joint's local rotation vectors over a sample of takes (knee for thigh/shank, elbow for
   the upper arm, wrist for the forearm/hand, where the wrist flexion axis runs thumb-to-little-finger).
   It is signed toward the body's outside (``L`` on the left, ``-L`` on the right; thumb forward).
3. **Markers.** Each marker is described as an anchor point (a joint, or a point a fraction of the way
   along a bone) plus an offset in cm ``(forward, up, lateral)`` in its segment's frame (``up`` is
   proximal along a limb; ``lateral`` is toward the marker's side, or the body's left for midline
   markers), and the joints it is skinned to. Offsets in each joint's local frame are
   ``R_j^T (x - p_j)`` at the reference pose.
4. **Calibration** (skipped with ``--no-fit``): the anatomical positions are nudged (a few cm at most,
   least squares with a pull back to the description) so that the rigid-segment pair distances fall
   within the 10 % bar of both real captures (``perfcap.body.layout_check``) where both can be met,
   else within the bar of CMU 85_02; the result is checked on Bandai takes and refitted once with the
   pose-dependent pairs corrected.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from perfcap.anim.bvh import read_bvh  # noqa: E402
from perfcap.anim.skeleton import fk  # noqa: E402
from perfcap.body import layout_check as lc  # noqa: E402
from perfcap.body.layout import DEFAULT_LAYOUT, Layout, write_layout  # noqa: E402
from perfcap.config import shared_path  # noqa: E402

REF_TAKE = "data/mocap/bandai-namco/dataset-1/dataset-1_bow_normal_001.bvh.gz"
REF_FRAME = 0


@dataclass
class Spec:
    name: str
    description: str
    frame: str  # "body" or a limb frame name of LIMB_FRAMES
    anchor: tuple  # (joint,) or (joint_a, joint_b, t): a point t of the way from a to b
    offset: tuple[float, float, float]  # (forward, up, lateral) cm in the frame
    skin: tuple  # ((joint, weight), ...)


# Skinning: each marker is rigid to the bone it sits on, except that markers on a joint line (KNE on the
# knee flexion axis, ANK at the ankle, the wrist bar on the wrist flexion axis) are skinned to the distal
# joint, where they sit near its origin: a hinge moves them little either way, and they follow the joint
# when bone lengths are resampled. ELB blends the upper arm and forearm half and half (the Bandai
# forearm twist lives in the elbow joint, which would carry an elbow marker round with pronation).

# Limb frames: bone (from, to) and the joint whose flexion axis gives "lateral", per side.
LIMB_FRAMES = {
    "thigh": (("UpperLeg", "LowerLeg"), "LowerLeg"),
    "shank": (("LowerLeg", "Foot"), "LowerLeg"),
    "upperarm": (("UpperArm", "LowerArm"), "LowerArm"),
    "forearm": (("LowerArm", "Hand"), "Hand"),
}


# Fractions along thigh, shank, upper arm, forearm for THI, SHN, UPA, FRM (read off CMU 85_02:
# left thigh marker mid thigh, right one high; left shin mid shank, right one just below the knee; left
# upper-arm marker low, right one high; left forearm marker near the wrist, right one near the elbow).
ASYMMETRY = {"L": (0.5, 0.45, 0.6, 0.6), "R": (0.2, 0.2, 0.25, 0.35)}


def specs() -> list[Spec]:
    """The anatomical descriptions (cm on the Bandai actor). ``S`` is the side suffix of joints."""
    out: list[Spec] = []
    for side, S in (("L", "_L"), ("R", "_R")):
        word = "left" if side == "L" else "right"
        # The CMU/HDM05 protocol puts the thigh, shin, upper-arm and forearm markers at different
        # heights left and right (so a labeller can tell the sides apart): fractions along the bone.
        t_thi, t_shn, t_upa, t_frm = ASYMMETRY[side]
        out += [
            Spec(f"{side}FHD", f"{word} front head: headband over the temple", "body", ("Head",),
                 (9.5, 9.0, 6.5), (("Head", 1.0),)),
            Spec(f"{side}BHD", f"{word} back head: headband on the back of the skull", "body", ("Head",),
                 (-7.0, 8.0, 4.5), (("Head", 1.0),)),
            Spec(f"{side}FWT", f"{word} front waist: over the anterior superior iliac spine", "body", ("Hips",),
                 (8.0, 4.0, 10.0), (("Hips", 1.0),)),
            Spec(f"{side}BWT", f"{word} back waist: over the posterior superior iliac spine", "body", ("Hips",),
                 (-9.0, 5.0, 5.0), (("Hips", 1.0),)),
            Spec(f"{side}THI", f"{word} thigh: lateral thigh, lower half", "thigh" + S,
                 ("UpperLeg" + S, "LowerLeg" + S, t_thi), (0.0, 0.0, 7.5), (("UpperLeg" + S, 1.0),)),
            Spec(f"{side}KNE", f"{word} knee: lateral femoral epicondyle, on the flexion axis", "thigh" + S,
                 ("LowerLeg" + S,), (0.0, 1.0, 5.5), (("LowerLeg" + S, 1.0),)),
            Spec(f"{side}SHN", f"{word} shin: lateral shank, lower half", "shank" + S,
                 ("LowerLeg" + S, "Foot" + S, t_shn), (1.0, 0.0, 5.5), (("LowerLeg" + S, 1.0),)),
            Spec(f"{side}ANK", f"{word} ankle: lateral malleolus", "shank" + S, ("Foot" + S,),
                 (0.0, 0.5, 3.8), (("Foot" + S, 1.0),)),
            Spec(f"{side}HEE", f"{word} heel: back of the calcaneus, behind and below the ankle", "body",
                 ("Foot" + S,), (-7.5, -6.5, 0.0), (("Foot" + S, 1.0),)),
            Spec(f"{side}TOE", f"{word} toe: top of the forefoot over the second metatarsal head", "body",
                 ("Toes" + S,), (3.0, 2.5, 0.0), (("Foot" + S, 1.0),)),
            Spec(f"{side}MT5", f"{word} fifth metatarsal head: lateral forefoot", "body",
                 ("Toes" + S,), (-1.5, 0.5, 4.5), (("Foot" + S, 1.0),)),
            Spec(f"{side}SHO", f"{word} shoulder: top of the acromion", "body", ("UpperArm" + S,),
                 (0.0, 4.5, 1.0), (("Shoulder" + S, 1.0),)),
            Spec(f"{side}UPA", f"{word} upper arm: lateral upper arm, mid humerus", "upperarm" + S,
                 ("UpperArm" + S, "LowerArm" + S, t_upa), (-1.0, 0.0, 5.0), (("UpperArm" + S, 1.0),)),
            Spec(f"{side}ELB", f"{word} elbow: lateral humeral epicondyle, on the flexion axis", "upperarm" + S,
                 ("LowerArm" + S,), (-1.0, 0.5, 4.0), (("LowerArm" + S, 0.5), ("UpperArm" + S, 0.5))),
            Spec(f"{side}FRM", f"{word} forearm: dorsal forearm, mid radius", "forearm" + S,
                 ("LowerArm" + S, "Hand" + S, t_frm), (3.5, 0.0, 1.0), (("LowerArm" + S, 1.0),)),
            Spec(f"{side}WRA", f"{word} wrist bar, thumb side (radial styloid)", "forearm" + S, ("Hand" + S,),
                 (0.0, 0.5, 7.0), (("Hand" + S, 1.0),)),
            Spec(f"{side}WRB", f"{word} wrist bar, little-finger side (ulnar styloid)", "forearm" + S,
                 ("Hand" + S,), (0.0, 0.5, -7.0), (("Hand" + S, 1.0),)),
            Spec(f"{side}FIN", f"{word} finger: back of the hand below the middle knuckle", "hand" + S,
                 ("Hand" + S,), (2.0, -7.5, 0.5), (("Hand" + S, 1.0),)),
        ]
    out += [
        Spec("C7", "seventh cervical vertebra: base of the neck, at the back", "body", ("Neck",),
             (-7.5, 0.5, 0.0), (("Chest", 1.0),)),
        Spec("T10", "tenth thoracic vertebra: mid back", "body", ("Chest",), (-10.0, -2.0, 0.0), (("Chest", 1.0),)),
        Spec("CLAV", "clavicle: jugular notch at the top of the sternum", "body", ("Neck",),
             (7.0, -2.5, 0.0), (("Chest", 1.0),)),
        Spec("STRN", "sternum: xiphoid process, bottom of the sternum", "body", ("Chest",),
             (10.5, 0.0, 0.0), (("Chest", 1.0),)),
        Spec("RBAC", "right back: over the right scapula (asymmetry marker)", "body", ("Chest",),
             (-10.0, 8.0, -8.0), (("Chest", 1.0),)),
    ]
    return out


# CMU/HDM05 order of the 41 markers.
ORDER = ("LFHD RFHD LBHD RBHD C7 T10 CLAV STRN RBAC LSHO LUPA LELB LFRM LWRA LWRB LFIN RSHO RUPA RELB RFRM "
         "RWRA RWRB RFIN LFWT RFWT LBWT RBWT LTHI LKNE LSHN LANK LHEE LTOE LMT5 RTHI RKNE RSHN RANK RHEE RTOE "
         "RMT5").split()


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _orth(v: np.ndarray, d: np.ndarray) -> np.ndarray:
    return _unit(v - np.dot(v, d) * d)


def flexion_axes(takes: list[Path], joints: list[str]) -> dict[str, np.ndarray]:
    """Per joint, its flexion axis in its **parent's** local frame: principal axis of the joint's local
    rotation vectors (perpendicular component to the bone, local X) over the takes' frames."""
    from scipy.spatial.transform import Rotation
    rv: dict[str, list[np.ndarray]] = {j: [] for j in joints}
    for t in takes:
        b = read_bvh(t)
        lr, _ = b.local_pose()
        for j in joints:
            rv[j].append(Rotation.from_matrix(lr[:, b.skeleton.index(j)]).as_rotvec())
    out = {}
    for j in joints:
        v = np.concatenate(rv[j])
        v[:, 0] = 0.0  # drop twist about the bone
        w, e = np.linalg.eigh(v.T @ v)
        out[j] = e[:, -1]
    return out


def reference_pose(path: Path, frame: int):
    """Skeleton and global rotations ``[joints, 3, 3]`` and positions ``[joints, 3]`` (cm) of one frame."""
    b = read_bvh(path)
    lr, lp = b.local_pose()
    gr, gp = fk(lr[frame], lp[frame], b.skeleton.parents)
    return b.skeleton, gr, gp


def anatomical_positions(sk, gr, gp, axes: dict[str, np.ndarray]) -> tuple[list[Spec], np.ndarray]:
    """The specs and their world positions ``[markers, 3]`` (cm) in the reference pose."""
    ix = sk.index
    U = np.array([0.0, 1.0, 0.0])
    L = gp[ix("UpperLeg_L")] - gp[ix("UpperLeg_R")]
    L[1] = 0.0
    L = _unit(L)
    F = np.cross(L, U)
    frames: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    for S, sgn in (("_L", 1.0), ("_R", -1.0)):
        for name, ((a, b), flex) in LIMB_FRAMES.items():
            d = _unit(gp[ix(b + S)] - gp[ix(a + S)])
            # flexion axis of `flex` lives in its parent's frame: take it to world.
            ax = gr[sk.parents[ix(flex + S)]] @ axes[flex + S]
            side = F if name == "forearm" else sgn * L  # wrist axis: thumb forward; else outward
            lat = _orth(ax if np.dot(ax, side) > 0 else -ax, d)
            fwd = np.cross(lat, d) if np.dot(np.cross(lat, d), F) > 0 else -np.cross(lat, d)
            if name == "forearm":  # "lateral" is the thumb direction, "forward" the dorsal side
                fwd = -fwd if np.dot(fwd, sgn * L) < 0 else fwd
            frames[name + S] = (fwd, -d, lat)
        # hand: the forearm frame carried by the hand joint's rotation relative to the forearm.
        rel = gr[ix("Hand" + S)] @ gr[ix("LowerArm" + S)].T
        f, u, l = frames["forearm" + S]
        frames["hand" + S] = (rel @ f, rel @ u, rel @ l)
    out = []
    for s in specs():
        if len(s.anchor) == 1:
            base = gp[ix(s.anchor[0])]
        else:
            a, b, t = s.anchor
            base = (1 - t) * gp[ix(a)] + t * gp[ix(b)]
        if s.frame == "body":
            side = -1.0 if s.name.startswith("R") and s.name != "RBAC" else 1.0
            f, u, l = F, U, side * L
        else:
            f, u, l = frames[s.frame]
        fo, uo, lo = s.offset
        out.append(base + fo * f + uo * u + lo * l)
    return specs(), np.array(out)


def build_layout(sk, gr, gp, sp: list[Spec], x: np.ndarray) -> Layout:
    """Layout from world marker positions ``x`` ``[markers, 3]`` at the reference pose."""
    by_name = {s.name: (s, x[i]) for i, s in enumerate(sp)}
    k = max(len(s.skin) for s in sp)
    m = len(ORDER)
    joints = np.zeros((m, k), dtype=np.int64)
    weights = np.zeros((m, k))
    offsets = np.zeros((m, k, 3))
    descs = []
    for i, name in enumerate(ORDER):
        s, p = by_name[name]
        for kk, (jn, w) in enumerate(s.skin):
            j = sk.index(jn)
            joints[i, kk], weights[i, kk] = j, w
            offsets[i, kk] = gr[j].T @ (p - gp[j])
        descs.append(s.description)
    return Layout(list(ORDER), list(sk.names), joints, weights, offsets, descs)


def targets(reals: list[lc.PairStats], synth_stature: float, tol_first: float = 0.085, tol_rest: float = 0.09):
    """Per pair, the interval (cm, Bandai scale) to aim for: within ``tol_first`` of the first capture
    (CMU 85_02, which the tests hold to the bar) and within ``tol_rest`` of the others where that
    intersection exists, else within ``tol_first`` of the first capture alone.
    Returns ``lo``, ``hi`` ``[pairs]`` and ``both`` ``[pairs]`` bool (all captures can be met)."""
    scaled = np.array([r.medians * synth_stature / r.stature_cm for r in reals])  # [captures, pairs]
    tol = np.array([tol_first] + [tol_rest] * (len(reals) - 1))[:, None]
    lo = (scaled * (1 - tol)).max(0)
    hi = (scaled * (1 + tol)).min(0)
    both = lo < hi * 0.995
    lo = np.where(both, lo, scaled[0] * (1 - tol_first))
    hi = np.where(both, hi, scaled[0] * (1 + tol_first))
    return lo, hi, both


def fit(x0: np.ndarray, names: list[str], pairs, lo, hi, corr: np.ndarray, sigma_cm: float = 2.5,
        ref_stature=None) -> np.ndarray:
    """Nudge marker positions ``x0`` ``[markers, 3]`` so each pair's distance (times ``corr``, the
    synthetic-median / reference-pose ratio) lands in ``[lo, hi]``; ``ref_stature(x)`` rescales targets."""
    ia = np.array([names.index(a) for _, a, _ in pairs])
    ib = np.array([names.index(b) for _, _, b in pairs])
    s0 = ref_stature(x0)

    def res(z):
        x = x0 + z.reshape(x0.shape)
        k = ref_stature(x) / s0
        d = np.linalg.norm(x[ia] - x[ib], axis=1) * corr
        r = np.maximum(0, np.log(lo * k) - np.log(d)) + np.maximum(0, np.log(d) - np.log(hi * k))
        return np.concatenate([r / 0.002, z / sigma_cm])

    # Sparsity: a pair residual depends on its two markers and (through the stature) on the Y of the
    # head and foot markers; a regularization residual on its own coordinate.
    n = x0.size
    sparsity = np.zeros((len(pairs) + n, n), dtype=bool)
    for p, (a, b) in enumerate(zip(ia, ib)):
        sparsity[p, 3 * a:3 * a + 3] = sparsity[p, 3 * b:3 * b + 3] = True
    for m in lc.HEAD_MARKERS + lc.FOOT_MARKERS:
        sparsity[:len(pairs), 3 * names.index(m) + 1] = True
    sparsity[len(pairs):] = np.eye(n, dtype=bool)
    sol = least_squares(res, np.zeros(n), method="trf", jac_sparsity=sparsity)
    return x0 + sol.x.reshape(x0.shape)


def ref_stature_fn(names: list[str]):
    hi = [names.index(n) for n in lc.HEAD_MARKERS]
    lo = [names.index(n) for n in lc.FOOT_MARKERS]
    return lambda x: float(x[hi, 1].mean() - x[lo, 1].min())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-o", "--output", default=str(DEFAULT_LAYOUT))
    ap.add_argument("--no-fit", action="store_true", help="anatomical description only, no calibration")
    ap.add_argument("--num-takes", type=int, default=30)
    args = ap.parse_args(argv)

    takes = lc.default_takes(args.num_takes)
    sk, gr, gp = reference_pose(shared_path(*REF_TAKE.split("/")), REF_FRAME)
    axes = flexion_axes(takes[::3], [f"{j}{s}" for j in ("LowerLeg", "LowerArm", "Hand") for s in ("_L", "_R")])
    sp, x = anatomical_positions(sk, gr, gp, axes)
    names = [s.name for s in sp]
    x_anat = x.copy()
    layout = build_layout(sk, gr, gp, sp, x)
    if not args.no_fit:
        reals = [lc.real_stats(shared_path(*p.split("/")), layout) for p in lc.REAL_TAKES]
        pairs = lc.segment_pairs(names)
        corr = np.ones(len(pairs))
        stat = ref_stature_fn(names)
        poses = lc.load_poses(takes)
        for it in range(3):
            synth = lc.synthetic_stats(layout, poses)
            # pose-dependent pairs: ratio of the synthetic median to the reference-pose distance
            lay_names = layout.names
            xr = np.array([x[names.index(n)] for n in lay_names])
            ia = [lay_names.index(a) for _, a, _ in pairs]
            ib = [lay_names.index(b) for _, _, b in pairs]
            ref_d = np.linalg.norm(xr[ia] - xr[ib], axis=1)
            synth_p = {(a, b): synth.medians[i] for i, (_, a, b) in enumerate(synth.pairs)}
            corr = np.array([synth_p[(a, b)] for _, a, b in pairs]) / ref_d
            # stature: the check's percentile estimate vs the reference-pose one
            k_stat = synth.stature_cm / stat(x)
            lo, hi, both = targets(reals, synth.stature_cm)
            diffs = [lc.compare(synth, r) for r in reals]
            bad = [int(np.sum(np.abs(d) >= lc.TOLERANCE)) for d in diffs]
            print(f"iteration {it}: pairs failing per capture {bad}; infeasible for both: {int((~both).sum())}")
            x = fit(x, names, pairs, lo, hi, corr, ref_stature=lambda xx: k_stat * stat(xx))
            layout = build_layout(sk, gr, gp, sp, x)
        moved = np.linalg.norm(x - x_anat, axis=1)
        print("calibration moved markers by (cm): " + ", ".join(f"{n} {d:.1f}" for n, d in zip(names, moved)))
        synth = lc.synthetic_stats(layout, poses)
        print(lc.format_table(synth, reals))
    write_layout(args.output, layout)
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
