"""Landmark label sets and files: CSV, JSON, iBUG ``.pts`` (one file per frame), ``.npz``.

A :class:`Labels` holds ``points`` ``[N, K, 2]`` float pixel coordinates (x right, y down, pixel centres
at integer coordinates, origin at the centre of the top-left pixel) for frames ``frames`` ``[N]`` (0-based
decoded-frame indices), with ``found`` ``[N]`` bool; rows where ``found`` is false hold NaN. Any ``K``.

The default landmark set, ``ibug68``, is the 68-point iBUG/300-W layout, taken from mediapipe's 468-point
face mesh by :data:`MP_TO_IBUG68` (jaw 0-16, brows 17-26, nose 27-35, eyes 36-47, mouth 48-67; points
36 and 45 are the outer eye corners, the inter-ocular normaliser).

File formats (see ``docs/face.md``):

- CSV (``.csv`` or ``.csv.gz``): header ``frame,time_s,found,confidence,x0,y0,...,x{K-1},y{K-1}``;
  only ``frame`` and the ``x*``/``y*`` columns are required on reading. Missing points are empty cells.
- JSON: ``{"format": "perfcap-face-landmarks", "version": 1, "n_points": K, "width", "height", "fps",
  "frames": [{"frame": i, "found": true, "confidence": c, "points": [[x, y], ...]}, ...]}``; a lost
  frame has ``"found": false, "points": null``.
- ``.pts`` (iBUG): ``version: 1`` / ``n_points: K`` / ``{`` / ``x y`` lines / ``}``, one frame per file,
  the frame index taken from the last number in the file name; pass a folder to read them all. iBUG
  coordinates are 1-based (the first pixel centre is 1.0); they are shifted by 1 on reading and writing.
"""

from __future__ import annotations

import csv
import gzip
import io
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np

from perfcap.errors import PerfcapError, no_such

# mediapipe face mesh index of each iBUG-68 point (subject's right side first, as in iBUG).
MP_TO_IBUG68: tuple[int, ...] = (
    127, 234, 93, 132, 58, 136, 150, 176, 152, 400, 379, 365, 288, 361, 323, 454, 356,  # jaw 0-16
    70, 63, 105, 66, 107, 336, 296, 334, 293, 300,  # brows 17-26
    168, 197, 5, 4, 75, 97, 2, 326, 305,  # nose 27-35
    33, 160, 158, 133, 153, 144, 362, 385, 387, 263, 373, 380,  # eyes 36-47
    61, 39, 37, 0, 267, 269, 291, 405, 314, 17, 84, 181,  # outer lips 48-59
    78, 82, 13, 312, 308, 317, 14, 87,  # inner lips 60-67
)
IBUG68_EYE_OUTER: tuple[int, int] = (36, 45)
# index map of a horizontally mirrored face (for flip augmentation of ibug68)
IBUG68_FLIP: tuple[int, ...] = tuple(
    list(range(16, -1, -1)) + list(range(26, 16, -1)) + [27, 28, 29, 30, 35, 34, 33, 32, 31]
    + [45, 44, 43, 42, 47, 46, 39, 38, 37, 36, 41, 40]
    + [54, 53, 52, 51, 50, 49, 48, 59, 58, 57, 56, 55] + [64, 63, 62, 61, 60, 67, 66, 65]
)


