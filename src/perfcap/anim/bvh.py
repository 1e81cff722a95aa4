"""BVH reading and writing: any channel layout and rotation order, 3- and 6-channel joints, end sites.

``read_bvh`` reads ``.bvh`` and ``.bvh.gz``; ``Bvh.channels`` keeps the raw motion ``[frames, channels]``
exactly as in the file, so a written file reads back to the same channels. ``Bvh.local_pose()`` turns it
into local rotations ``[frames, joints, 3, 3]`` and positions ``[frames, joints, 3]`` for FK.
"""

from __future__ import annotations

import gzip
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from perfcap.anim import rotations as R
from perfcap.anim.io import atomic_path
from perfcap.anim.skeleton import Skeleton
from perfcap.errors import PerfcapError

_MOTION_RE = re.compile(r"^[ \t]*MOTION\b", re.MULTILINE)
_CHANNEL_NAMES = ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")


@dataclass
class Bvh:
    skeleton: Skeleton
    joint_channels: list[list[str]]  # per joint, channel names in file order
    motion: np.ndarray  # [frames, channels] as in the file (positions in file units, angles in degrees)
    frame_time_s: float

    @property
    def num_frames(self) -> int:
        return self.motion.shape[0]

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time_s

    def channel_slices(self) -> list[slice]:
        out, i = [], 0
        for ch in self.joint_channels:
            out.append(slice(i, i + len(ch)))
            i += len(ch)
        return out

    def local_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Local rotations ``[frames, joints, 3, 3]`` and positions ``[frames, joints, 3]``."""
        return _channels_to_pose(self.skeleton, self.joint_channels, self.motion)

    def local_quats(self) -> tuple[np.ndarray, np.ndarray]:
        """Local rotations as quaternions ``[frames, joints, 4]`` and positions ``[frames, joints, 3]``."""
        return _channels_to_pose(self.skeleton, self.joint_channels, self.motion, as_quat=True)


def _rotation_order(channels: list[str]) -> str:
    return "".join(c[0].upper() for c in channels if c.lower().endswith("rotation"))


def _channels_to_pose(skel: Skeleton, joint_channels: list[list[str]], motion: np.ndarray, as_quat: bool = False):
    f, j = motion.shape[0], skel.num_joints
    pos = np.broadcast_to(skel.offsets, (f, j, 3)).copy()
    rot = np.empty((f, j, 4)) if as_quat else np.empty((f, j, 3, 3))
    # Group joints by rotation layout so each group converts in one vectorized call.
    groups: dict[tuple[str, tuple[int, ...]], list[tuple[int, int]]] = {}
    start = 0
    for ji, ch in enumerate(joint_channels):
        for k, c in enumerate(ch):
            axis = "XYZ".index(c[0].upper())
            if c.lower().endswith("position"):
                pos[:, ji, axis] = motion[:, start + k]
        rot_idx = tuple(start + k for k, c in enumerate(ch) if c.lower().endswith("rotation"))
        groups.setdefault((_rotation_order(ch), rot_idx and (len(rot_idx),)), []).append((ji, start))
        start += len(ch)
    for (order, _), members in groups.items():
        js = [m[0] for m in members]
        if not order:
            rot[:, js] = np.array([1.0, 0, 0, 0]) if as_quat else np.eye(3)
            continue
        cols = []
        for ji, st in members:
            ch = joint_channels[ji]
            cols.append([st + k for k, c in enumerate(ch) if c.lower().endswith("rotation")])
        ang = np.deg2rad(motion[:, np.array(cols)])  # [frames, group, 3]
        if len(order) != 3:
            raise PerfcapError(f"joint {skel.names[js[0]]}: {len(order)} rotation channels; BVH needs 0 or 3")
        q = R.euler_to_quat(ang, order)
        rot[:, js] = q if as_quat else R.quat_to_mat(q)
    return rot, pos


def pose_to_channels(bvh_like: Bvh, local_rot: np.ndarray, local_pos: np.ndarray) -> np.ndarray:
    """Local pose ``[frames, joints, 3, 3]``, ``[frames, joints, 3]`` to motion channels in ``bvh_like``'s layout."""
    f = local_rot.shape[0]
    n = sum(len(c) for c in bvh_like.joint_channels)
    motion = np.zeros((f, n))
    for ji, (ch, sl) in enumerate(zip(bvh_like.joint_channels, bvh_like.channel_slices())):
        order = _rotation_order(ch)
        eul = np.rad2deg(R.mat_to_euler(local_rot[:, ji], order)) if order else None
        r = 0
        for k, c in enumerate(ch):
            axis = "XYZ".index(c[0].upper())
            if c.lower().endswith("position"):
                motion[:, sl.start + k] = local_pos[:, ji, axis]
            else:
                motion[:, sl.start + k] = eul[:, r]
                r += 1
    return motion


