"""Marker takes in and out: C3D (read), the project's own ``.npz``, ``.csv`` and ``.trc`` (read and write).

In memory a take is always **centimetres, Y up** (the Bandai convention the solver works in):

* C3D from CMU and HDM05 (Vicon) is Z up and millimetres. Lengths are converted from the file's
  ``POINT:UNITS`` (``mm``, ``cm``, ``m``; missing means ``mm``, the C3D default). Axes are mapped with
  ``up="z"`` (the default for C3D): ``(x, y, z)_file -> (x, z, -y)``, a rotation of -90 degrees about X,
  so the file's +Z becomes +Y and handedness is kept. ``up="y"`` keeps the axes as they are.
* TRC (OpenSim / Motion Analysis) is read with its ``Units`` field, Y up by default (OpenSim's
  convention); it is written in millimetres, Y up.
* ``.npz`` and ``.csv`` are the project's own files, stored already in cm, Y up.

A sample is *missing* when its C3D residual is below 0, or it is all zeros or not finite. Missing
positions are set to 0 in ``positions`` (the occlusion convention of the training data) and flagged in
``missing``. Labels lose their subject prefix (``Daniel:LFHD`` -> ``LFHD``).

ezc3d reads the file; where ezc3d refuses it (e.g. the SGI/MIPS variants of the C3D sample suite) the
``c3d`` package is tried; a file neither reads is refused with one :class:`PerfcapError` naming it.
"""

from __future__ import annotations

import contextlib
import csv
import io
import math
import os
import struct
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from perfcap.anim.io import atomic_path
from perfcap.errors import PerfcapError, no_such

_UNIT_TO_CM = {"mm": 0.1, "millimeter": 0.1, "millimeters": 0.1, "cm": 1.0, "centimeter": 1.0,
               "centimeters": 1.0, "m": 100.0, "meter": 100.0, "meters": 100.0}


@dataclass
class MarkerTake:
    """A labelled marker take.

    ``names``: ``[markers]`` labels without subject prefix; ``positions``: ``[frames, markers, 3]`` cm,
    Y up (0 where missing); ``missing``: ``[frames, markers]`` bool; ``rate_hz``: frames per second.
    """

    names: list[str]
    positions: np.ndarray
    missing: np.ndarray
    rate_hz: float

    @property
    def num_frames(self) -> int:
        return int(self.positions.shape[0])

    @property
    def num_markers(self) -> int:
        return len(self.names)


def strip_prefix(label: str) -> str:
    """``'Daniel:LFHD'`` -> ``'LFHD'`` (text after the last ``:``, stripped of spaces)."""
    return str(label).split(":")[-1].strip()


def to_y_up(xyz: np.ndarray, up: str) -> np.ndarray:
    """Map ``[..., 3]`` points from a file whose up axis is ``up`` (``'z'`` or ``'y'``) to Y up.

    ``'z'``: ``(x, y, z) -> (x, z, -y)`` (rotation of -90 degrees about X); ``'x'``: ``(x, y, z) -> (-y, x, z)``
    (rotation of +90 degrees about Z); ``'y'``: unchanged. All keep handedness.
    """
    up = up.lower()
    if up == "y":
        return xyz
    if up == "z":
        return np.stack([xyz[..., 0], xyz[..., 2], -xyz[..., 1]], axis=-1)
    if up == "x":
        return np.stack([-xyz[..., 1], xyz[..., 0], xyz[..., 2]], axis=-1)
    raise PerfcapError(f"unknown up axis {up!r} (use 'z', 'y' or 'x')")


def from_y_up(xyz: np.ndarray, up: str) -> np.ndarray:
    """Inverse of :func:`to_y_up`."""
    up = up.lower()
    if up == "y":
        return xyz
    if up == "z":
        return np.stack([xyz[..., 0], -xyz[..., 2], xyz[..., 1]], axis=-1)
    if up == "x":
        return np.stack([xyz[..., 1], -xyz[..., 0], xyz[..., 2]], axis=-1)
    raise PerfcapError(f"unknown up axis {up!r} (use 'z', 'y' or 'x')")


def _unit_scale(units: str, source: str) -> float:
    u = (units or "mm").strip().lower()
    if u not in _UNIT_TO_CM:
        raise PerfcapError(f"{source}: unknown length unit {units!r} (expected mm, cm or m)")
    return _UNIT_TO_CM[u]


def _finish(path: Path, labels: list[str], xyz: np.ndarray, residual: np.ndarray | None, units: str,
            rate_hz: float, up: str) -> MarkerTake:
    """Common tail of the readers: ``xyz`` ``[frames, markers, 3]`` in file units and axes."""
    xyz = np.asarray(xyz, dtype=np.float64)
    missing = ~np.all(np.isfinite(xyz), axis=-1) | np.all(xyz == 0.0, axis=-1)
    if residual is not None:
        missing |= np.asarray(residual) < 0
    pos = to_y_up(xyz * _unit_scale(units, str(path)), up)
    pos = np.where(missing[..., None], 0.0, pos)
    if not np.isfinite(rate_hz) or rate_hz <= 0:
        raise PerfcapError(f"{path}: invalid frame rate {rate_hz}")
    return MarkerTake([strip_prefix(n) for n in labels], pos, missing, float(rate_hz))


