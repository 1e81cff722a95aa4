"""The skeletal-animation database cache and the on-the-fly training stream.

``prepare_database`` reads BVH takes once into a compact ``.npz``: local rotations as float32
quaternions ``[frames, joints, 4]``, root translations ``[frames, 3]`` (cm), the take of each frame,
and the skeleton (all takes of one database share it).

``Stream`` then yields training batches drawn on the fly: random frames, sampled actor proportions and
marker configurations, FK, LBS, corruption, the robust local frame, everything expressed in that frame.
"""

from __future__ import annotations

import json
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from perfcap.anim import rotations as R
from perfcap.anim.bvh import read_bvh
from perfcap.anim.io import atomic_path
from perfcap.anim.skeleton import Skeleton, fk
from perfcap.body import corrupt as C
from perfcap.body.frame import REFERENCE_JOINT, TORSO_MARKERS, TorsoReference, build_reference, fit_frame, to_local
from perfcap.body.layout import Layout
from perfcap.body.synth import (ConfigNoise, ProportionNoise, lbs, lbs_layout, sample_marker_config,
                                sample_proportions)
from perfcap.errors import PerfcapError, no_such


@dataclass
class Database:
    skeleton: Skeleton
    quats: np.ndarray  # [frames, joints, 4] float32 local rotations
    root_pos: np.ndarray  # [frames, 3] float32, position channels of the root-most moving joint
    root_joint: int  # joint whose position channels vary (the Bandai 'Hips')
    take: np.ndarray  # [frames] int32 take index
    take_names: list[str]
    fps: float

    @property
    def num_frames(self) -> int:
        return self.quats.shape[0]

    def take_frames(self, name_or_index: str | int) -> np.ndarray:
        i = self.take_names.index(name_or_index) if isinstance(name_or_index, str) else name_or_index
        return np.nonzero(self.take == i)[0]

    def local_pose(self, idx: np.ndarray, scale: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Local rotations ``[n, J, 3, 3]`` and positions ``[n, J, 3]`` of frames ``idx``;
        ``scale [n, J]`` scales bone offsets (and the root translation)."""
        rot = R.quat_to_mat(self.quats[idx].astype(np.float64))
        pos = np.broadcast_to(self.skeleton.offsets, rot.shape[:-1]).copy()
        pos[:, self.root_joint] = self.root_pos[idx]
        if scale is not None:
            pos = pos * scale[..., None]
        return rot, pos


def prepare_database(paths: list[str | os.PathLike], out: str | os.PathLike, log=print) -> Path:
    """Read BVH takes into one cache file (``.npz``). All takes must share one skeleton."""
    if not paths:
        raise PerfcapError("no BVH takes given to prepare")
    quats, roots, takes, names = [], [], [], []
    skel, root_joint, fps = None, None, None
    t0 = time.time()
    for i, p in enumerate(paths):
        b = read_bvh(p)
        if skel is None:
            skel, fps = b.skeleton, b.fps
            moving = [j for j, ch in enumerate(b.joint_channels) if any(c.endswith("position") for c in ch)]
            _, pos = b.local_pose()
            spread = [np.ptp(pos[:, j], axis=0).max() for j in moving]
            root_joint = moving[int(np.argmax(spread))] if moving else 0
        elif b.skeleton.names != skel.names or np.abs(b.skeleton.offsets - skel.offsets)[root_joint + 1:].max() > 0.5:
            raise PerfcapError(f"{p}: skeleton differs from the first take's ({paths[0]}); prepare one skeleton at a time")
        q, pos = b.local_quats()
        quats.append(q.astype(np.float32))
        roots.append(pos[:, root_joint].astype(np.float32))
        takes.append(np.full(b.num_frames, i, dtype=np.int32))
        names.append(Path(p).name.split(".")[0])
        if log and (i + 1) % 200 == 0:
            log(f"  {i + 1}/{len(paths)} takes, {sum(len(t) for t in takes)} frames, {time.time() - t0:.1f} s")
    meta = {"names": skel.names, "parents": skel.parents.tolist(), "root_joint": root_joint, "fps": fps,
            "take_names": names}
    out = Path(out)
    with atomic_path(out) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, quats=np.concatenate(quats), root_pos=np.concatenate(roots), take=np.concatenate(takes),
                     offsets=skel.offsets, meta=np.array(json.dumps(meta)))
    return out


def load_database(path: str | os.PathLike) -> Database:
    p = Path(path)
    try:
        z = np.load(p)
        meta = json.loads(str(z["meta"]))
        skel = Skeleton(meta["names"], np.array(meta["parents"]), z["offsets"])
        return Database(skel, z["quats"], z["root_pos"], int(meta["root_joint"]), z["take"], meta["take_names"],
                        float(meta["fps"]))
    except FileNotFoundError:
        raise no_such(p, hint="a database cache: make it with 'perfcap body prepare'") from None
    except (KeyError, ValueError, OSError) as e:
        raise PerfcapError(f"{p}: not a perfcap database cache ({e})") from None


def take_group(name: str) -> str:
    """The group of near-duplicate takes a take belongs to: its name without the trailing take number
    (``dataset-2_walk_feminine_007`` -> ``dataset-2_walk_feminine``: the same actor, motion and style)."""
    return re.sub(r"_\d+$", "", name)


def split_groups(db: Database, val_fraction: float = 0.05, test_fraction: float = 0.05, seed: int = 0
                 ) -> dict[str, np.ndarray]:
    """Whole groups of near-duplicate takes (:func:`take_group`) held out, so no test take has a
    sibling in training: ``{"train", "val", "test"}`` frame indices. Groups are drawn in a seeded order
    until each held-out side has at least its fraction of the takes (validation first)."""
    rng = np.random.default_rng(seed)
    groups = sorted({take_group(n) for n in db.take_names})
    gid = np.array([groups.index(take_group(n)) for n in db.take_names])
    side = np.zeros(len(db.take_names), dtype=np.int64)  # 0 train, 1 val, 2 test
    order = iter(rng.permutation(len(groups)))
    n = len(db.take_names)
    for s, frac in ((1, val_fraction), (2, test_fraction)):
        while frac > 0 and (side == s).sum() < max(1, int(round(n * frac))):
            g = next(order, None)
            if g is None:
                raise PerfcapError(f"{n} takes in {len(groups)} groups of near-duplicates are too few to hold out "
                                   f"{val_fraction:g} for validation and {test_fraction:g} for test")
            side[gid == g] = s
    per_frame = side[db.take]
    return {k: np.nonzero(per_frame == s)[0] for s, k in enumerate(("train", "val", "test"))}


def split_takes(db: Database, val_fraction: float = 0.05, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Whole takes held out for validation at random: returns (train frame indices, validation frame
    indices). The split of models trained before :func:`split_groups`: near-duplicates of a held-out take
    stay in training, so its figures are not a test."""
    rng = np.random.default_rng(seed)
    n = len(db.take_names)
    val = np.zeros(n, dtype=bool)
    val[rng.permutation(n)[: max(1, int(round(n * val_fraction)))]] = True
    is_val = val[db.take]
    return np.nonzero(~is_val)[0], np.nonzero(is_val)[0]


# ---------------------------------------------------------------- the stream

@dataclass
class NoiseConfig:
    paper: C.PaperNoise = field(default_factory=C.PaperNoise)
    jitter_cm: float = 0.3
    swap_p: float = 0.05
    config: ConfigNoise = field(default_factory=ConfigNoise)
    proportions: ProportionNoise = field(default_factory=ProportionNoise)
    config_input: float = 0.0  # the given configuration's error, a fraction of a draw's (TrainConfig)


class Stream:
    """Batches of ``(markers, visible, config, joint_rot, joint_pos)`` in the local frame, made on the fly.

    - ``markers``: ``[B, M, 3]`` corrupted markers in the local frame (cm), zero where occluded;
    - ``visible``: ``[B, M]`` float, 0 where occluded;
    - ``config``: ``[B, M, K, 3]`` pre-weighted marker offsets ``w_mk * o_mk`` (cm);
    - ``joint_rot``: ``[B, J, 3, 3]`` and ``joint_pos``: ``[B, J, 3]`` global joint transforms in the local frame;
    - ``clean``: ``[B, M, 3]`` clean markers in the local frame.
    """

    def __init__(self, db: Database, layout: Layout, frames: np.ndarray | None = None, batch: int = 256,
                 seed: int = 0, noise: NoiseConfig = NoiseConfig()):
        self.db, self.batch, self.noise = db, batch, noise
        self.layout = layout.for_skeleton(db.skeleton.names)
        self.frames = np.arange(db.num_frames) if frames is None else np.asarray(frames)
        self.gen = torch.Generator().manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        self.torso = self.layout.indices(list(TORSO_MARKERS))
        self.ref_joint = db.skeleton.index(REFERENCE_JOINT)
        self.parents = db.skeleton.parents
        self.quats = torch.from_numpy(db.quats)
        self.root_pos = torch.from_numpy(db.root_pos)
        self.offsets = torch.as_tensor(db.skeleton.offsets, dtype=torch.float32)
        self.weights = torch.as_tensor(self.layout.weights, dtype=torch.float32)
        self.reference = self.torso_reference()
        # A split holds whole takes, each a run of consecutive database frames: (first frame, length).
        _, first, count = np.unique(db.take[self.frames], return_index=True, return_counts=True)
        self.take_spans = np.stack([self.frames[first], count], axis=1)

    def rigid_torso(self) -> np.ndarray:
        """``[T]`` bool: torso markers skinned to the reference joint alone."""
        lay = self.layout
        return np.array([(lay.weights[m] > 0).sum() == 1 and lay.joints[m, 0] == self.ref_joint for m in self.torso])

    def torso_reference(self, n: int = 16384) -> TorsoReference:
        """Torso markers in the reference joint's frame over sampled actors, configurations and frames."""
        gen = torch.Generator().manual_seed(1)
        idx = torch.from_numpy(np.random.default_rng(1).choice(self.frames, size=n, replace=True))
        scale = sample_proportions(self.db.skeleton, n, gen, self.noise.proportions)
        g_rot, g_pos = self.pose(idx, scale)
        z = sample_marker_config(self.layout, n, gen, self.noise.config)
        x = lbs(g_rot, g_pos, self.layout.joints, self.weights, z)[:, self.torso]
        j = self.ref_joint
        return build_reference(g_rot[:, j].double().numpy(), g_pos[:, j].double().numpy(), x.double().numpy(),
                               self.rigid_torso(), scale[:, j].double().numpy())

    def frame_reference(self, scale: torch.Tensor, config: torch.Tensor) -> TorsoReference:
        """The torso reference of sampled actors: size ``scale [B]``, marker offsets ``config [B, M, K, 3]``."""
        rigid = self.torso[self.rigid_torso()]
        return self.reference.scaled(scale).with_offsets(config[:, rigid, 0])

    def pose(self, idx: torch.Tensor, scale: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Global joint transforms ``[B, J, 3, 3]``, ``[B, J, 3]`` of database frames with scaled bones."""
        rot = R.quat_to_mat_torch(self.quats[idx])
        pos = self.offsets.expand(len(idx), -1, -1).clone()
        pos[:, self.db.root_joint] = self.root_pos[idx]
        return fk(rot, pos * scale[..., None], self.parents)

    def sample_world(self) -> dict[str, torch.Tensor]:
        """One batch in world space: poses, configs, clean and corrupted markers, and the torso fit."""
        b, g, nz = self.batch, self.gen, self.noise
        idx = torch.from_numpy(self.frames[self.rng.integers(0, len(self.frames), size=b)])
        scale = sample_proportions(self.db.skeleton, b, g, nz.proportions)
        z = sample_marker_config(self.layout, b, g, nz.config)
        return self._corrupted(idx, scale, z)

    def sample_sets(self, sets: int, frames: int) -> dict[str, torch.Tensor]:
        """``sets`` actors (proportions and marker configuration each), each seen in ``frames`` random
        frames of one take, as a solve sees an actor: ``markers [S, N, M, 3]`` and ``visible [S, N, M]`` in
        the local frame fitted with the layout's mean configuration (what a solve has before it has
        calibrated), ``config [S, M, K, 3]`` the true offsets (cm), ``scale [S, J]``, ``frame [S, N]``, and
        ``world``: the :meth:`sample_world` dict of the ``S * N`` frames (set-major)."""
        g, nz = self.gen, self.noise
        spans = self.take_spans
        pick = self.rng.choice(len(spans), size=sets, p=spans[:, 1] / spans[:, 1].sum())
        start, length = spans[pick, 0], spans[pick, 1]
        idx = start[:, None] + (self.rng.random((sets, frames)) * length[:, None]).astype(np.int64)
        scale = sample_proportions(self.db.skeleton, sets, g, nz.proportions)
        z = sample_marker_config(self.layout, sets, g, nz.config)
        mu = torch.as_tensor(self.layout.offsets, dtype=torch.float32).expand(sets * frames, -1, -1, -1)
        w = self._corrupted(torch.from_numpy(idx.reshape(-1)), scale.repeat_interleave(frames, 0),
                            z.repeat_interleave(frames, 0), given=mu)
        local = to_local(w["frame_rot"], w["frame_t"], w["markers"]) * w["visible"][..., None]
        m = self.layout.num_markers
        return {"markers": local.reshape(sets, frames, m, 3), "visible": w["visible"].float().reshape(sets, frames, m),
                "config": z, "scale": scale, "frame": torch.from_numpy(idx), "world": w}

    def _corrupted(self, idx: torch.Tensor, scale: torch.Tensor, z: torch.Tensor,
                   given: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Frames ``idx [B]`` of actors ``scale [B, J]`` wearing markers ``z [B, M, K, 3]``: skinned,
        corrupted, and the local frame fitted with ``given`` offsets (default: the configuration the
        noise config says a solve has)."""
        g, nz = self.gen, self.noise
        g_rot, g_pos = self.pose(idx, scale)
        clean = lbs(g_rot, g_pos, self.layout.joints, self.weights, z)
        x = C.jitter(clean, g, nz.jitter_cm) if nz.jitter_cm > 0 else clean
        x = C.swap_labels(x, g, nz.swap_p) if nz.swap_p > 0 else x
        x, occluded = C.paper_noise(x, g, nz.paper)
        visible = ~occluded
        if given is None:
            # What a solve has: a configuration found on the take (the frame is fitted with it too).
            given = self.moved_config(z, nz.config_input) if nz.config_input > 0 else z
        # Scale the torso reference with the actor so the fit's tolerance is about rigidity, not size.
        ref = self.frame_reference(scale[:, self.ref_joint], given)
        f_rot, f_t, _ = fit_frame(x[:, self.torso], visible[:, self.torso], ref)
        return {"frame": idx, "scale": scale, "joint_rot": g_rot, "joint_pos": g_pos, "config": given,
                "clean": clean, "markers": x, "visible": visible, "reference": ref,
                "frame_rot": f_rot, "frame_t": f_t}

    def moved_config(self, z: torch.Tensor, up_to: float) -> torch.Tensor:
        """Configurations ``z [B, M, K, 3]`` (cm) moved by up to ``up_to`` times an independent draw's
        deviation from the mean (uniform per sample): off the true one by some part of the spread
        between actors, as one found on a take is."""
        b = len(z)
        other = sample_marker_config(self.layout, b, self.gen, self.noise.config)
        mu = torch.as_tensor(self.layout.offsets, dtype=torch.float32)
        return z + up_to * torch.rand(b, 1, 1, 1, generator=self.gen) * (other - mu)

    def sample(self) -> dict[str, torch.Tensor]:
        return self.in_local_frame(self.sample_world())

    def in_local_frame(self, w: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """A :meth:`sample_world` dict as a training batch (the class docstring)."""
        f_rot, f_t, visible = w["frame_rot"], w["frame_t"], w["visible"]
        return {
            "markers": to_local(f_rot, f_t, w["markers"]) * visible[..., None],
            "visible": visible.float(),
            "config": self.weights[None, :, :, None] * w["config"],
            "joint_rot": f_rot.transpose(-1, -2)[:, None] @ w["joint_rot"],
            "joint_pos": to_local(f_rot, f_t, w["joint_pos"]),
            "clean": to_local(f_rot, f_t, w["clean"]),
        }

    def __iter__(self):
        while True:
            yield self.sample()
