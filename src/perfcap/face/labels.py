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

import numpy as np

from perfcap.errors import PerfcapError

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


def csv_text(lab: Labels) -> str:
    """The CSV form (see module doc); coordinates with 3 decimals, lost frames with empty point cells."""
    k = lab.n_points
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["frame", "time_s", "found", "confidence"] + [f"{a}{i}" for i in range(k) for a in "xy"])
    fps = lab.fps or 0.0
    for r in range(len(lab.frames)):
        t = f"{lab.frames[r] / fps:.4f}" if fps else ""
        c = "" if lab.confidence is None or not np.isfinite(lab.confidence[r]) else f"{lab.confidence[r]:.3f}"
        pts = lab.points[r].reshape(-1)
        cells = ["" if not np.isfinite(v) else f"{v:.3f}" for v in pts] if lab.found[r] else [""] * (2 * k)
        w.writerow([int(lab.frames[r]), t, int(bool(lab.found[r])), c] + cells)
    return buf.getvalue()


def json_obj(lab: Labels) -> dict:
    """The JSON form (see module doc) as a dict."""
    out = {"format": "perfcap-face-landmarks", "version": 1, "n_points": lab.n_points,
           "width": lab.width, "height": lab.height, "fps": lab.fps, "meta": lab.meta, "frames": []}
    for r in range(len(lab.frames)):
        f = bool(lab.found[r])
        rec = {"frame": int(lab.frames[r]), "found": f}
        if lab.confidence is not None and np.isfinite(lab.confidence[r]):
            rec["confidence"] = round(float(lab.confidence[r]), 4)
        rec["points"] = [[round(float(x), 3), round(float(y), 3)] for x, y in lab.points[r]] if f else None
        out["frames"].append(rec)
    return out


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
    if name.endswith(".csv"):
        write_text_atomic(p, csv_text(lab), inputs)
    elif name.endswith(".csv.gz"):
        with atomic_path(p, inputs) as tmp:
            with gzip.open(tmp, "wt", compresslevel=9) as f:
                f.write(csv_text(lab))
    elif name.endswith(".json"):
        write_text_atomic(p, json.dumps(json_obj(lab), separators=(",", ":")) + "\n", inputs)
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


def _num(s: str, where: str) -> float:
    s = s.strip()
    if s == "" or s.lower() == "nan":
        return float("nan")
    try:
        return float(s)
    except ValueError:
        raise PerfcapError(f"{where}: not a number: {s!r}") from None