# ---------------------------------------------------------------- reading

def _open_text(path: Path) -> str:
    from perfcap.anim.io import read_text

    return read_text(path, "a BVH file")


def read_bvh(path: str | os.PathLike) -> Bvh:
    """Read a ``.bvh`` or ``.bvh.gz`` file. Errors name the file and the line."""
    path = Path(path)
    text = _open_text(path)
    m = _MOTION_RE.search(text)
    if m is None:
        last = max(1, len(text.rstrip().split("\n")))
        raise PerfcapError(f"{path}: line {last}: no MOTION section (not a BVH file, or truncated in the hierarchy)")
    head, motion_text = text[:m.start()], text[m.end():]
    tokens = head.split()
    line_of = _token_lines(head)
    if not tokens or tokens[0] != "HIERARCHY":
        raise PerfcapError(f"{path}: line 1: expected HIERARCHY")

    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    chans: list[list[str]] = []
    end_sites: dict[int, np.ndarray] = {}
    stack: list[int] = []
    pending: int | None = None  # joint whose '{' we wait for; -2 for an end site
    i = 1

    def err(msg: str) -> PerfcapError:
        return PerfcapError(f"{path}: line {line_of[min(i, len(line_of) - 1)]}: {msg}")

    def floats(n: int) -> list[float]:
        nonlocal i
        try:
            vals = [float(t) for t in tokens[i:i + n]]
        except ValueError:
            raise err(f"expected {n} numbers") from None
        if len(vals) != n:
            raise err(f"expected {n} numbers")
        if not np.all(np.isfinite(vals)):
            raise err("non-finite number")
        i += n
        return vals

    in_end = False
    end_offset: list[float] = [0.0, 0.0, 0.0]
    while i < len(tokens):
        t = tokens[i]
        if t in ("ROOT", "JOINT"):
            if i + 1 >= len(tokens):
                raise err(f"{t} without a name")
            if in_end:  # an end site has no children; its -2 on the stack is no parent
                raise err(f"{t} inside an End Site")
            names.append(tokens[i + 1])
            parents.append(stack[-1] if stack else -1)
            if t == "JOINT" and not stack:
                raise err("JOINT outside any ROOT")
            offsets.append([0.0, 0.0, 0.0])
            chans.append([])
            pending = len(names) - 1
            i += 2
        elif t == "End":
            if i + 1 >= len(tokens) or tokens[i + 1] != "Site":
                raise err("expected 'End Site'")
            if not stack or in_end:
                raise err("End Site outside any joint")
            pending = -2
            i += 2
        elif t == "{":
            if pending is None:
                raise err("unexpected '{'")
            if pending == -2:
                in_end = True
                stack.append(-2)
            else:
                stack.append(pending)
            pending = None
            i += 1
        elif t == "}":
            if not stack:
                raise err("unbalanced '}'")
            top = stack.pop()
            if top == -2:
                end_sites[stack[-1]] = np.array(end_offset)
                in_end = False
            i += 1
        elif t == "OFFSET":
            i += 1
            vals = floats(3)
            if in_end:
                end_offset = vals
            elif stack:
                offsets[stack[-1]] = vals
            else:
                raise err("OFFSET outside any joint")
        elif t == "CHANNELS":
            if not stack or in_end:
                raise err("CHANNELS outside a joint")
            try:
                n = int(tokens[i + 1])
            except (IndexError, ValueError):
                raise err("CHANNELS needs a count") from None
            ch = tokens[i + 2:i + 2 + n]
            if len(ch) != n or any(c not in _CHANNEL_NAMES for c in ch):
                raise err(f"bad channel list {' '.join(ch)!r}")
            order = _rotation_order(ch)
            if len(order) not in (0, 3) or (order and len(set(order)) != 3):
                raise err(f"rotation channels must be three distinct axes, got {order!r}")
            chans[stack[-1]] = list(ch)
            i += 2 + n
        else:
            raise err(f"unexpected token {t!r}")
    if stack:
        raise PerfcapError(f"{path}: line {head.count(chr(10)) + 1}: hierarchy not closed before MOTION "
                           f"({len(stack)} '{{' without '}}')")
    if not names:
        raise PerfcapError(f"{path}: no joints in the hierarchy")

    n_frames, frame_time, motion = _parse_motion(path, motion_text, sum(len(c) for c in chans),
                                                 head.count("\n") + 1)
    skel = Skeleton(names, np.array(parents), np.array(offsets), end_sites)
    return Bvh(skel, chans, motion, frame_time)


def _token_lines(text: str) -> list[int]:
    out = []
    for ln, line in enumerate(text.split("\n"), start=1):
        out.extend([ln] * len(line.split()))
    return out or [1]