@dataclass
class Labels:
    """Per-frame landmarks. ``frames`` [N] int64, ``points`` [N, K, 2] float32 px, ``found`` [N] bool."""

    frames: np.ndarray
    points: np.ndarray
    found: np.ndarray
    confidence: np.ndarray | None = None  # [N] float, optional
    width: int | None = None
    height: int | None = None
    fps: float | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.frames = np.asarray(self.frames, np.int64)
        self.points = np.asarray(self.points, np.float32)
        self.found = np.asarray(self.found, bool)
        if self.points.ndim != 3 or self.points.shape[2] != 2 or self.points.shape[0] != len(self.frames):
            raise PerfcapError(f"labels: points must be [N, K, 2] for N frames, got {self.points.shape}")
        if np.isinf(self.points).any():  # NaN marks a lost point; infinity (or beyond float32) is damage
            raise PerfcapError("labels: a point coordinate is infinite or beyond float32")
        if len(self.found) != len(self.frames):
            raise PerfcapError("labels: found must have one entry per frame")
        if len(np.unique(self.frames)) != len(self.frames):
            raise PerfcapError("labels: a frame index appears twice")
        order = np.argsort(self.frames, kind="stable")
        if np.any(order != np.arange(len(order))):
            self.frames, self.points, self.found = self.frames[order], self.points[order], self.found[order]
            if self.confidence is not None:
                self.confidence = np.asarray(self.confidence)[order]

    @property
    def n_points(self) -> int:
        return int(self.points.shape[1])

    def subset(self, mask: np.ndarray) -> "Labels":
        """Rows where ``mask`` [N] bool is true."""
        c = None if self.confidence is None else np.asarray(self.confidence)[mask]
        return Labels(self.frames[mask], self.points[mask], self.found[mask], c, self.width, self.height,
                      self.fps, dict(self.meta))

    def valid(self) -> "Labels":
        """Only the frames with a face (found and every point finite)."""
        return self.subset(self.found & np.isfinite(self.points).all(axis=(1, 2)))


def mesh_to_ibug68(mesh: np.ndarray) -> np.ndarray:
    """``[..., 468, 2]`` mediapipe mesh points -> ``[..., 68, 2]`` iBUG-68 points."""
    return np.asarray(mesh)[..., list(MP_TO_IBUG68), :]


def interocular(points: np.ndarray, eyes: tuple[int, int] = IBUG68_EYE_OUTER) -> np.ndarray:
    """Outer-eye-corner distance ``[...]`` of ``points`` ``[..., K, 2]`` (the NME normaliser)."""
    p = np.asarray(points, float)
    return np.linalg.norm(p[..., eyes[0], :] - p[..., eyes[1], :], axis=-1)


# ---------------------------------------------------------------- writing


def write_csv(lab: Labels, fh: TextIO) -> None:
    """The CSV form (see module doc) to ``fh``, row by row; coordinates with 3 decimals, lost frames with
    empty point cells."""
    k = lab.n_points
    w = csv.writer(fh, lineterminator="\n")
    w.writerow(["frame", "time_s", "found", "confidence"] + [f"{a}{i}" for i in range(k) for a in "xy"])
    fps = lab.fps or 0.0
    for r in range(len(lab.frames)):
        t = f"{lab.frames[r] / fps:.4f}" if fps else ""
        c = "" if lab.confidence is None or not np.isfinite(lab.confidence[r]) else f"{lab.confidence[r]:.3f}"
        pts = lab.points[r].reshape(-1)
        cells = ["" if not np.isfinite(v) else f"{v:.3f}" for v in pts] if lab.found[r] else [""] * (2 * k)
        w.writerow([int(lab.frames[r]), t, int(bool(lab.found[r])), c] + cells)


def csv_text(lab: Labels) -> str:
    return _text(write_csv, lab)


def _frame_record(lab: Labels, r: int) -> dict:
    f = bool(lab.found[r])
    rec = {"frame": int(lab.frames[r]), "found": f}
    if lab.confidence is not None and np.isfinite(lab.confidence[r]):
        rec["confidence"] = round(float(lab.confidence[r]), 4)
    rec["points"] = [[round(float(x), 3), round(float(y), 3)] for x, y in lab.points[r]] if f else None
    return rec


def write_json(lab: Labels, fh: TextIO) -> None:
    """The JSON form (see module doc) to ``fh``, a frame's record at a time (compact separators)."""
    head = {"format": "perfcap-face-landmarks", "version": 1, "n_points": lab.n_points,
            "width": lab.width, "height": lab.height, "fps": lab.fps, "meta": lab.meta}
    fh.write(json.dumps(head, separators=(",", ":"))[:-1] + ',"frames":[')
    for r in range(len(lab.frames)):
        fh.write(("," if r else "") + json.dumps(_frame_record(lab, r), separators=(",", ":")))
    fh.write("]}\n")