_PROCESSORS = {84: "Intel", 85: "DEC", 86: "MIPS"}
# Parameters ezc3d reads as values: the types it takes (-1 text, 2 integer, 4 float) and whether it
# reads a first element. It indexes them unchecked: one of another type, a scalar where text needs a
# dimension, or an empty one where it reads a value, crashes it.
_EZC3D_EXPECTS = {"POINT:USED": ((2,), 1), "POINT:SCALE": ((4,), 1), "POINT:RATE": ((4,), 1),
                  "POINT:FRAMES": ((2, 4), 1), "POINT:DATA_START": ((2,), 1), "POINT:LABELS": ((-1,), 0),
                  "POINT:DESCRIPTIONS": ((-1,), 0), "POINT:UNITS": ((-1,), 0), "ANALOG:USED": ((2,), 1),
                  "ANALOG:RATE": ((4,), 1), "ANALOG:GEN_SCALE": ((4,), 1), "ANALOG:SCALE": ((2, 4), 0),
                  "ANALOG:OFFSET": ((2, 4), 0), "ANALOG:LABELS": ((-1,), 0), "ANALOG:DESCRIPTIONS": ((-1,), 0),
                  "ANALOG:UNITS": ((-1,), 0), "ANALOG:FORMAT": ((-1,), 0), "ANALOG:BITS": ((2,), 0),
                  "TRIAL:ACTUAL_START_FIELD": ((2,), 1), "TRIAL:ACTUAL_END_FIELD": ((2,), 1)}


@dataclass
class _C3dLayout:
    """What a C3D file's header and parameter section say about its data, read without a library:
    ``processor`` (``Intel``, ``DEC`` or ``MIPS``), ``frames``, ``data_start`` (byte offset) and
    ``frame_bytes``; ``ezc3d_unsafe``: why ezc3d must not be given the file ("" when it may)."""

    processor: str
    frames: int
    data_start: int
    frame_bytes: int
    ezc3d_unsafe: str


def _c3d_layout(path: Path, raw: bytes, size: int) -> _C3dLayout:
    """Parse and check a C3D file's header and parameter section (``raw``, the bytes before its frames)
    against the file's ``size`` in bytes.

    ezc3d trusts these bytes: a damaged one (``POINT:USED`` stored as text, a description length of
    -1, a parameter of 255 dimensions) crashes the process, so the section is walked here, in Python,
    first. A file whose frames the header says are not all there is refused; one that is merely
    malformed in its parameters is left to the ``c3d`` package (pure Python, it raises, never crashes).
    """
    start = (raw[0] - 1) * 512  # byte 1: the parameter section's 512-byte block, 1-based
    if raw[0] < 2 or start + 4 > len(raw):
        raise PerfcapError(f"{path}: not a readable C3D file (parameter section at block {raw[0]} is "
                           "outside the file)")
    processor = _PROCESSORS.get(raw[start + 3])
    if processor is None:
        raise PerfcapError(f"{path}: not a readable C3D file (unknown processor type {raw[start + 3]}; "
                           "expected 84 Intel, 85 DEC or 86 MIPS)")
    e = ">" if processor == "MIPS" else "<"  # DEC stores integers little-endian like Intel
    words = struct.unpack_from(e + "12H", raw, 0)
    points, analog, first, last, data_block = words[1], words[2], words[3], words[4], words[8]
    # the header's scale (words 7-8): negative means 4-byte floats; only its sign bit is needed, whose
    # byte depends on the float format (IEEE little- or big-endian, DEC's swapped words)
    value_bytes = 4 if raw[{"Intel": 15, "DEC": 13, "MIPS": 12}[processor]] & 0x80 else 2

    params, unsafe = _c3d_parameters(raw, start, e)
    frames = last - first + 1 if last >= first else 0
    if last == 65535 and processor != "DEC":
        # The 16-bit header saturates on long takes. The count is then in POINT:FRAMES (an unsigned 16-bit
        # or a float), POINT:LONG_FRAMES (float or 32-bit) or TRIAL:ACTUAL_END_FIELD (a 32-bit frame number
        # in two 16-bit words, Vicon's way): the largest, as the c3d package reads it.
        for key in ("POINT:FRAMES", "POINT:LONG_FRAMES", "TRIAL:ACTUAL_END_FIELD"):
            typ, dims, data = params.get(key, (0, (), b""))
            if key == "TRIAL:ACTUAL_END_FIELD" and typ == 2 and len(data) >= 4:
                lo, hi = struct.unpack_from(e + "2H", data)
                v = float(lo + (hi << 16)) - first + 1
            elif typ == 2 and len(data) >= 2:
                v = float(struct.unpack_from(e + ("I" if len(data) >= 4 and key == "POINT:LONG_FRAMES" else "H"),
                                             data)[0])
            elif typ == 4 and len(data) >= 4:
                v = struct.unpack_from(e + "f", data)[0]
            else:
                continue
            frames = max(frames, int(v) if np.isfinite(v) and 0 < v < 2**31 else 0)
    for key in ("POINT:USED", "ANALOG:USED"):
        typ, dims, data = params.get(key, (2, (), b"\0\0"))
        if not unsafe and typ == 2 and struct.unpack_from(e + "h", data)[0] < 0:
            unsafe = f"{key} is negative"
    # ezc3d sizes each frame's analog sub-frames by ANALOG:RATE / POINT:RATE, whatever the header says:
    # a damaged rate (1e9) makes it allocate gigabytes of empty sub-frames for a 2 KB file
    rates = [_c3d_float(params[k][2], processor) if params.get(k, (0,))[0] == 4 and len(params[k][2]) >= 4 else None
             for k in ("ANALOG:RATE", "POINT:RATE")]
    if not unsafe and rates[0] is not None and rates[0] != 0:
        per_frame = rates[0] / rates[1] if rates[1] else math.inf
        if not (np.isfinite(per_frame) and 0 < per_frame <= 65535 and frames * per_frame <= 4 * size):
            unsafe = f"ANALOG:RATE {rates[0]:g} Hz against POINT:RATE {rates[1]} Hz"
    data_start = (data_block - 1) * 512
    if data_block < 1 or data_start > size:
        raise PerfcapError(f"{path}: not a readable C3D file (data section at block {data_block} is outside "
                           "the file)")
    return _C3dLayout(processor, frames, data_start, (4 * points + analog) * value_bytes, unsafe)