def _parse_motion(path: Path, text: str, n_channels: int, first_line: int) -> tuple[int, float, np.ndarray]:
    lines = text.split("\n", 3)
    # lines[0] is what followed 'MOTION' on its line; then 'Frames:' and 'Frame Time:'
    try:
        frames_line, time_line = lines[1], lines[2]
        n_frames = int(frames_line.split(":")[1])
        frame_time = float(time_line.split(":")[1])
    except (IndexError, ValueError):
        raise PerfcapError(f"{path}: line {first_line + 1}: expected 'Frames: N' and 'Frame Time: T'") from None
    if frame_time <= 0 or not np.isfinite(frame_time):
        raise PerfcapError(f"{path}: line {first_line + 2}: frame time must be positive, got {frame_time}")
    body = lines[3] if len(lines) > 3 else ""
    try:
        values = np.array(body.split(), dtype=np.float64)
    except ValueError:
        bad = _first_bad_line(body)
        raise PerfcapError(f"{path}: line {first_line + 3 + bad[0]}: not a number: {bad[1]!r}") from None
    if values.size != n_frames * n_channels:
        raise _size_error(path, body, n_frames, n_channels, first_line)
    motion = values.reshape(n_frames, n_channels)
    bad = ~np.isfinite(motion)
    if bad.any():
        f, c = np.argwhere(bad)[0]
        raise PerfcapError(f"{path}: line {first_line + 3 + f}: frame {f}, channel {c} is {motion[f, c]}")
    return n_frames, frame_time, motion


def _size_error(path: Path, body: str, n_frames: int, n_channels: int, first_line: int) -> PerfcapError:
    """The error for a motion section whose value count is wrong, naming the first line that is off."""
    rows = [(k, len(line.split())) for k, line in enumerate(body.split("\n")) if line.strip()]
    for r, (k, n) in enumerate(rows):
        if n != n_channels:
            hint = "file truncated" if r == len(rows) - 1 and n < n_channels else "channel count wrong"
            return PerfcapError(f"{path}: line {first_line + 3 + k}: frame {r} has {n} values, expected "
                                f"{n_channels} channels ({hint})")
    return PerfcapError(f"{path}: line {first_line + 1}: 'Frames: {n_frames}' but the motion has {len(rows)} "
                        f"frames of {n_channels} channels (file truncated?)")


def _first_bad_line(body: str) -> tuple[int, str]:
    for k, line in enumerate(body.split("\n")):
        for tok in line.split():
            try:
                float(tok)
            except ValueError:
                return k, tok
    return 0, ""


# ---------------------------------------------------------------- writing

def format_bvh(bvh: Bvh, decimals: int = 6) -> str:
    skel = bvh.skeleton
    out: list[str] = ["HIERARCHY"]

    def emit(j: int, depth: int) -> None:
        ind = "  " * depth
        kind = "ROOT" if skel.parents[j] < 0 else "JOINT"
        off = " ".join(f"{v:.{decimals}f}" for v in skel.offsets[j])
        out.append(f"{ind}{kind} {skel.names[j]}")
        out.append(f"{ind}{{")
        out.append(f"{ind}  OFFSET {off}")
        ch = bvh.joint_channels[j]
        out.append(f"{ind}  CHANNELS {len(ch)}" + ("" if not ch else " " + " ".join(ch)))
        kids = skel.children(j)
        for c in kids:
            emit(c, depth + 1)
        if j in skel.end_sites:
            e = " ".join(f"{v:.{decimals}f}" for v in skel.end_sites[j])
            out.extend([f"{ind}  End Site", f"{ind}  {{", f"{ind}    OFFSET {e}", f"{ind}  }}"])
        out.append(f"{ind}}}")

    for r in np.nonzero(skel.parents < 0)[0]:
        emit(int(r), 0)
    out.append("MOTION")
    out.append(f"Frames: {bvh.num_frames}")
    out.append(f"Frame Time: {bvh.frame_time_s:.8f}")
    fmt = " ".join([f"%.{decimals}f"] * bvh.motion.shape[1])
    body = "\n".join(fmt % tuple(row) for row in bvh.motion) if bvh.num_frames else ""
    return "\n".join(out) + "\n" + body + ("\n" if body else "")


def write_bvh(path: str | os.PathLike, bvh: Bvh, inputs: tuple = (), decimals: int = 6) -> Path:
    """Write atomically; ``.gz`` suffix writes gzip. Refuses to write over any of ``inputs``."""
    text = format_bvh(bvh, decimals)
    data = text.encode("ascii")
    path = Path(path)
    if path.suffix == ".gz":
        data = gzip.compress(data, compresslevel=6)
    with atomic_path(path, inputs) as tmp:
        tmp.write_bytes(data)
    return path
