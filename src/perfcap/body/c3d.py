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
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from perfcap.anim.io import atomic_path
from perfcap.errors import PerfcapError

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


def _expected_frames(path: Path) -> int | None:
    """Frame count the file's header announces (read with the ``c3d`` package), None if unknown.

    The header's first/last frame words are 16-bit; where the last one is saturated the (32-bit)
    ``POINT:FRAMES`` parameter is used when present.
    """
    try:
        import c3d as c3dpkg
        with open(path, "rb") as h, warnings.catch_warnings():
            warnings.simplefilter("ignore")
            r = c3dpkg.Reader(h)
            first, last = int(r.header.first_frame), int(r.header.last_frame)
            if 0 < last < 65535 and last >= first:
                return last - first + 1
            par = r.get("POINT:FRAMES")
            return int(par.int32_value) if par is not None else None
    except Exception:  # noqa: BLE001 - only a consistency check
        return None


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


def read_c3d(path: str | os.PathLike, up: str = "z") -> MarkerTake:
    """Read a C3D file's labelled points: cm, Y up (``up`` is the file's up axis, ``'z'`` for Vicon)."""
    path = Path(path)
    try:
        head = path.read_bytes()[:512]
    except FileNotFoundError:
        raise PerfcapError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise PerfcapError(f"{path}: is a folder, not a C3D file") from None
    if len(head) < 512 or head[1] != 0x50:
        raise PerfcapError(f"{path}: not a C3D file (too short or no C3D header: byte 2 must be 0x50)")
    errors = []
    got = None
    for reader in (_read_ezc3d, _read_c3dpkg):
        try:
            with open(os.devnull, "w") as null, contextlib.redirect_stdout(null):
                got = reader(path)
            break
        except Exception as e:  # noqa: BLE001 - the libraries raise many types on bad files
            errors.append(f"{reader.__name__[6:]}: {e}".strip())
    if got is None:
        raise PerfcapError(f"{path}: cannot read this C3D file (truncated, corrupt or an unsupported variant; "
                           + "; ".join(errors) + ")")
    labels, xyz, res, units, rate = got
    expected = _expected_frames(path)
    if expected is not None and xyz.shape[0] < expected:
        raise PerfcapError(f"{path}: truncated C3D file: {xyz.shape[0]} of {expected} frames present")
    return _finish(path, labels, xyz, res, units, rate, up)


# ---------------------------------------------------------------- project formats

def _read_npz(path: Path) -> MarkerTake:
    try:
        with np.load(path, allow_pickle=False) as z:
            names = [str(s) for s in z["names"]]
            pos = np.asarray(z["positions"], dtype=np.float64)
            miss = np.asarray(z["missing"], dtype=bool)
            rate = float(z["rate_hz"])
    except KeyError as e:
        raise PerfcapError(f"{path}: marker npz lacks {e} (needs names, positions, missing, rate_hz)") from None
    except (ValueError, OSError, EOFError) as e:
        raise PerfcapError(f"{path}: not a readable npz file ({e})") from None
    if pos.ndim != 3 or pos.shape[1:] != (len(names), 3) or miss.shape != pos.shape[:2]:
        raise PerfcapError(f"{path}: positions must be [frames, {len(names)}, 3] and missing [frames, markers]")
    return _finish(path, names, np.where(miss[..., None], 0.0, pos), None, "cm", rate, "y")


def _write_npz(path: Path, take: MarkerTake) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as h:
            np.savez_compressed(h, names=np.array(take.names, dtype=str), positions=take.positions.astype(np.float32),
                                missing=take.missing, rate_hz=np.float64(take.rate_hz))


def _read_csv(path: Path) -> MarkerTake:
    """CSV: header ``frame,time_s,NAME.x,NAME.y,NAME.z,...``; cm, Y up; empty cells are missing."""
    with open(path, newline="") as h:
        rows = list(csv.reader(h))
    if not rows or len(rows[0]) < 5 or rows[0][:2] != ["frame", "time_s"] or (len(rows[0]) - 2) % 3:
        raise PerfcapError(f"{path}: line 1: expected a header 'frame,time_s,NAME.x,NAME.y,NAME.z,...'")
    cols = rows[0][2:]
    names = [c[:-2] for c in cols[::3]]
    data = np.full((len(rows) - 1, len(cols)), np.nan)
    times = np.zeros(len(rows) - 1)
    for i, row in enumerate(rows[1:]):
        if len(row) != len(rows[0]):
            raise PerfcapError(f"{path}: line {i + 2}: {len(row)} fields, header has {len(rows[0])}")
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
    lines = path.read_text(errors="replace").splitlines()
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
    index: dict[str, int] = {}
    for i, n in enumerate(take.names):
        index.setdefault(strip_prefix(n).upper(), i)
    f = take.num_frames
    pos = np.zeros((f, layout.num_markers, 3))
    miss = np.ones((f, layout.num_markers), dtype=bool)
    found = 0
    for m, name in enumerate(layout.names):
        i = index.get(name.upper())
        if i is None:
            continue
        found += 1
        pos[:, m] = take.positions[:, i]
        miss[:, m] = take.missing[:, i]
    if found == 0:
        shown = ", ".join(take.names[:60]) + (" ..." if take.num_markers > 60 else "")
        raise PerfcapError(f"no marker label matches the layout ({', '.join(layout.names[:8])}, ...); "
                           f"the take has: {shown or 'no labels'}")
    return pos, miss