def _c3d_float(data: bytes, processor: str) -> float:
    """A 4-byte float in the file's format: IEEE little- or big-endian, or DEC (its 16-bit words
    swapped, 4 times the IEEE value)."""
    if processor == "DEC":
        return struct.unpack("<f", data[2:4] + data[0:2])[0] / 4.0
    return struct.unpack(("<" if processor == "Intel" else ">") + "f", data[:4])[0]


def _c3d_parameters(raw: bytes, start: int, e: str) -> tuple[dict[str, tuple[int, tuple[int, ...], bytes]], str]:
    """The parameter section's ``{"GROUP:NAME": (type, dims, data bytes)}`` and, where an entry is
    malformed for ezc3d, why ("" when none is)."""
    params: dict[str, tuple[int, tuple[int, ...], bytes]] = {}
    entries: list[tuple[int, str, int, tuple[int, ...], bytes]] = []
    groups: dict[int, str] = {}
    # entries are linked by offsets up to the section's last block (byte 3 says how many); past it lies
    # the data, where a stale link must not be followed
    end = min(len(raw), start + 512 * max(raw[start + 2], 1))
    pos = start + 4
    while pos + 2 <= end:
        n_chars, group = struct.unpack_from("bb", raw, pos)
        if n_chars == 0 or group == 0:
            break
        name_end = pos + 2 + abs(n_chars)
        if name_end + 2 > end:
            return params, f"entry at byte {pos} runs past the parameter section"
        name = raw[pos + 2:name_end].decode("latin-1").strip().upper()
        step = struct.unpack_from(e + "h", raw, name_end)[0]
        body = name_end + 2
        if group < 0:
            groups[-group] = name
            desc = body
        else:
            if body + 2 > end:
                return params, f"parameter {name} runs past the parameter section"
            typ, ndim = struct.unpack_from("bB", raw, body)
            # the format allows 7 dimensions; text needs one (ezc3d crashes on a text scalar)
            if typ not in (-1, 1, 2, 4) or ndim > 7 or (typ == -1 and ndim == 0):
                return params, f"parameter {name} has type {typ} and {ndim} dimensions"
            dims = tuple(raw[body + 2:body + 2 + ndim])
            desc = body + 2 + ndim + abs(typ) * math.prod(dims)
            entries.append((group, name, typ, dims, raw[body + 2 + ndim:desc]))
        # the description: a signed length (ezc3d reads -1 as 4 G characters)
        if desc >= end or raw[desc] > 127 or desc + 1 + raw[desc] > end:
            return params, f"entry {name} runs past the parameter section"
        if step == 0:
            break
        if step < 0 or name_end + step < desc + 1 + raw[desc]:
            return params, f"entry {name} points backwards or into itself"
        pos = name_end + step
    for group, name, typ, dims, data in entries:
        params[f"{groups.get(group, group)}:{name}"] = (typ, dims, data)
    for key, (types, least) in _EZC3D_EXPECTS.items():
        typ, dims, data = params.get(key, (types[0], (1,), b"\0" * 4))
        if typ not in types or (typ == -1 and not dims) or len(data) < least * abs(typ):
            return params, f"parameter {key} of type {typ} and dimensions {dims}"
    return params, ""


