"""Preview videos: the skeleton, the clean markers and the corrupted markers from two views.

A person checks a marker layout and a noise model by eye with it (issue 2, item 9). Two orthographic
views share one scale (equal aspect, cm) and fixed limits taken from the whole take:

- *front*: seen from +Z (the Bandai actors face +Z at the start), horizontal = world X, so the actor's
  left side (+X) is on the viewer's right, as when facing a person;
- *side*: seen from -X (the actor's right side), horizontal = world Z, so an actor facing +Z faces right.

Y is up in both. Left limbs are drawn blue, right limbs orange, the spine and head dark grey. Clean
markers are green rings, corrupted (visible) markers red dots joined to their clean position by a thin
red line (an unshifted marker is a red dot inside its green ring), occluded markers hollow grey squares
at their clean position (their corrupted value is not drawn). The view box is fixed for the take, from
the joints and the clean markers plus 15 cm; a corrupted marker shifted beyond it is clipped. Output is ``.mp4`` (H.264 through
the ``ffmpeg`` program, frames piped raw) or ``.gif`` (Pillow), written atomically and never over an
input. Rendering uses matplotlib's Agg canvas with blitting: the axes are drawn once and only the moving
artists are redrawn per frame.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from perfcap.anim.io import atomic_path, check_output
from perfcap.anim.skeleton import Skeleton
from perfcap.errors import PerfcapError, check_suffix

SUFFIXES = (".mp4", ".gif")

COLOR_LEFT = "#1f77b4"
COLOR_RIGHT = "#ff7f0e"
COLOR_CENTER = "#333333"
COLOR_CLEAN = "#2ca02c"
COLOR_CORRUPT = "#d62728"
COLOR_OCCLUDED = "#7f7f7f"

# (view title, index of the world axis drawn horizontally)
VIEWS = (("front (from +Z)", 0), ("side (from -X)", 2))


# ---------------------------------------------------------------- inputs

@dataclass
class PreviewData:
    """Validated arrays for one take. Positions in cm, ``[frames, n, 3]``; ``None`` where absent."""

    joints: np.ndarray  # [F, J, 3]
    clean: np.ndarray | None  # [F, M, 3]
    corrupted: np.ndarray | None  # [F, M, 3]
    occluded: np.ndarray | None  # [F, M] bool
    names: list[str] | None  # [M]

    @property
    def num_frames(self) -> int:
        return self.joints.shape[0]


def _as_points(name: str, a, frames: int, n: int | None = None) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 3 or a.shape[-1] != 3 or a.shape[0] != frames or (n is not None and a.shape[1] != n):
        want = f"[{frames}, {'M' if n is None else n}, 3]"
        raise PerfcapError(f"preview: {name} must have shape {want}, got {list(a.shape)}")
    return a


def check_preview_inputs(skeleton: Skeleton, global_pos, clean_markers=None, corrupted_markers=None,
                         occluded=None, marker_names: Sequence[str] | None = None) -> PreviewData:
    """Check shapes and agreement of the preview arrays; a :class:`PerfcapError` says what is wrong."""
    gp = np.asarray(global_pos, dtype=np.float64)
    if gp.ndim != 3 or gp.shape[1:] != (skeleton.num_joints, 3) or gp.shape[0] == 0:
        raise PerfcapError(f"preview: global_pos must have shape [frames >= 1, {skeleton.num_joints}, 3], "
                           f"got {list(gp.shape)}")
    if not np.all(np.isfinite(gp)):
        raise PerfcapError("preview: global_pos holds NaN or infinite values")
    f = gp.shape[0]
    clean = None if clean_markers is None else _as_points("clean_markers", clean_markers, f)
    m = None if clean is None else clean.shape[1]
    corr = None if corrupted_markers is None else _as_points("corrupted_markers", corrupted_markers, f, m)
    m = corr.shape[1] if m is None and corr is not None else m
    occ = None
    if occluded is not None:
        occ = np.asarray(occluded, dtype=bool)
        if m is None or occ.shape != (f, m):
            raise PerfcapError(f"preview: occluded must have shape [{f}, {m if m is not None else 'M'}] and "
                               f"needs markers, got {list(occ.shape)}")
    names = None
    if marker_names is not None:
        names = [str(n) for n in marker_names]
        if m is None or len(names) != m:
            raise PerfcapError(f"preview: {len(names)} marker names for {m or 0} markers")
    return PreviewData(gp, clean, corr, occ, names)


def _side(name: str) -> str:
    """``'L'``, ``'R'`` or ``'C'`` from a joint name (``Hand_L``, ``LeftHand``, ``l_hand``, ...)."""
    n = name.lower()
    if n.endswith(("_l", ".l")) or n.startswith(("left", "l_")):
        return "L"
    if n.endswith(("_r", ".r")) or n.startswith(("right", "r_")):
        return "R"
    return "C"


def bone_pairs(skeleton: Skeleton) -> list[tuple[int, int]]:
    """``(child, parent)`` joint pairs drawn as bones.

    A bone from a root named like ``*root*`` (the Bandai ``joint_Root`` sits on the floor under the
    actor, it is not a body part) is left out.
    """
    out = []
    for j, p in enumerate(skeleton.parents):
        if p < 0:
            continue
        if skeleton.parents[p] < 0 and "root" in skeleton.names[p].lower():
            continue
        out.append((j, int(p)))
    return out


# ---------------------------------------------------------------- the figure

def _extent(data: PreviewData, joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World box ``(lo [3], hi [3])`` in cm holding the drawn ``joints`` and the markers over the take."""
    pts = [data.joints[:, joints].reshape(-1, 3)]
    if data.clean is not None:
        pts.append(data.clean.reshape(-1, 3))
    elif data.corrupted is not None:  # corrupted markers set the box only without clean ones (shifts are big)
        vis = np.ones(data.corrupted.shape[:2], bool) if data.occluded is None else ~data.occluded
        pts.append(data.corrupted[vis])
    p = np.concatenate(pts, axis=0)
    p = p[np.all(np.isfinite(p), axis=1)]
    lo, hi = p.min(axis=0), p.max(axis=0)
    centre, half = (lo + hi) / 2, np.maximum((hi - lo) / 2, 30.0) + 15.0  # at least 60 cm wide, 15 cm margin
    return centre - half, centre + half