def _text(writer, lab: Labels) -> str:
    buf = io.StringIO()
    writer(lab, buf)
    return buf.getvalue()


def pts_text(points: np.ndarray) -> str:
    """One frame ``[K, 2]`` (0-based pixel centres) as iBUG ``.pts`` text (1-based)."""
    lines = ["version: 1", f"n_points: {len(points)}", "{"]
    lines += [f"{x + 1:.3f} {y + 1:.3f}" for x, y in np.asarray(points, float)]
    lines.append("}")
    return "\n".join(lines) + "\n"


def save_labels(lab: Labels, path: str | os.PathLike, inputs: list[str | os.PathLike] = ()) -> Path:
    """Write ``lab`` by suffix: ``.csv``, ``.csv.gz``, ``.json``, ``.npz``, or a folder (ending in ``/`` or
    existing) of ``frame_XXXXXX.pts`` files. Atomic; never writes over one of ``inputs``."""
    from perfcap.anim.io import atomic_path, check_output, write_text_atomic

    p = Path(path)
    name = p.name.lower()
    if name.endswith((".csv", ".csv.gz", ".json")):  # streamed: an hour of landmarks is never one string
        with atomic_path(p, inputs) as tmp:
            with (gzip.open(tmp, "wt", compresslevel=9) if name.endswith(".gz") else open(tmp, "w")) as f:
                (write_json if name.endswith(".json") else write_csv)(lab, f)
    elif name.endswith(".npz"):
        with atomic_path(p, inputs) as tmp:
            np.savez_compressed(
                tmp, frames=lab.frames, points=lab.points, found=lab.found,
                confidence=np.full(len(lab.frames), np.nan) if lab.confidence is None else lab.confidence,
                width=lab.width or 0, height=lab.height or 0, fps=lab.fps or 0.0, meta=json.dumps(lab.meta),
            )
    elif str(path).endswith(os.sep) or p.is_dir() or not p.suffix:
        p.mkdir(parents=True, exist_ok=True)
        for r in np.flatnonzero(lab.found):
            write_text_atomic(p / f"frame_{int(lab.frames[r]):06d}.pts", pts_text(lab.points[r]), inputs)
    elif name.endswith(".pts"):
        if len(lab.frames) != 1:
            raise PerfcapError(f"{p}: a .pts file holds one frame; write to a folder for {len(lab.frames)} frames")
        check_output(p, inputs)
        write_text_atomic(p, pts_text(lab.points[0]), inputs)
    else:
        raise PerfcapError(f"unknown label format for {p} (use .csv, .csv.gz, .json, .npz, .pts or a folder)")
    return p


# ---------------------------------------------------------------- reading

MAX_FRAME = 2**31 - 1  # a frame index past this is a damaged file, not a video
MAX_POINTS = 100_000


def _num(s: str, where: str) -> float:
    """A cell as a float: empty or ``nan`` is a missing point (NaN); infinity or text is an error."""
    s = s.strip()
    if s == "" or s.lower() == "nan":
        return float("nan")
    try:
        v = float(s)
    except ValueError:
        raise PerfcapError(f"{where}: not a number: {s[:40]!r}") from None
    if not np.isfinite(v):
        raise PerfcapError(f"{where}: not a finite number: {s[:40]!r}")
    return v


def _frame_index(v, where: str) -> int:
    """A frame index: a whole number 0 .. :data:`MAX_FRAME` (a JSON float like ``7.0`` counts)."""
    ok = isinstance(v, (int, np.integer)) and not isinstance(v, bool)
    if isinstance(v, (float, np.floating)):
        ok = bool(np.isfinite(v)) and v == int(v)
    if not ok or not 0 <= v <= MAX_FRAME:
        raise PerfcapError(f"{where}: bad frame index {v!r}"[:200])
    return int(v)


def _labels(p: Path, *args, **kw) -> Labels:
    """:class:`Labels` from a file's contents; its own checks' errors name the file."""
    try:
        return Labels(*args, **kw)
    except PerfcapError as e:
        raise PerfcapError(f"{p}: {str(e).removeprefix('labels: ')}") from None