def _read_ezc3d(path: Path) -> tuple[list[str], np.ndarray, np.ndarray, str, float]:
    import ezc3d
    c = ezc3d.c3d(str(path))
    pts = c["data"]["points"]  # [4, markers, frames]
    n = pts.shape[1]
    par = c["parameters"]["POINT"]
    labels = list(par["LABELS"]["value"]) if "LABELS" in par else []
    for extra in ("LABELS2", "LABELS3", "LABELS4"):
        if extra in par:
            labels += list(par[extra]["value"])
    labels = (labels + [f"M{i:03d}" for i in range(len(labels), n)])[:n]
    units = par["UNITS"]["value"][0] if "UNITS" in par and len(par["UNITS"]["value"]) else "mm"
    rate = float(np.asarray(par["RATE"]["value"]).ravel()[0]) if "RATE" in par else float(
        c["header"]["points"]["frame_rate"])
    xyz = np.transpose(pts[:3], (2, 1, 0))
    meta = c["data"].get("meta_points", {})
    res = np.transpose(meta["residuals"][0], (1, 0)) if "residuals" in meta else None
    return labels, xyz, res, units, rate


def _read_c3dpkg(path: Path) -> tuple[list[str], np.ndarray, np.ndarray, str, float]:
    import c3d as c3dpkg
    with open(path, "rb") as h, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = c3dpkg.Reader(h)
        frames = [p[:, :4].copy() for _, p, _ in r.read_frames()]
        labels = [str(s) for s in r.point_labels]
        units_p = r.get("POINT:UNITS")
        units = units_p.string_value.strip() if units_p is not None else "mm"
        rate = float(r.point_rate)
    n = frames[0].shape[0] if frames else len(labels)
    arr = np.stack(frames) if frames else np.zeros((0, n, 4))
    labels = (labels + [f"M{i:03d}" for i in range(len(labels), n)])[:n]
    return labels, arr[..., :3], arr[..., 3], units, rate


def _c3d_head(p: Path) -> tuple[bytes, _C3dLayout]:
    """A C3D file's header and parameter section (everything before its frames, never the frames) and
    what they say (:func:`_c3d_layout`); a file whose frames are not all there is refused."""
    try:
        size = p.stat().st_size
        with open(p, "rb") as h:
            head = h.read(512)
            if len(head) < 512 or head[1] != 0x50:
                raise PerfcapError(f"{p}: not a C3D file (too short or no C3D header: byte 2 must be 0x50)")
            h.seek(max(0, (head[0] - 1) * 512 + 3))
            mips = h.read(1) == b"\x56"  # the parameter section's processor byte: 86 is MIPS, big-endian
            data_block = struct.unpack_from(">H" if mips else "<H", head, 16)[0]
            h.seek(0)
            raw = h.read(max(512, (head[0] - 1) * 512 + 512 * 255, (data_block - 1) * 512))
    except FileNotFoundError:
        raise no_such(p) from None
    except IsADirectoryError:
        raise PerfcapError(f"{p}: is a folder, not a C3D file") from None
    layout = _c3d_layout(p, raw, size)
    present = (size - layout.data_start) // layout.frame_bytes if layout.frame_bytes else layout.frames
    if present < layout.frames:
        raise PerfcapError(f"{p}: truncated C3D file: {present} of {layout.frames} frames present")
    return raw, layout


def read_c3d(path: str | os.PathLike, up: str = "z") -> MarkerTake:
    """Read a C3D file's labelled points: cm, Y up (``up`` is the file's up axis, ``'z'`` for Vicon)."""
    path = Path(path)
    _, layout = _c3d_head(path)
    errors = []
    got = None
    # ezc3d refuses the MIPS (SGI) variant and crashes on a malformed parameter; the c3d package reads both
    readers = (_read_c3dpkg,) if layout.processor == "MIPS" or layout.ezc3d_unsafe else (_read_ezc3d, _read_c3dpkg)
    for reader in readers:
        try:
            with open(os.devnull, "w") as null, contextlib.redirect_stdout(null):
                got = reader(path)
            labels, xyz, res, units, rate = got
            if xyz.shape[0] < layout.frames or xyz.shape[1] != len(labels):
                raise ValueError(f"{xyz.shape[0]} of {layout.frames} frames read")
            # ezc3d reads a long take's last 512-byte block of padding as frames too
            xyz, res = xyz[:layout.frames], None if res is None else res[:layout.frames]
            break
        except Exception as e:  # noqa: BLE001 - the libraries raise many types on bad files
            got = None
            errors.append(f"{reader.__name__[6:]}: {type(e).__name__}: {str(e)[:200]}".strip())
    if got is None:
        raise PerfcapError(f"{path}: cannot read this C3D file (truncated, corrupt or an unsupported variant; "
                           + "; ".join(errors) + ")")
    return _finish(path, labels, xyz, res, units, rate, up)