class _Renderer:
    """One matplotlib figure with two views; ``frame(t)`` returns an RGB image ``[H, W, 3]`` uint8."""

    def __init__(self, skeleton: Skeleton, data: PreviewData, fps: float, show_names: bool,
                 height_px: int = 432, max_width_px: int = 1920, title: str | None = None,
                 min_width_px: int = 560) -> None:
        import matplotlib

        matplotlib.use("Agg", force=False)
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.collections import LineCollection
        from matplotlib.figure import Figure
        from matplotlib.lines import Line2D

        self.data, self.fps, self.show_names = data, float(fps), show_names
        self.bones = bone_pairs(skeleton)
        self.drawn_joints = np.array(sorted({j for pair in self.bones for j in pair}), dtype=np.int64)
        lo, hi = _extent(data, self.drawn_joints)
        dpi = 100.0
        top, bottom, left, right, gap = 52.0, 30.0, 42.0, 12.0, 46.0
        h_ax = height_px - top - bottom
        spans = [hi[ax] - lo[ax] for _, ax in VIEWS]
        scale = h_ax / (hi[1] - lo[1])  # px per cm, the same on both axes of both views
        width = left + sum(s * scale for s in spans) + gap + right
        if width > max_width_px:  # a long walk: shrink the scale, keep the aspect equal
            scale *= (max_width_px - left - gap - right) / (width - left - gap - right)
        ax_h = (hi[1] - lo[1]) * scale
        w_needed = left + sum(s * scale for s in spans) + gap + right
        w_px = int(np.ceil(max(w_needed, min_width_px) / 2) * 2)  # room for the title, counter and legend
        h_px = int(np.ceil(height_px / 2) * 2)
        self.size = (w_px, h_px)
        fig = Figure(figsize=(w_px / dpi, h_px / dpi), dpi=dpi)
        self.canvas = FigureCanvasAgg(fig)
        self.fig = fig
        y0 = bottom + (h_px - top - bottom - ax_h) / 2
        x = left + (w_px - w_needed) / 2  # centred when the minimum width adds room
        self.axes = []
        for (view, hax), span in zip(VIEWS, spans):
            ax = fig.add_axes((x / w_px, y0 / h_px, span * scale / w_px, ax_h / h_px))
            ax.set_xlim(lo[hax], hi[hax])
            ax.set_ylim(lo[1], hi[1])
            ax.set_title(view, fontsize=8)
            ax.set_xlabel(f"{'XYZ'[hax]} (cm)", fontsize=7, labelpad=1)
            ax.tick_params(labelsize=6, length=2, pad=1)
            ax.grid(True, lw=0.3, alpha=0.5)
            if lo[1] <= 0 <= hi[1]:
                ax.axhline(0.0, color="#999999", lw=0.8)
            self.axes.append(ax)
            x += span * scale + gap
        self.axes[0].set_ylabel("Y (cm)", fontsize=7, labelpad=1)

        colors = [{"L": COLOR_LEFT, "R": COLOR_RIGHT, "C": COLOR_CENTER}[_side(skeleton.names[j])]
                  for j, _ in self.bones]
        self.art: list[dict] = []
        for v, ax in enumerate(self.axes):
            a = {
                "bones": ax.add_collection(LineCollection([], colors=colors, linewidths=2.0, animated=True)),
                "joints": ax.add_line(Line2D([], [], ls="none", marker="o", ms=2.5, color=COLOR_CENTER,
                                             animated=True)),
            }
            if data.clean is not None and data.corrupted is not None:
                a["shift"] = ax.add_collection(LineCollection([], colors=COLOR_CORRUPT, linewidths=0.6,
                                                              alpha=0.7, animated=True))
            if data.clean is not None:
                a["clean"] = ax.add_line(Line2D([], [], ls="none", marker="o", ms=5.0, mfc="none", mew=1.0,
                                                color=COLOR_CLEAN, animated=True))
            if data.corrupted is not None:
                a["corrupt"] = ax.add_line(Line2D([], [], ls="none", marker="o", ms=2.2, mew=0,
                                                  color=COLOR_CORRUPT, animated=True))
            if data.occluded is not None:
                a["occluded"] = ax.add_line(Line2D([], [], ls="none", marker="s", ms=6.0, mfc="none", mew=1.0,
                                                   color=COLOR_OCCLUDED, animated=True))
            if show_names and data.names is not None and v == 0:  # front view only: side labels overlap
                a["names"] = [ax.text(0, 0, n, fontsize=5, color="#222222", animated=True, clip_on=True)
                              for n in data.names]
            self.art.append(a)
        handles = [Line2D([], [], color=COLOR_LEFT, lw=2, label="left"),
                   Line2D([], [], color=COLOR_RIGHT, lw=2, label="right")]
        if data.clean is not None:
            handles.append(Line2D([], [], ls="none", marker="o", ms=5, mfc="none", color=COLOR_CLEAN,
                                  label="clean"))
        if data.corrupted is not None:
            # without clean markers (a solved real take) the points are simply what was observed
            label = "corrupted" if data.clean is not None else "observed"
            handles.append(Line2D([], [], ls="none", marker="o", ms=2.5, color=COLOR_CORRUPT, label=label))
        if data.occluded is not None and data.clean is not None:  # occluded ones are drawn at their clean place
            handles.append(Line2D([], [], ls="none", marker="s", ms=5, mfc="none", color=COLOR_OCCLUDED,
                                  label="occluded (at clean position)"))
        fig.legend(handles=handles, fontsize=6, loc="upper center", bbox_to_anchor=(0.5, 1 - 14 / h_px),
                   ncol=len(handles), frameon=False, handlelength=1.5, columnspacing=1.2)
        if title:
            fig.text(left / w_px, 1 - 4 / h_px, title, fontsize=7, va="top")
        self.counter = fig.text(1 - right / w_px, 1 - 4 / h_px, "", fontsize=7, ha="right", va="top",
                                animated=True, family="monospace")
        self.canvas.draw()
        self.background = self.canvas.copy_from_bbox(fig.bbox)

    def _update(self, t: int) -> None:
        d = self.data
        j = d.joints[t]
        vis = None
        if d.corrupted is not None:
            vis = np.all(np.isfinite(d.corrupted[t]), axis=1)
            if d.occluded is not None:
                vis &= ~d.occluded[t]
        for (_, hax), a in zip(VIEWS, self.art):
            cols = [hax, 1]
            a["bones"].set_segments(np.stack([j[[c for c, _ in self.bones]][:, cols],
                                              j[[p for _, p in self.bones]][:, cols]], axis=1))
            a["joints"].set_data(j[self.drawn_joints, hax], j[self.drawn_joints, 1])
            if "clean" in a:
                a["clean"].set_data(d.clean[t, :, hax], d.clean[t, :, 1])
            if "corrupt" in a:
                c = d.corrupted[t][vis]
                a["corrupt"].set_data(c[:, hax], c[:, 1])
            if "shift" in a:
                a["shift"].set_segments(np.stack([d.clean[t][vis][:, cols], d.corrupted[t][vis][:, cols]], axis=1))
            if "occluded" in a:
                src = d.clean if d.clean is not None else None
                if src is not None:
                    o = src[t][d.occluded[t]]
                    a["occluded"].set_data(o[:, hax], o[:, 1])
                else:
                    a["occluded"].set_data([], [])
            if "names" in a:
                where = d.clean[t] if d.clean is not None else d.corrupted[t]
                for k, txt in enumerate(a["names"]):
                    p = where[k]
                    txt.set_visible(bool(np.all(np.isfinite(p))))
                    txt.set_position((p[hax] + 1.0, p[1] + 1.0))
        self.counter.set_text(f"frame {t + 1:>4d}/{d.num_frames}  {t / self.fps:6.2f} s")

    def frame(self, t: int) -> np.ndarray:
        """Draw frame ``t`` and return the image ``[H, W, 3]`` uint8 (a copy)."""
        self._update(t)
        self.canvas.restore_region(self.background)
        for ax, a in zip(self.axes, self.art):
            for key, art in a.items():
                for artist in (art if isinstance(art, list) else [art]):
                    ax.draw_artist(artist)
        self.fig.draw_artist(self.counter)
        self.canvas.blit(self.fig.bbox)
        img = np.asarray(self.canvas.buffer_rgba())[..., :3]
        return np.ascontiguousarray(img)

    def close(self) -> None:
        self.fig.clear()


