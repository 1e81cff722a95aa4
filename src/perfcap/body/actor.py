"""Actor profiles: one actor's marker offsets and bone lengths, calibrated once, reused for every take.

``perfcap body calibrate rom.c3d -o actor.json`` measures them on one take (a range-of-motion take is
best: every joint moves, so every joint's place among its markers shows), and
``perfcap body solve take.c3d --actor actor.json`` solves with them instead of calibrating on each take,
for every take of that actor on that capture day (the suit and markers stay put).

The calibration is the solve's own take plan (:func:`perfcap.body.solve.plan_take`) over more frames:
the network solves the frames with the layout's mean offsets, each marker's offsets are fitted to its
samples over all those frames in the solved joints' frames (linear least squares), the network solves
again with them, and the limb lengths are fitted to the markers after a marker fit.

File format (JSON, ``"format": "perfcap-actor/1"``): ``markers`` (names, in the model's order),
``joints`` (skeleton joint names), ``offsets`` ``[M][K][3]`` cm (the influences of the model's layout),
``bone_offsets`` ``[J][3]`` cm (the skeleton's rest offsets), ``source`` (the take or takes it was calibrated
on), ``frames`` and ``rate_hz``.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from perfcap.anim.io import write_text_atomic
from perfcap.anim.skeleton import Skeleton
from perfcap.errors import PerfcapError

FORMAT = "perfcap-actor/1"


@dataclass
class Actor:
    config: np.ndarray  # [M, K, 3] cm, marker offsets in the model layout's influences
    skeleton: Skeleton  # the actor's skeleton (the model's joints, this actor's bone lengths)
    source: str = ""  # the take(s) it was calibrated on, comma-separated
    frames: int = 0
    rate_hz: float = 0.0

    def to_dict(self, marker_names: list[str]) -> dict:
        return {"format": FORMAT, "markers": list(marker_names), "joints": list(self.skeleton.names),
                "offsets": np.round(self.config, 4).tolist(), "bone_offsets": np.round(self.skeleton.offsets, 4).tolist(),
                "source": self.source, "frames": self.frames, "rate_hz": self.rate_hz}


def calibrate_actor(solver, positions: np.ndarray, missing: np.ndarray, rate_hz: float, cfg=None,
                    source: str = "") -> Actor:
    """Calibrate an actor on one take: ``positions [F, M, 3]`` cm in the model layout's order,
    ``missing [F, M]`` (module docstring), or a :class:`perfcap.body.c3d.TakeFrames` and ``None``.
    ``cfg``: a :class:`perfcap.body.solve.SolveConfig`; the plan
    sees up to ``4 * cfg.plan_frames`` frames here (one pass, no streaming solve)."""
    from dataclasses import replace

    from perfcap.body.solve import SolveConfig, _check_take, plan_take

    cfg = cfg or SolveConfig()
    take = _check_take(solver, positions, missing)
    plan = plan_take(solver, take, rate_hz,
                     replace(cfg, calibrate=True, plan_frames=4 * cfg.plan_frames, bone_frames=2 * cfg.bone_frames))
    return Actor(plan.config, plan.skeleton, source, len(take), float(rate_hz))


def write_actor(path: str | os.PathLike, actor: Actor, marker_names: list[str], inputs=()) -> Path:
    return write_text_atomic(path, json.dumps(actor.to_dict(marker_names), indent=1) + "\n", inputs=inputs)


def read_actor(path: str | os.PathLike, solver) -> Actor:
    """An actor profile for ``solver`` (a :class:`perfcap.body.solve.LoadedSolver`): markers and joints
    matched by name to the model's, every number checked."""
    from perfcap.anim.io import read_document

    p = Path(path)
    doc = read_document(p, "an actor profile (JSON)", kind="json")
    if doc.get("format") != FORMAT:
        raise PerfcapError(f"{p}: not an actor profile (no \"format\": \"{FORMAT}\"; make one with "
                           "'perfcap body calibrate')")
    layout, skel = solver.layout, solver.skeleton
    try:
        markers = [str(n) for n in doc["markers"]]
        joints = [str(n) for n in doc["joints"]]
        offsets = np.asarray(doc["offsets"], dtype=np.float64)
        bones = np.asarray(doc["bone_offsets"], dtype=np.float64)
    except (KeyError, TypeError, ValueError) as e:
        raise PerfcapError(f"{p}: not an actor profile ({type(e).__name__}: {e})") from None
    if sorted(n.upper() for n in markers) != sorted(n.upper() for n in layout.names) or len(set(markers)) != len(markers):
        raise PerfcapError(f"{p}: its markers are not the model's ({len(layout.names)} markers: "
                           f"{', '.join(layout.names[:6])}, ...)")
    if sorted(joints) != sorted(skel.names) or len(set(joints)) != len(joints):
        raise PerfcapError(f"{p}: its joints are not the model skeleton's")
    if offsets.shape != (len(markers),) + layout.offsets.shape[1:] or bones.shape != (len(joints), 3):
        raise PerfcapError(f"{p}: offsets of shape {offsets.shape} and bone offsets {bones.shape}; the model needs "
                           f"{(len(markers),) + layout.offsets.shape[1:]} and {(len(joints), 3)}")
    if not (np.isfinite(offsets).all() and np.isfinite(bones).all()) or np.abs(offsets).max() > 100 \
            or np.abs(bones).max() > 1000:
        raise PerfcapError(f"{p}: offsets must be finite and under 1 m (bones under 10 m)")
    m_order = [[n.upper() for n in markers].index(n.upper()) for n in layout.names]
    j_order = [joints.index(n) for n in skel.names]
    cfg = offsets[m_order] * (layout.weights > 0)[..., None]
    sk = Skeleton(list(skel.names), skel.parents.copy(), bones[j_order], dict(skel.end_sites))
    frames, rate = doc.get("frames", 0) or 0, doc.get("rate_hz", 0) or 0
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 0 or isinstance(rate, bool) \
            or not isinstance(rate, (int, float)) or not 0 <= rate < 1e6:
        raise PerfcapError(f"{p}: frames must be a whole number and rate_hz a frame rate (got {str(frames)[:40]}, "
                           f"{str(rate)[:40]})")
    return Actor(cfg, sk, str(doc.get("source", "")), frames, float(rate))
