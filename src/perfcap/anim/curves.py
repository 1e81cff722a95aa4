"""Named animation curves: ``[frames, channels]`` values at a frame rate, read and written as JSON or CSV/TSV.

JSON layout (``perfcap.curves/1``)::

    {"format": "perfcap.curves/1", "fps": 30.0, "frames": 90, "names": ["jawOpen", ...],
     "curves": {"jawOpen": [0.0, 0.1, ...], ...}, "metadata": {...}}

CSV/TSV layout: a header ``time,<name>,<name>...`` then one row per frame, ``time`` in seconds (``k / fps``).
Generic: used by every stage that writes curves.
"""

from __future__ import annotations

import csv
import io
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np

from perfcap.anim.filters import interp_frames
from perfcap.anim.io import atomic_path
from perfcap.errors import PerfcapError, no_such

FORMAT = "perfcap.curves/1"


@dataclass
class Curves:
    """``values`` ``[frames, len(names)]`` float, sampled at ``fps`` Hz, frame ``k`` at ``k / fps`` s."""

    names: list[str]
    values: np.ndarray
    fps: float
    metadata: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.values = np.asarray(self.values, dtype=np.float32).reshape(-1, len(self.names))

    @property
    def duration(self) -> float:
        return len(self.values) / self.fps

    def __getitem__(self, name: str) -> np.ndarray:
        try:
            return self.values[:, self.names.index(name)]
        except ValueError:
            raise PerfcapError(f"no curve named {name!r} (have {', '.join(self.names)})") from None

    def resample(self, fps: float) -> "Curves":
        """Linear resampling to another frame rate (same duration)."""
        n = int(round(self.duration * fps))
        if len(self.values) == 0 or n == 0:
            return Curves(self.names, np.zeros((n, len(self.names))), fps, dict(self.metadata))
        t_new = np.arange(n) / fps
        t_old = np.arange(len(self.values)) / self.fps
        v = interp_frames(self.values, t_old, t_new)
        return Curves(self.names, v, fps, dict(self.metadata))


_ROWS = 65536  # frames formatted at a time: an hours-long take is written without a copy of it as text


def write_json(c: Curves, fh: TextIO, decimals: int = 4) -> None:
    """``c`` as the curves JSON document, written to ``fh`` a block of frames at a time."""
    head = {"format": FORMAT, "fps": float(c.fps), "frames": int(len(c.values)), "names": list(c.names)}
    fh.write(json.dumps(head)[:-1] + ', "curves": {')
    for i, n in enumerate(c.names):
        fh.write((", " if i else "") + json.dumps(n) + ": [")
        for r0 in range(0, len(c.values), _ROWS):
            block = np.round(c.values[r0:r0 + _ROWS, i].astype(float), decimals).tolist()
            fh.write((", " if r0 else "") + json.dumps(block)[1:-1])
        fh.write("]")
    fh.write('}, "metadata": ' + json.dumps(c.metadata) + "}")


def write_csv(c: Curves, fh: TextIO, delimiter: str = ",", decimals: int = 4) -> None:
    """``c`` as a table, a ``time`` column (s) then one per curve, written to ``fh`` a block at a time."""
    w = csv.writer(fh, delimiter=delimiter, lineterminator="\n")
    w.writerow(["time"] + list(c.names))
    for r0 in range(0, len(c.values), _ROWS):
        w.writerows([f"{k / c.fps:.6f}"] + [f"{x:.{decimals}f}" for x in row]
                    for k, row in enumerate(c.values[r0:r0 + _ROWS].tolist(), start=r0))


def to_json(c: Curves, decimals: int = 4) -> str:
    buf = io.StringIO()
    write_json(c, buf, decimals)
    return buf.getvalue()


def to_csv(c: Curves, delimiter: str = ",", decimals: int = 4) -> str:
    buf = io.StringIO()
    write_csv(c, buf, delimiter, decimals)
    return buf.getvalue()


def write(c: Curves, path: str | os.PathLike, fmt: str | None = None, inputs=()) -> Path:
    """Write curves as ``json``, ``csv`` or ``tsv`` (default from the suffix), atomically, streamed."""
    fmt = fmt or Path(path).suffix.lstrip(".").lower() or "json"
    if fmt not in ("json", "csv", "tsv"):
        raise PerfcapError(f"unknown curve format {fmt!r} (json, csv, tsv)")
    with atomic_path(path, inputs) as tmp, open(tmp, "w") as fh:
        if fmt == "json":
            write_json(c, fh)
        else:
            write_csv(c, fh, "," if fmt == "csv" else "\t")
    return Path(path)