# ---------------------------------------------------------------- project formats

def _read_npz(path: Path) -> MarkerTake:
    from perfcap.anim.io import read_npz

    z = read_npz(path, "a marker npz file")
    lacks = [k for k in ("names", "positions", "missing", "rate_hz") if k not in z]
    if lacks:
        raise PerfcapError(f"{path}: marker npz lacks {', '.join(lacks)} (needs names, positions, missing, rate_hz)")
    names, pos, miss, rate = z["names"], z["positions"], z["missing"], z["rate_hz"]
    if names.ndim != 1 or names.dtype.kind not in "US":
        raise PerfcapError(f"{path}: names must be [markers] text")
    if pos.dtype.kind not in "fiu" or miss.dtype.kind not in "biu":
        raise PerfcapError(f"{path}: positions must be numbers and missing booleans, got {pos.dtype} and {miss.dtype}")
    if pos.ndim != 3 or pos.shape[1:] != (len(names), 3) or miss.shape != pos.shape[:2]:
        raise PerfcapError(f"{path}: positions must be [frames, {len(names)}, 3] and missing [frames, markers]")
    if rate.size != 1 or rate.dtype.kind not in "fiu":
        raise PerfcapError(f"{path}: rate_hz must be one number")
    miss = miss.astype(bool)
    pos = pos.astype(np.float64)
    return _finish(path, [str(s) for s in names], np.where(miss[..., None], 0.0, pos), None, "cm",
                   float(rate.reshape(-1)[0]), "y")


def _write_npz(path: Path, take: MarkerTake) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as h:
            np.savez_compressed(h, names=np.array(take.names, dtype=str), positions=take.positions.astype(np.float32),
                                missing=take.missing, rate_hz=np.float64(take.rate_hz))


def _read_csv(path: Path) -> MarkerTake:
    """CSV: header ``frame,time_s,NAME.x,NAME.y,NAME.z,...``; cm, Y up; empty cells are missing."""
    from perfcap.anim.io import read_text

    try:
        rows = list(csv.reader(io.StringIO(read_text(path, "a marker CSV file"), newline="")))
    except csv.Error as e:  # a NUL byte, an unclosed quote at the end
        raise PerfcapError(f"{path}: not a marker CSV file ({e})") from None
    if not rows or len(rows[0]) < 5 or rows[0][:2] != ["frame", "time_s"] or (len(rows[0]) - 2) % 3:
        raise PerfcapError(f"{path}: line 1: expected a header 'frame,time_s,NAME.x,NAME.y,NAME.z,...'")
    cols = rows[0][2:]
    names = [c[:-2] for c in cols[::3]]
    # every row's length first: the array is then no bigger than the cells the file holds (a damaged
    # header of 7,000 columns over 20,000 short rows asked for 1 GB)
    for i, row in enumerate(rows[1:]):
        if len(row) != len(rows[0]):
            raise PerfcapError(f"{path}: line {i + 2}: {len(row)} fields, header has {len(rows[0])}")
    data = np.full((len(rows) - 1, len(cols)), np.nan)
    times = np.zeros(len(rows) - 1)
    for i, row in enumerate(rows[1:]):
        try:
            times[i] = float(row[1])
            data[i] = [float(v) if v.strip() else np.nan for v in row[2:]]
        except ValueError:
            raise PerfcapError(f"{path}: line {i + 2}: not a number") from None
    span = float(times[-1] - times[0]) if len(times) > 1 else 0.0
    rate = (len(times) - 1) / span if span > 0 else 0.0
    if not rate > 0:
        raise PerfcapError(f"{path}: needs at least two frames with increasing time_s to know the rate")
    return _finish(path, names, data.reshape(len(times), len(names), 3), None, "cm", rate, "y")


def _write_csv(path: Path, take: MarkerTake) -> None:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["frame", "time_s"] + [f"{n}.{a}" for n in take.names for a in "xyz"])
    for f in range(take.num_frames):
        vals = ["" if take.missing[f, m] else f"{v:.4f}" for m in range(take.num_markers) for v in take.positions[f, m]]
        w.writerow([f, f"{f / take.rate_hz:.9f}"] + vals)
    with atomic_path(path) as tmp:
        tmp.write_text(buf.getvalue())