# ---------------------------------------------------------------- writers

def _write_mp4(tmp: Path, frames: Iterable[np.ndarray], size: tuple[int, int], fps: float) -> None:
    exe = shutil.which("ffmpeg")
    if exe is None:
        raise PerfcapError("writing .mp4 needs the ffmpeg program (apt-get install ffmpeg), or write a .gif")
    w, h = size
    cmd = [exe, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{w}x{h}",
           "-r", f"{fps:g}", "-i", "-", "-an", "-c:v", "libx264", "-preset", "veryfast", "-crf", "23",
           "-pix_fmt", "yuv420p", "-threads", "1", "-movflags", "+faststart", "-f", "mp4", str(tmp)]
    proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        for img in frames:
            proc.stdin.write(img.tobytes())
        proc.stdin.close()
    except BrokenPipeError:
        pass
    finally:
        if proc.stdin and not proc.stdin.closed:
            proc.stdin.close()
        err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
        rc = proc.wait()
    if rc != 0:
        raise PerfcapError(f"ffmpeg failed writing {tmp.name} (exit {rc}): {err.strip()[-500:]}")


def _write_gif(tmp: Path, frames: Iterable[np.ndarray], fps: float) -> None:
    """Stream frames into an animated GIF, one frame in memory at a time (long takes stay cheap).

    One palette, made from the first frame, serves the whole take: the preview has few colours, and a
    shared palette is fast and does not flicker.
    """
    from PIL import GifImagePlugin, Image

    duration_ms = max(20, int(round(1000.0 / fps / 10.0)) * 10)  # GIF delays are in 1/100 s
    palette = None
    with open(tmp, "wb") as fp:
        for img in frames:
            im = Image.fromarray(img, "RGB")
            if palette is None:
                palette = im.quantize(colors=64, method=Image.Quantize.MEDIANCUT)
                frame = palette
                header, _ = GifImagePlugin.getheader(frame, None, {"loop": 0, "duration": duration_ms})
                for chunk in header:
                    fp.write(chunk)
            else:
                frame = im.quantize(palette=palette, dither=Image.Dither.NONE)
            for chunk in GifImagePlugin.getdata(frame, (0, 0), duration=duration_ms, disposal=1):
                fp.write(chunk)
        if palette is None:
            raise PerfcapError("preview: no frames to write")
        fp.write(b";")  # GIF trailer


