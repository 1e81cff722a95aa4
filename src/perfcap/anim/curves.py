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

import numpy as np

from perfcap.anim.filters import interp_frames
from perfcap.anim.io import write_text_atomic
from perfcap.errors import PerfcapError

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
        v = interp_frames(np.asarray(self.values, dtype=float), t_old, t_new)
        return Curves(self.names, v, fps, dict(self.metadata))


def to_json(c: Curves, decimals: int = 4) -> str:
    d = {
        "format": FORMAT, "fps": float(c.fps), "frames": int(len(c.values)), "names": list(c.names),
        "curves": {n: np.round(c.values[:, i].astype(float), decimals).tolist() for i, n in enumerate(c.names)},
        "metadata": c.metadata,
    }
    return json.dumps(d)


def to_csv(c: Curves, delimiter: str = ",", decimals: int = 4) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, delimiter=delimiter, lineterminator="\n")
    w.writerow(["time"] + list(c.names))
    for k, row in enumerate(c.values):
        w.writerow([f"{k / c.fps:.6f}"] + [f"{x:.{decimals}f}" for x in row])
    return buf.getvalue()


def write(c: Curves, path: str | os.PathLike, fmt: str | None = None, inputs=()) -> Path:
    """Write curves as ``json``, ``csv`` or ``tsv`` (default from the suffix), atomically."""
    fmt = fmt or Path(path).suffix.lstrip(".").lower() or "json"
    if fmt == "json":
        text = to_json(c)
    elif fmt in ("csv", "tsv"):
        text = to_csv(c, "," if fmt == "csv" else "\t")
    else:
        raise PerfcapError(f"unknown curve format {fmt!r} (json, csv, tsv)")
    return write_text_atomic(path, text, inputs)


def read(path: str | os.PathLike) -> Curves:
    """Read curves written by :func:`write` (JSON, CSV or TSV); clear errors on malformed files."""
    p = Path(path)
    if not p.is_file():
        raise PerfcapError(f"curve file not found: {p}")
    text = p.read_text()
    if p.suffix.lower() == ".json" or text.lstrip().startswith("{"):
        try:
            d = json.loads(text)
            names = list(d["names"])
            vals = np.stack([np.asarray(d["curves"][n], float) for n in names], axis=1) if names else np.zeros((0, 0))
            return Curves(names, vals.reshape(-1, len(names)), float(d["fps"]), d.get("metadata", {}))
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            raise PerfcapError(f"{p}: not a perfcap curves JSON file ({e})") from None
    delim = "\t" if "\t" in text.split("\n", 1)[0] else ","
    rows = list(csv.reader(io.StringIO(text), delimiter=delim))
    if not rows or rows[0][0] != "time":
        raise PerfcapError(f"{p}: not a curves CSV/TSV file (header must start with 'time')")
    try:
        data = np.array([[float(x) for x in r] for r in rows[1:] if r], float).reshape(-1, len(rows[0]))
    except ValueError as e:
        raise PerfcapError(f"{p}: bad number in curves table ({e})") from None
    fps = (len(data) - 1) / (data[-1, 0] - data[0, 0]) if len(data) > 1 and data[-1, 0] > data[0, 0] else 30.0
    return Curves(rows[0][1:], data[:, 1:], round(fps, 4))