def _read_csv(p: Path) -> Labels:
    from perfcap.anim.io import read_text

    try:
        rows = list(csv.reader(io.StringIO(read_text(p, "a CSV label file"), newline="")))
    except csv.Error as e:  # a NUL byte, an unclosed quote at the end
        raise PerfcapError(f"{p}: not a CSV label file ({e})") from None
    if not rows:
        raise PerfcapError(f"{p}: empty label file")
    head = [h.strip().lower() for h in rows[0]]
    if "frame" not in head:
        raise PerfcapError(f"{p}: CSV labels need a 'frame' column (header: {','.join(head[:6])[:200]}...)")
    xs = sorted((int(h[1:]), j) for j, h in enumerate(head) if re.fullmatch(r"x\d{1,6}", h, re.ASCII))
    ys = sorted((int(h[1:]), j) for j, h in enumerate(head) if re.fullmatch(r"y\d{1,6}", h, re.ASCII))
    if not xs or [i for i, _ in xs] != [i for i, _ in ys] or [i for i, _ in xs] != list(range(len(xs))):
        raise PerfcapError(f"{p}: CSV labels need columns x0,y0,...,xK-1,yK-1")
    jf = head.index("frame")
    jfound = head.index("found") if "found" in head else None
    jconf = head.index("confidence") if "confidence" in head else None
    frames, pts, found, conf = [], [], [], []
    for n, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(head):
            raise PerfcapError(f"{p} line {n}: {len(row)} cells, header has {len(head)}")
        where = f"{p} line {n}"
        frames.append(_frame_index(_num(row[jf], where), where))
        xy = np.array([[_num(row[jx], where), _num(row[jy], where)] for (_, jx), (_, jy) in zip(xs, ys)])
        pts.append(xy)
        fd = np.isfinite(xy).all() if jfound is None else row[jfound].strip() in ("1", "true", "True")
        found.append(bool(fd))
        conf.append(_num(row[jconf], where) if jconf is not None else np.nan)
    if not frames:
        raise PerfcapError(f"{p}: no label rows")
    with np.errstate(over="ignore"):  # beyond float32 becomes inf, which Labels refuses
        pts_a = np.array(pts, np.float32)
    found_a = np.array(found)
    pts_a[~found_a] = np.nan
    return _labels(p, np.array(frames), pts_a, found_a, np.array(conf) if jconf is not None else None)


def _size(d: dict, key: str, p: Path) -> int | None:
    v = d.get(key)
    if v is None or v == 0:
        return None
    if isinstance(v, bool) or not isinstance(v, int) or not 0 < v < 1 << 20:
        raise PerfcapError(f"{p}: {key} must be a positive whole number of pixels, got {v!r}"[:200])
    return v


def _fps(v, p: Path) -> float | None:
    if v is None or v == 0:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v <= 1e6:  # NaN fails too
        raise PerfcapError(f"{p}: fps must be a positive number, got {v!r}"[:200])
    return float(v)