# ---------------------------------------------------------------- public API

def render_preview(
    skeleton: Skeleton,
    global_pos: np.ndarray,
    clean_markers: np.ndarray | None,
    corrupted_markers: np.ndarray | None,
    occluded: np.ndarray | None,
    marker_names: Sequence[str] | None,
    out_path: str | os.PathLike,
    fps: float = 30.0,
    show_names: bool = False,
    *,
    inputs: Iterable[str | os.PathLike] = (),
    height_px: int = 432,
    title: str | None = None,
) -> Path:
    """Render a two-view preview video of a take; returns the written path.

    ``global_pos``: joint positions ``[frames, joints, 3]`` cm (from :func:`perfcap.anim.skeleton.fk`);
    ``clean_markers``, ``corrupted_markers``: ``[frames, M, 3]`` cm or ``None``; ``occluded``: ``[frames, M]``
    bool or ``None`` (occluded markers are drawn hollow at their clean position, not at their corrupted
    one); ``marker_names``: ``M`` names, drawn when ``show_names``. ``out_path`` ends in ``.mp4`` or ``.gif``;
    it is written atomically and may not be any of ``inputs``. ``fps`` is the playback rate.
    """
    out = check_output(out_path, inputs)
    suffix = check_suffix(out, SUFFIXES)
    if not (np.isfinite(fps) and fps > 0):
        raise PerfcapError(f"preview: fps must be positive, got {fps}")
    data = check_preview_inputs(skeleton, global_pos, clean_markers, corrupted_markers, occluded, marker_names)
    r = _Renderer(skeleton, data, fps, show_names, height_px=height_px, title=title)
    frames = (r.frame(t) for t in range(data.num_frames))
    try:
        with atomic_path(out, inputs) as tmp:
            if suffix == ".mp4":
                _write_mp4(tmp, frames, r.size, fps)
            else:
                _write_gif(tmp, frames, fps)
    finally:
        r.close()
    return out