def _read_trc(path: Path, up: str) -> MarkerTake:
    from perfcap.anim.io import read_text

    lines = read_text(path, "a TRC file").splitlines()
    if len(lines) < 5 or not lines[0].startswith("PathFileType"):
        raise PerfcapError(f"{path}: line 1: not a TRC file (expected 'PathFileType')")
    keys, vals = lines[1].split("\t"), lines[2].split("\t")
    meta = dict(zip([k.strip() for k in keys], [v.strip() for v in vals]))
    try:
        rate = float(meta["DataRate"])
        n_markers = int(meta["NumMarkers"])
    except (KeyError, ValueError):
        raise PerfcapError(f"{path}: line 3: needs DataRate and NumMarkers values") from None
    names = [n.strip() for n in lines[3].split("\t")[2:] if n.strip()]
    if len(names) != n_markers:
        raise PerfcapError(f"{path}: line 4: {len(names)} marker names, NumMarkers says {n_markers}")
    # short lines are padded with missing values: no more of them than the file has characters (each
    # value written takes one at least), or a damaged file of a few KB pads to gigabytes
    n_rows = sum(1 for line in lines[5:] if line.strip())
    if n_rows * 3 * n_markers > 2 * sum(len(line) + 1 for line in lines[5:]) + 3 * n_markers:
        raise PerfcapError(f"{path}: data lines far shorter than NumMarkers ({n_markers}) says")
    rows = []
    for i, line in enumerate(lines[5:], start=6):
        if not line.strip():
            continue
        f = line.split("\t")
        f += [""] * (2 + 3 * n_markers - len(f))
        try:
            rows.append([float(v) if v.strip() else np.nan for v in f[2:2 + 3 * n_markers]])
        except ValueError:
            raise PerfcapError(f"{path}: line {i}: not a number") from None
    data = np.array(rows, dtype=np.float64).reshape(len(rows), n_markers, 3)
    return _finish(path, names, data, None, meta.get("Units", "mm"), rate, up)


def _write_trc(path: Path, take: MarkerTake) -> None:
    n, f = take.num_markers, take.num_frames
    out = [f"PathFileType\t4\t(X/Y/Z)\t{path.name}",
           "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
           f"{take.rate_hz:.6g}\t{take.rate_hz:.6g}\t{f}\t{n}\tmm\t{take.rate_hz:.6g}\t1\t{f}",
           "Frame#\tTime\t" + "\t\t\t".join(take.names) + "\t\t",
           "\t\t" + "\t".join(f"{a}{i + 1}" for i in range(n) for a in "XYZ"), ""]
    mm = take.positions * 10.0
    for i in range(f):
        vals = ["" if take.missing[i, m] else f"{v:.3f}" for m in range(n) for v in mm[i, m]]
        out.append("\t".join([str(i + 1), f"{i / take.rate_hz:.9f}"] + vals))
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(out) + "\n")


def read_markers(path: str | os.PathLike, up: str | None = None) -> MarkerTake:
    """Read a marker take from ``.c3d``, ``.npz``, ``.csv`` or ``.trc``; returns cm, Y up.

    ``up``: the file's up axis, ``'z'``, ``'y'`` or ``'x'``; default ``'z'`` for C3D, ``'y'`` for TRC (npz/csv
    are always the project's cm, Y up).
    """
    p = Path(path)
    suffix = p.suffix.lower()
    if not p.exists():
        raise PerfcapError(f"{p}: no such file")
    if p.is_dir():
        raise PerfcapError(f"{p}: is a folder, not a marker file")
    if suffix == ".c3d":
        return read_c3d(p, up or "z")
    if suffix == ".npz":
        return _read_npz(p)
    if suffix == ".csv":
        return _read_csv(p)
    if suffix == ".trc":
        return _read_trc(p, up or "y")
    raise PerfcapError(f"{p}: unknown marker file type {suffix!r} (expected .c3d, .npz, .csv or .trc)")


def write_markers(path: str | os.PathLike, take: MarkerTake, inputs: tuple = ()) -> Path:
    """Write a take as ``.npz``, ``.csv`` or ``.trc`` (atomically, never over one of ``inputs``)."""
    p = Path(path)
    for inp in inputs:
        if Path(inp).exists() and p.exists() and os.path.samefile(inp, p):
            raise PerfcapError(f"refusing to write over the input file {inp}")
    suffix = p.suffix.lower()
    writers = {".npz": _write_npz, ".csv": _write_csv, ".trc": _write_trc}
    if suffix not in writers:
        raise PerfcapError(f"{p}: cannot write marker file type {suffix!r} (use .npz, .csv or .trc)")
    writers[suffix](p, take)
    return p


# ---------------------------------------------------------------- labels to layout