def _read_json(p: Path) -> Labels:
    from perfcap.anim.io import read_text

    try:
        d = json.loads(read_text(p, "a JSON label file"))
    except (ValueError, RecursionError) as e:  # JSONDecodeError is a ValueError; deep nesting recurses
        raise PerfcapError(f"{p}: not valid JSON ({str(e)[:200]})") from None
    recs = d.get("frames") if isinstance(d, dict) else d
    if not isinstance(recs, list) or not recs:
        raise PerfcapError(f"{p}: JSON labels need a non-empty 'frames' list")
    if not all(isinstance(r, dict) for r in recs):
        raise PerfcapError(f"{p}: every entry of 'frames' must be an object with 'frame' and 'points'")
    dd = d if isinstance(d, dict) else {}
    k = dd.get("n_points")
    if k is None:
        k = next((len(r["points"]) for r in recs if isinstance(r.get("points"), list) and r["points"]), None)
    if isinstance(k, bool) or not isinstance(k, int) or not 0 < k <= MAX_POINTS:
        raise PerfcapError(f"{p}: n_points must be 1 to {MAX_POINTS}, got {k!r}" if k else f"{p}: no points in any frame")
    frames, pts, found, conf = [], [], [], []
    for r in recs:
        if "frame" not in r:
            raise PerfcapError(f"{p}: a frame record has no 'frame' key")
        where = f"{p}: frame {str(r['frame'])[:40]}"
        pt = r.get("points")
        f = bool(r.get("found", pt is not None)) and pt is not None
        a = np.full((k, 2), np.nan, np.float32)
        if f:
            try:
                a = np.array(pt, np.float64)
            except (TypeError, ValueError):  # ragged lists, text
                raise PerfcapError(f"{where}: points must be [[x, y], ...] numbers") from None
            if a.shape != (k, 2):
                raise PerfcapError(f"{where}: points of shape {a.shape}, expected ({k}, 2)")
        c = r.get("confidence", np.nan)
        c = np.nan if c is None else c
        number = isinstance(c, (int, float)) and not isinstance(c, bool)
        if not number or (c == c and not abs(c) <= 1e9):  # NaN (c != c) is no confidence; inf is damage
            raise PerfcapError(f"{where}: confidence must be a number, got {c!r}"[:200])
        frames.append(_frame_index(r["frame"], where))
        pts.append(a)
        found.append(f)
        conf.append(float(c))
    meta = dd.get("meta") or {}
    if not isinstance(meta, dict):
        raise PerfcapError(f"{p}: meta must be an object")
    return _labels(p, np.array(frames), np.array(pts), np.array(found), np.array(conf), _size(dd, "width", p),
                   _size(dd, "height", p), _fps(dd.get("fps"), p), meta)


def read_pts(p: Path) -> np.ndarray:
    """One iBUG ``.pts`` file -> ``[K, 2]`` 0-based pixel coordinates."""
    from perfcap.anim.io import read_text

    txt = read_text(p, "an iBUG .pts file").split("\n")
    try:
        a = txt.index("{") if "{" in txt else [l.strip() for l in txt].index("{")
        b = [l.strip() for l in txt].index("}")
    except ValueError:
        raise PerfcapError(f"{p}: not an iBUG .pts file (no '{{' ... '}}' block)") from None
    pts = []
    for n, line in enumerate(txt[a + 1 : b], start=a + 2):
        parts = line.split()
        if len(parts) != 2:
            raise PerfcapError(f"{p} line {n}: expected 'x y', got {line[:80]!r}")
        pts.append([_num(parts[0], f"{p} line {n}") - 1, _num(parts[1], f"{p} line {n}") - 1])
    if not pts:
        raise PerfcapError(f"{p}: no points between '{{' and '}}'")
    m = re.search(r"n_points:\s*(\d+)", "\n".join(txt[:a]))
    if m and int(m.group(1)) != len(pts):
        raise PerfcapError(f"{p}: header says {m.group(1)[:20]} points, file has {len(pts)}")
    with np.errstate(over="ignore"):  # beyond float32 becomes inf, which Labels refuses
        return np.array(pts, np.float32)


def _frame_from_name(p: Path) -> int:
    nums = re.findall(r"\d+", p.stem, re.ASCII)
    if not nums:
        raise PerfcapError(f"{p}: a .pts file name must contain its frame number (e.g. frame_000123.pts)")
    return _frame_index(int(nums[-1][-12:]), str(p))