def _read_csv(p: Path) -> Labels:
    opener = gzip.open if p.name.lower().endswith(".gz") else open
    with opener(p, "rt", newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        raise PerfcapError(f"{p}: empty label file")
    head = [h.strip().lower() for h in rows[0]]
    if "frame" not in head:
        raise PerfcapError(f"{p}: CSV labels need a 'frame' column (header: {','.join(head[:6])}...)")
    xs = sorted((int(h[1:]), j) for j, h in enumerate(head) if re.fullmatch(r"x\d+", h))
    ys = sorted((int(h[1:]), j) for j, h in enumerate(head) if re.fullmatch(r"y\d+", h))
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
        fr = _num(row[jf], where)
        if not np.isfinite(fr) or fr != int(fr) or fr < 0:
            raise PerfcapError(f"{where}: bad frame index {row[jf]!r}")
        frames.append(int(fr))
        xy = np.array([[_num(row[jx], where), _num(row[jy], where)] for (_, jx), (_, jy) in zip(xs, ys)])
        pts.append(xy)
        fd = np.isfinite(xy).all() if jfound is None else row[jfound].strip() in ("1", "true", "True")
        found.append(bool(fd))
        conf.append(_num(row[jconf], where) if jconf is not None else np.nan)
    if not frames:
        raise PerfcapError(f"{p}: no label rows")
    pts_a = np.array(pts, np.float32)
    found_a = np.array(found)
    pts_a[~found_a] = np.nan
    return Labels(np.array(frames), pts_a, found_a, np.array(conf) if jconf is not None else None)


def _read_json(p: Path) -> Labels:
    try:
        d = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise PerfcapError(f"{p}: not valid JSON ({e})") from None
    recs = d.get("frames") if isinstance(d, dict) else d
    if not isinstance(recs, list) or not recs:
        raise PerfcapError(f"{p}: JSON labels need a non-empty 'frames' list")
    k = d.get("n_points") if isinstance(d, dict) else None
    if k is None:
        k = next((len(r["points"]) for r in recs if r.get("points")), None)
    if not k:
        raise PerfcapError(f"{p}: no points in any frame")
    frames, pts, found, conf = [], [], [], []
    for r in recs:
        if "frame" not in r:
            raise PerfcapError(f"{p}: a frame record has no 'frame' key")
        pt = r.get("points")
        f = bool(r.get("found", pt is not None)) and pt is not None
        a = np.full((k, 2), np.nan, np.float32)
        if f:
            a = np.array(pt, np.float32)
            if a.shape != (k, 2):
                raise PerfcapError(f"{p}: frame {r['frame']} has points of shape {a.shape}, expected ({k}, 2)")
        frames.append(int(r["frame"]))
        pts.append(a)
        found.append(f)
        conf.append(float(r.get("confidence", np.nan)))
    dd = d if isinstance(d, dict) else {}
    return Labels(np.array(frames), np.array(pts), np.array(found), np.array(conf), dd.get("width"),
                  dd.get("height"), dd.get("fps"), dd.get("meta") or {})


def read_pts(p: Path) -> np.ndarray:
    """One iBUG ``.pts`` file -> ``[K, 2]`` 0-based pixel coordinates."""
    txt = p.read_text().split("\n")
    try:
        a = txt.index("{") if "{" in txt else [l.strip() for l in txt].index("{")
        b = [l.strip() for l in txt].index("}")
    except ValueError:
        raise PerfcapError(f"{p}: not an iBUG .pts file (no '{{' ... '}}' block)") from None
    pts = []
    for n, line in enumerate(txt[a + 1 : b], start=a + 2):
        parts = line.split()
        if len(parts) != 2:
            raise PerfcapError(f"{p} line {n}: expected 'x y', got {line!r}")
        pts.append([_num(parts[0], f"{p} line {n}") - 1, _num(parts[1], f"{p} line {n}") - 1])
    m = re.search(r"n_points:\s*(\d+)", "\n".join(txt[:a]))
    if m and int(m.group(1)) != len(pts):
        raise PerfcapError(f"{p}: header says {m.group(1)} points, file has {len(pts)}")
    return np.array(pts, np.float32)


def _frame_from_name(p: Path) -> int:
    nums = re.findall(r"\d+", p.stem)
    if not nums:
        raise PerfcapError(f"{p}: a .pts file name must contain its frame number (e.g. frame_000123.pts)")
    return int(nums[-1])


def load_labels(path: str | os.PathLike) -> Labels:
    """Read labels from ``.csv``/``.csv.gz``/``.json``/``.npz``/``.pts`` or a folder of ``.pts`` files."""
    p = Path(path)
    if not p.exists():
        raise PerfcapError(f"label file not found: {p}")
    name = p.name.lower()
    if p.is_dir():
        files = sorted(p.glob("*.pts"))
        if not files:
            raise PerfcapError(f"{p}: folder holds no .pts files")
        pts = [read_pts(f) for f in files]
        if len({len(x) for x in pts}) != 1:
            raise PerfcapError(f"{p}: .pts files hold different numbers of points")
        return Labels(np.array([_frame_from_name(f) for f in files]), np.stack(pts), np.ones(len(files), bool))
    if name.endswith(".pts"):
        return Labels(np.array([_frame_from_name(p)]), read_pts(p)[None], np.ones(1, bool))
    if name.endswith(".csv") or name.endswith(".csv.gz"):
        return _read_csv(p)
    if name.endswith(".json"):
        return _read_json(p)
    if name.endswith(".npz"):
        try:
            z = np.load(p, allow_pickle=False)
            conf = z["confidence"] if "confidence" in z else None
            meta = json.loads(str(z["meta"])) if "meta" in z else {}
            return Labels(z["frames"], z["points"], z["found"], conf, int(z["width"]) or None,
                          int(z["height"]) or None, float(z["fps"]) or None, meta)
        except (KeyError, ValueError, OSError) as e:
            raise PerfcapError(f"{p}: not a perfcap label .npz ({e})") from None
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