def map_to_layout(take: MarkerTake, layout) -> tuple[np.ndarray, np.ndarray]:
    """Match a take's labels to a :class:`~perfcap.body.layout.Layout`'s marker names.

    Case-insensitive, after prefix stripping; the first take marker with a label wins when labels repeat.
    Layout markers with no label are missing in every frame; labels the layout lacks are ignored.
    Returns positions ``[frames, layout_markers, 3]`` (cm, 0 where missing) and missing
    ``[frames, layout_markers]`` bool. No label matching at all is a :class:`PerfcapError`.
    """
    m_idx, t_idx = layout_columns(take.names, layout)
    pos = np.zeros((take.num_frames, layout.num_markers, 3))
    miss = np.ones((take.num_frames, layout.num_markers), dtype=bool)
    pos[:, m_idx], miss[:, m_idx] = take.positions[:, t_idx], take.missing[:, t_idx]
    return pos, miss


# ---------------------------------------------------------------- streaming

def layout_columns(names: list[str], layout) -> tuple[np.ndarray, np.ndarray]:
    """Which take marker fills which layout marker (:func:`map_to_layout`'s matching): ``(layout index,
    take index)`` arrays. No label matching at all is a :class:`PerfcapError`."""
    index: dict[str, int] = {}
    for i, n in enumerate(names):
        index.setdefault(strip_prefix(n).upper(), i)
    pairs = [(m, index[n.upper()]) for m, n in enumerate(layout.names) if n.upper() in index]
    if not pairs:
        shown = ", ".join(names[:60]) + (" ..." if len(names) > 60 else "")
        raise PerfcapError(f"no marker label matches the layout ({', '.join(layout.names[:8])}, ...); "
                           f"the take has: {shown or 'no labels'}")
    m_idx, t_idx = (np.array(c, dtype=np.int64) for c in zip(*pairs))
    return m_idx, t_idx


def _text(params: dict, key: str) -> list[str]:
    typ, dims, data = params.get(key, (-1, (), b""))
    if typ != -1 or not dims:
        return []
    width, n = dims[0], math.prod(dims[1:]) if len(dims) > 1 else 1
    return [data[i * width:(i + 1) * width].decode("latin-1").strip() for i in range(n)]


def _number(params: dict, key: str, e: str) -> float | None:
    typ, _, data = params.get(key, (0, (), b""))
    if typ == 4 and len(data) >= 4:
        return struct.unpack_from(e + "f", data)[0]
    if typ == 2 and len(data) >= 2:
        return float(struct.unpack_from(e + "h", data)[0])
    return None