def _read_npz(p: Path) -> Labels:
    from perfcap.anim.io import read_npz

    z = read_npz(p, "a perfcap label .npz")
    missing = [k for k in ("frames", "points", "found") if k not in z]
    if missing:
        raise PerfcapError(f"{p}: not a perfcap label .npz (lacks {', '.join(missing)})")
    frames, points, found = z["frames"], z["points"], z["found"]
    conf = z.get("confidence")
    if frames.ndim != 1 or frames.dtype.kind not in "iu" or (len(frames) and not 0 <= frames.min() <= frames.max() <= MAX_FRAME):
        raise PerfcapError(f"{p}: frames must be [N] frame indices 0 .. {MAX_FRAME}")
    if points.ndim != 3 or points.shape[2:] != (2,) or points.shape[0] != len(frames) or points.dtype.kind not in "fiu" \
            or np.isinf(points).any() or len(frames) == 0:
        raise PerfcapError(f"{p}: points must be [{len(frames)}, K, 2] numbers (NaN where not found), got "
                           f"{points.shape} {points.dtype}")
    if found.shape != frames.shape or found.dtype.kind not in "biu":
        raise PerfcapError(f"{p}: found must be [{len(frames)}] booleans")
    if conf is not None and (conf.shape != frames.shape or conf.dtype.kind not in "fiu" or np.isinf(conf).any()):
        raise PerfcapError(f"{p}: confidence must be [{len(frames)}] numbers")

    def scalar(key: str, kinds: str):
        v = z.get(key)
        if v is None:
            return 0
        if v.shape != () or v.dtype.kind not in kinds:
            raise PerfcapError(f"{p}: {key} must be one number")
        return v.item()

    w, h, fps = scalar("width", "iu"), scalar("height", "iu"), scalar("fps", "fiu")
    meta = {}
    if "meta" in z:
        try:
            meta = json.loads(str(z["meta"]))
        except (ValueError, RecursionError):
            meta = None
        if not isinstance(meta, dict):
            raise PerfcapError(f"{p}: meta must be a JSON object")
    return _labels(p, frames, points, found.astype(bool), conf, _size({"w": w}, "w", p), _size({"h": h}, "h", p),
                   _fps(fps, p), meta)


def load_labels(path: str | os.PathLike) -> Labels:
    """Read labels from ``.csv``/``.csv.gz``/``.json``/``.npz``/``.pts`` or a folder of ``.pts`` files."""
    p = Path(path)
    if not p.exists():
        raise no_such(p, hint="a label file")
    name = p.name.lower()
    if p.is_dir():
        files = sorted(p.glob("*.pts"))
        if not files:
            raise PerfcapError(f"{p}: folder holds no .pts files")
        pts = [read_pts(f) for f in files]
        if len({len(x) for x in pts}) != 1:
            raise PerfcapError(f"{p}: .pts files hold different numbers of points")
        return _labels(p, np.array([_frame_from_name(f) for f in files]), np.stack(pts), np.ones(len(files), bool))
    if name.endswith(".pts"):
        return _labels(p, np.array([_frame_from_name(p)]), read_pts(p)[None], np.ones(1, bool))
    if name.endswith(".csv") or name.endswith(".csv.gz"):
        return _read_csv(p)
    if name.endswith(".json"):
        return _read_json(p)
    if name.endswith(".npz"):
        return _read_npz(p)
    raise PerfcapError(f"unknown label format: {p} (use .csv, .csv.gz, .json, .npz, .pts or a folder)")


def check_against_video(lab: Labels, n_frames: int, width: int, height: int, where: str = "labels") -> None:
    """Raise ``PerfcapError`` when labels do not fit a video of ``n_frames`` frames of ``width x height``:
    frame indices past the end, a recorded size that differs, or most points outside the image."""
    if lab.width and lab.height and (lab.width, lab.height) != (width, height):
        raise PerfcapError(f"{where} were made for a {lab.width}x{lab.height} video, this one is {width}x{height}")
    if n_frames and lab.frames.max() >= n_frames:
        raise PerfcapError(f"{where} reach frame {int(lab.frames.max())}, the video has {n_frames} frames (0-based)")
    v = lab.valid()
    if len(v.frames) == 0:
        raise PerfcapError(f"{where}: no frame has a complete set of points")
    x, y = v.points[..., 0], v.points[..., 1]
    inside = (x >= -0.5) & (x <= width - 0.5) & (y >= -0.5) & (y <= height - 0.5)
    if inside.mean() < 0.9:
        raise PerfcapError(
            f"{where}: {100 * (1 - inside.mean()):.0f}% of the points lie outside the {width}x{height} image; "
            "labels and video do not match")