def read(path: str | os.PathLike) -> Curves:
    """Read curves written by :func:`write` (JSON, CSV or TSV); clear errors on malformed files."""
    from perfcap.anim.io import read_text

    p = Path(path)
    if not p.is_file():
        raise no_such(p, hint="a curves file")
    text = read_text(p, "a curves file")
    if p.suffix.lower() == ".json" or text.lstrip().startswith("{"):
        return _read_json(p, text)
    return _read_table(p, text)


def _curves(p: Path, names: list, values: np.ndarray, fps, metadata) -> Curves:
    """Checked :class:`Curves`: text names, each once; finite values; a positive frame rate."""
    if not names:
        raise PerfcapError(f"{p}: holds no curves")
    if not all(isinstance(n, str) for n in names) or len(set(names)) != len(names):
        raise PerfcapError(f"{p}: curve names must be distinct text")
    if not np.isfinite(values).all():
        raise PerfcapError(f"{p}: a curve value is NaN or infinite (or beyond float32)")
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not 0 < fps <= 1e6:  # NaN fails too
        raise PerfcapError(f"{p}: fps must be a positive number, got {fps!r}"[:200])
    if not isinstance(metadata, dict):
        raise PerfcapError(f"{p}: metadata must be an object")
    return Curves(names, values, float(fps), metadata)


def _read_json(p: Path, text: str) -> Curves:
    try:
        d = json.loads(text)
    except (ValueError, RecursionError) as e:  # JSONDecodeError is a ValueError; deep nesting recurses
        raise PerfcapError(f"{p}: not a perfcap curves JSON file ({str(e)[:200]})") from None
    if not isinstance(d, dict) or not isinstance(d.get("names"), list) or not isinstance(d.get("curves"), dict):
        raise PerfcapError(f"{p}: not a perfcap curves JSON file (needs 'names', 'curves' and 'fps')")
    names = d["names"]
    try:
        cols = [np.asarray(d["curves"][n], np.float64) for n in names]
    except KeyError as e:
        raise PerfcapError(f"{p}: no curve for the name {str(e)[:80]}") from None
    except (TypeError, ValueError):  # an unhashable name, text or ragged lists for values
        raise PerfcapError(f"{p}: each curve must be a list of numbers") from None
    if any(c.ndim != 1 or len(c) != len(cols[0]) for c in cols):
        raise PerfcapError(f"{p}: each curve must be a list of numbers, all of one length")
    with np.errstate(over="ignore"):  # beyond float32 becomes inf, which _curves refuses
        vals = np.stack(cols, axis=1).astype(np.float32) if cols else np.zeros((0, 0), np.float32)
    return _curves(p, names, vals, d.get("fps"), d.get("metadata", {}))


def _read_table(p: Path, text: str) -> Curves:
    delim = "\t" if "\t" in text.split("\n", 1)[0] else ","
    try:
        rows = list(csv.reader(io.StringIO(text), delimiter=delim))
    except csv.Error as e:  # a NUL byte, an unclosed quote at the end
        raise PerfcapError(f"{p}: not a curves CSV/TSV file ({e})") from None
    if not rows or not rows[0] or rows[0][0] != "time":
        raise PerfcapError(f"{p}: not a curves CSV/TSV file (header must start with 'time')")
    data = []
    for n, r in enumerate(rows[1:], start=2):
        if not r:
            continue
        if len(r) != len(rows[0]):
            raise PerfcapError(f"{p}: line {n}: {len(r)} cells, the header has {len(rows[0])}")
        try:
            data.append([float(x) for x in r])
        except ValueError:
            raise PerfcapError(f"{p}: line {n}: not a number") from None
    data = np.array(data, np.float64).reshape(-1, len(rows[0]))
    if not np.isfinite(data[:, 0]).all():
        raise PerfcapError(f"{p}: a time is NaN or infinite")
    span = data[-1, 0] - data[0, 0] if len(data) > 1 else 0.0
    fps = round((len(data) - 1) / span, 4) if span > 0 else 30.0
    with np.errstate(over="ignore"):  # beyond float32 becomes inf, which _curves refuses
        vals = data[:, 1:].astype(np.float32)
    return _curves(p, rows[0][1:], vals, fps, {})