class TakeFrames:
    """A take's markers in the model layout's order, read by frame ranges: :meth:`read` ``(start, stop)``
    gives positions ``[n, M, 3]`` cm (0 where missing) and ``missing [n, M]``. This one holds arrays;
    a file read on demand (:class:`C3dFrames`) solves an hours-long take in bounded memory."""

    def __init__(self, positions: np.ndarray, missing: np.ndarray):
        self.positions, self.missing = positions, missing

    def __len__(self) -> int:
        return len(self.positions)

    def read(self, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
        return self.positions[start:stop], self.missing[start:stop]


class JoinedFrames(TakeFrames):
    """Takes laid end to end as one, each read on demand from its own :class:`TakeFrames`: what an actor
    is calibrated on from several takes of one capture day (:func:`perfcap.body.actor.calibrate_actor`)."""

    def __init__(self, parts: list[TakeFrames]):
        self.parts = list(parts)
        self.starts = np.cumsum([0] + [len(t) for t in self.parts])  # [P + 1] first frame of each part

    def __len__(self) -> int:
        return int(self.starts[-1])

    def read(self, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
        stop = min(stop, len(self))
        ps, ms = [], []
        for t, s0, s1 in zip(self.parts, self.starts[:-1], self.starts[1:]):
            a, b = max(start, s0), min(stop, s1)
            if a < b:
                p, m = t.read(int(a - s0), int(b - s0))
                ps.append(p)
                ms.append(m)
        return (np.concatenate(ps), np.concatenate(ms)) if ps else self.parts[0].read(0, 0)


def join_takes(takes: list[tuple[TakeFrames, float]], names: list = ()) -> tuple[TakeFrames, float]:
    """``(take, rate_hz)`` pairs as one take (:class:`JoinedFrames`) and its rate; takes of another rate
    are a user error naming them (``names``: the takes' files, for the message)."""
    rate = takes[0][1]
    other = [str(n) for n, (_, r) in zip(names or range(len(takes)), takes) if abs(r - rate) > 1e-3]
    if other:
        raise PerfcapError(f"takes calibrated together must share a frame rate: {', '.join(other)} not at "
                           f"{rate:g} Hz like the first")
    return (takes[0][0] if len(takes) == 1 else JoinedFrames([t for t, _ in takes])), rate


class C3dFrames(TakeFrames):
    """A C3D take read frame range by frame range from disk, in a model layout's marker order: what
    ``perfcap body solve`` streams an hours-long take from, holding one chunk of it at a time.

    :meth:`read` ``(start, stop)`` gives positions ``[n, M, 3]`` cm, Y up (0 where missing) and
    ``missing [n, M]`` exactly as :func:`read_c3d` followed by :func:`map_to_layout` would. Intel and MIPS
    files with float or integer points; :meth:`open` returns ``None`` for what only the libraries read
    (DEC floats), which are then read whole.
    """

    def __init__(self, path: Path, layout, up: str, c3d: _C3dLayout, names: list[str], dtype: np.dtype,
                 values: int, points: int, scale: float, unit_cm: float, rate_hz: float):
        self.path, self.up, self.c3d, self.names, self.rate_hz = path, up, c3d, names, rate_hz
        self.dtype, self.values, self.points, self.scale, self.unit_cm = dtype, values, points, scale, unit_cm
        self.num_markers = layout.num_markers
        self.m_idx, self.t_idx = layout_columns(names, layout)

    @classmethod
    def open(cls, path: str | os.PathLike, layout, up: str = "z") -> "C3dFrames | None":
        p = Path(path)
        raw, lay = _c3d_head(p)
        if lay.processor == "DEC":
            return None
        e = ">" if lay.processor == "MIPS" else "<"
        words = struct.unpack_from(e + "12H", raw, 0)
        points, analog = words[1], words[2]
        value_bytes = lay.frame_bytes // max(1, 4 * points + analog)
        params, _ = _c3d_parameters(raw, (raw[0] - 1) * 512, e)
        labels = []
        for key in ("POINT:LABELS", "POINT:LABELS2", "POINT:LABELS3", "POINT:LABELS4"):
            labels += _text(params, key)
        labels = (labels + [f"M{i:03d}" for i in range(len(labels), points)])[:points]
        units = (_text(params, "POINT:UNITS") or ["mm"])[0]
        rate = _number(params, "POINT:RATE", e)
        if rate is None:
            rate = struct.unpack_from(e + "f", raw, 20)[0]
        scale = _number(params, "POINT:SCALE", e)
        if scale is None:
            scale = struct.unpack_from(e + "f", raw, 12)[0]
        if not np.isfinite(rate) or rate <= 0:
            raise PerfcapError(f"{p}: invalid frame rate {rate}")
        dtype = np.dtype(e + ("f4" if value_bytes == 4 else "i2"))
        return cls(p, layout, up, lay, labels, dtype, 4 * points + analog, points,
                   1.0 if value_bytes == 4 else abs(scale), _unit_scale(units, str(p)), float(rate))

    def __len__(self) -> int:
        return self.c3d.frames

    def read(self, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
        start, stop = max(0, start), min(len(self), stop)
        n = max(0, stop - start)
        with open(self.path, "rb") as h:
            h.seek(self.c3d.data_start + start * self.c3d.frame_bytes)
            v = np.fromfile(h, dtype=self.dtype, count=n * self.values)
        if len(v) < n * self.values:
            raise PerfcapError(f"{self.path}: truncated C3D file: frames {start}..{stop} not all present")
        pts = v.reshape(n, self.values)[:, :4 * self.points].reshape(n, self.points, 4)[:, self.t_idx]
        xyz = pts[..., :3].astype(np.float64) * self.scale
        # positions are float32 here: a value beyond its range (a damaged scale) is as missing as NaN
        big = ~np.all(np.abs(xyz * self.unit_cm) < np.finfo(np.float32).max, axis=-1)
        miss_t = big | np.all(xyz == 0.0, axis=-1) | (pts[..., 3] < 0)
        pos_t = np.where(miss_t[..., None], 0.0, to_y_up(xyz * self.unit_cm, self.up))
        pos = np.zeros((n, self.num_markers, 3), np.float32)
        miss = np.ones((n, self.num_markers), dtype=bool)
        pos[:, self.m_idx], miss[:, self.m_idx] = pos_t, miss_t
        return pos, miss


def take_frames(path: str | os.PathLike, layout, up: str | None = None, whole: bool = False
                ) -> tuple[TakeFrames, float]:
    """A take to solve in ``layout``'s marker order and its rate (Hz): a C3D read from disk chunk by chunk
    (:class:`C3dFrames`, bounded memory for any length) unless ``whole``; other files, and C3D variants
    only the libraries read, whole (:func:`read_markers`, :func:`map_to_layout`)."""
    if Path(path).suffix.lower() == ".c3d" and not whole:
        frames = _naming(path, lambda: C3dFrames.open(path, layout, up or "z"))
        if frames is not None:
            return frames, frames.rate_hz
    take = read_markers(path, up)
    return TakeFrames(*_naming(path, lambda: map_to_layout(take, layout))), take.rate_hz


def _naming(path, make):
    """``make()``, its label-matching error prefixed with the take's file (the error is about the file)."""
    try:
        return make()
    except PerfcapError as e:
        if str(path) in str(e):
            raise
        raise PerfcapError(f"{path}: {e}") from None