def save_preview_frame(
    skeleton: Skeleton,
    global_pos: np.ndarray,
    clean_markers: np.ndarray | None,
    corrupted_markers: np.ndarray | None,
    occluded: np.ndarray | None,
    marker_names: Sequence[str] | None,
    frame: int,
    out_png: str | os.PathLike,
    show_names: bool = False,
    *,
    fps: float = 30.0,
    inputs: Iterable[str | os.PathLike] = (),
    height_px: int = 432,
    title: str | None = None,
) -> Path:
    """Write frame ``frame`` of the preview (same look and limits as the video) as a PNG still."""
    from PIL import Image

    out = check_output(out_png, inputs)
    check_suffix(out, (".png",))
    data = check_preview_inputs(skeleton, global_pos, clean_markers, corrupted_markers, occluded, marker_names)
    if not -data.num_frames <= frame < data.num_frames:
        raise PerfcapError(f"preview: frame {frame} out of range (take has {data.num_frames} frames)")
    r = _Renderer(skeleton, data, fps, show_names, height_px=height_px, title=title)
    try:
        img = r.frame(frame % data.num_frames)
    finally:
        r.close()
    with atomic_path(out, inputs) as tmp:
        Image.fromarray(img, "RGB").save(tmp, format="PNG")
    return out
