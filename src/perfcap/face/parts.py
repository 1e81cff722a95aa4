"""Parts of the face read at a higher resolution than the face network's: the eyes and the mouth.

The face network (:class:`perfcap.face.model.RigNet`) reads a 96 px crop of the whole face, in which an eye
is about 11 px wide and the lips about 30. A part network (:class:`perfcap.face.model.PartNet`) reads a
crop of one part placed on the face network's landmarks, rolled with the face, and its controls replace the
face network's in :class:`perfcap.face.rig.RigTracker`; each rides in the rig model file under its
:attr:`Part.key` (:func:`attach_part`). Two parts (:data:`PARTS`):
- :data:`EYES`: a 48 px crop of each eye (:func:`eye_crop`, an eye about 22 px wide), the subject's right
  eye mirrored so that one network reads both eyes and every face trains it twice; 7 controls an eye.
- :data:`MOUTH`: a 64 px crop of the mouth and jaw (:func:`mouth_crop`), 27 ``mouth*`` and ``jaw*``
  controls. Half the training crops are mirrored, their left and right controls swapped, and at run time
  each crop is read as it is and mirrored and the two readings averaged, as the face network's are
  (:class:`perfcap.face.rig.MirrorAverage`).

Trained on renders at 288 px (``perfcap face render --size 288``), so that the part has the pixels to show:
each crop from the render's true landmarks, with a jitter of its place and size that covers the face
network's landmark error, and the tracker's appearance changes (:mod:`perfcap.face.augment`).
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F

from perfcap.anim.io import atomic_path
from perfcap.config import cpu_has_fast_bf16
from perfcap.errors import PerfcapError
from perfcap.face.augment import AugmentConfig, jitter_crop, normalize, photometric, to_gray
from perfcap.face.crop import Crop, crop_matrix, warp
from perfcap.face.model import PartConfig, PartNet
from perfcap.face.rig_train import Renders, dead_zone, floors, load_renders, mirror_controls, render_sets
from perfcap.face.train import (Schedule, _lr, begin_training, descend, finish_training, net_from, network_from,
                               progress_bar, save_checkpoint, shipped_weights)
from perfcap.modelfile import inference_net, load_checkpoint, plain

EYE_CONTROLS = ("eyeBlink", "eyeLookDown", "eyeLookIn", "eyeLookOut", "eyeLookUp", "eyeSquint", "eyeWide")
CORNERS = {"L": (42, 45), "R": (36, 39)}  # iBUG inner and outer corners of each eye
EYE_MARGIN = 2.0  # crop side / corner-to-corner eye width
# the mouth crop: centred below the nose (iBUG 33) by MOUTH_DROP eye-corner distances (36-45), that
# distance x MOUTH_SIDE wide: lips, chin and the cheeks beside the corners of a wide smile
MOUTH_DROP, MOUTH_SIDE = 0.42, 1.1


def _roll(p: np.ndarray) -> tuple[np.ndarray, float]:
    """The face's across-vector (outer eye corners 36 -> 45) ``[2]`` px and its angle (rad)."""
    d = p[45] - p[36]
    return d, float(np.arctan2(d[1], d[0]))


def eye_crop(points: np.ndarray, side: str) -> Crop:
    """The crop of one eye from 68 landmarks ``[68, 2]`` px: centred between its corners (which stay put
    through a blink), :data:`EYE_MARGIN` x their distance wide, rolled with the face (outer corners 36-45)."""
    p = np.asarray(points, float)
    a, b = p[CORNERS[side][0]], p[CORNERS[side][1]]
    c = (a + b) / 2
    return Crop(float(c[0]), float(c[1]), float(EYE_MARGIN * max(np.linalg.norm(b - a), 1e-3)), _roll(p)[1])


def mouth_crop(points: np.ndarray, side: str = "") -> Crop:
    """The crop of the mouth from 68 landmarks ``[68, 2]`` px: placed from the nose and the eye corners,
    which do not move when the jaw drops or the lips pucker (a crop that followed the lips would hide
    how far they moved), rolled with the face."""
    p = np.asarray(points, float)
    d, angle = _roll(p)
    span = max(float(np.linalg.norm(d)), 1e-3)
    down = np.array([-d[1], d[0]]) / span  # the face's down, in the image
    c = p[33] + MOUTH_DROP * span * down
    return Crop(float(c[0]), float(c[1]), MOUTH_SIDE * span, angle)


@dataclass(frozen=True)
class Part:
    """A part of the face and what its network reads. ``sides``: the crops of one face (``"L"``, ``"R"``
    for the eyes; ``""`` for the one mouth crop); ``controls[side]``: the ICT names one crop reads;
    ``mirror_side``: the side whose crop is mirrored so it looks like the others (one network for both eyes);
    ``flip``: share of the training crops mirrored with their controls swapped, and then each crop also
    read mirrored at run time (the mean of the two readings)."""

    key: str  # the rig model file's entry and the CLI's name
    sides: tuple[str, ...]
    controls: dict[str, tuple[str, ...]]
    crop: Callable[[np.ndarray, str], Crop]
    size: int  # default crop side, px
    aug: AugmentConfig
    mirror_side: str | None = None
    flip: float = 0.0

    @cached_property
    def names(self) -> list[str]:
        """Every control the part reads, sides in :attr:`sides` order."""
        return [n for s in self.sides for n in self.controls[s]]

    @property
    def what(self) -> str:
        return f"a perfcap {self.key} network"

    @property
    def per_crop(self) -> int:
        """Controls one crop reads (the network's outputs)."""
        return len(self.controls[self.sides[0]])

    @property
    def views(self) -> int:
        """Crops a reading of one face runs through the network: each side, and its mirror for :attr:`flip`."""
        return len(self.sides) * (2 if self.flip else 1)

    @cached_property
    def flip_map(self) -> np.ndarray:
        """``[C]``: control ``k`` of one crop's mirror image is its control ``map[k]`` (a part read with
        :attr:`flip`: its crop holds both sides' controls)."""
        return mirror_controls(list(self.controls[self.sides[0]]))


MOUTH_CONTROLS = ("jawForward", "jawLeft", "jawOpen", "jawRight", "mouthClose", "mouthDimple_L", "mouthDimple_R",
                  "mouthFrown_L", "mouthFrown_R", "mouthFunnel", "mouthLeft", "mouthLowerDown_L",
                  "mouthLowerDown_R", "mouthPress_L", "mouthPress_R", "mouthPucker", "mouthRight",
                  "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper", "mouthSmile_L",
                  "mouthSmile_R", "mouthStretch_L", "mouthStretch_R", "mouthUpperUp_L", "mouthUpperUp_R")
# the landmark error of the face network moves the crop: its shift covers 0.2 crop widths each way for an eye
EYES = Part("eyes", ("L", "R"), {s: tuple(f"{c}_{s}" for c in EYE_CONTROLS) for s in "LR"}, eye_crop, 48,
            AugmentConfig(shift=0.1, scale=0.15, roll_deg=8.0, p_lowres=0.4, p_occlude=0.1, occlude=(0.15, 0.4)),
            mirror_side="R")
# the mouth crop is placed from the nose and the eye corners, which the face network finds more surely than a
# blinking eye's corners: half the eyes' jitter
MOUTH = Part("mouth", ("",), {"": MOUTH_CONTROLS}, mouth_crop, 64,
             AugmentConfig(shift=0.06, scale=0.1, roll_deg=8.0, p_lowres=0.4, p_occlude=0.1, occlude=(0.15, 0.4)),
             flip=0.5)
PARTS = {p.key: p for p in (EYES, MOUTH)}


def part_input(part: Part, rgb: np.ndarray, crop: Crop, side: str, size: int, aug: AugmentConfig | None = None,
               rng: np.random.Generator | None = None) -> np.ndarray:
    """The network input ``[S, S]`` of one crop of an RGB image: in gray (with ``aug``'s appearance changes
    when given), mirrored on :attr:`Part.mirror_side`."""
    patch = warp(rgb, crop_matrix(crop, size), size)
    g = photometric(patch, aug, rng) if aug is not None else to_gray(patch)
    return normalize(np.ascontiguousarray(g[:, ::-1] if side == part.mirror_side else g))


def part_sample(part: Part, r: Renders, i: int, side: str, size: int, aug: AugmentConfig | None,
                rng: np.random.Generator, cols: dict[str, list[int]]) -> tuple[np.ndarray, np.ndarray]:
    """One training crop of render ``i``'s ``side``: ``(x [S, S], weights [C])``; ``aug`` None: the crop
    of the true landmarks, no appearance change, no flip."""
    c = part.crop(r.landmarks[i], side)
    if aug is not None:
        c = jitter_crop(c, aug, rng)
    x, w = part_input(part, r.images[i], c, side, size, aug, rng), r.weights[i, cols[side]]
    if aug is not None and part.flip and rng.random() < part.flip:
        return np.ascontiguousarray(x[:, ::-1]), w[part.flip_map]
    return x, w


def _columns(part: Part, names: list[str]) -> dict[str, list[int]]:
    missing = [n for n in part.names if n not in names]
    if missing:
        raise PerfcapError(f"the rig's controls lack the {part.key} controls {', '.join(missing)}")
    return {s: [names.index(n) for n in part.controls[s]] for s in part.sides}


def views(part: Part, x: np.ndarray) -> np.ndarray:
    """The crops a reading runs on: ``x [N, K, S, S]`` (K = sides) and, for a part with :attr:`Part.flip`,
    their mirror images after them: ``[N, K or 2K, S, S]``."""
    return np.concatenate([x, x[..., ::-1]], 1) if part.flip else x


def combine(part: Part, logits: np.ndarray, n: int) -> np.ndarray:
    """Weights ``[N, C]`` (:attr:`Part.names` order) of the network's logits ``[N * V, c]`` on :func:`views`:
    the sides side by side; for a flipped part, the mean of each crop's logits and its mirror's mapped back."""
    y = logits.reshape(n, -1, logits.shape[-1])
    if part.flip:
        k = len(part.sides)
        y = (y[:, :k] + y[:, k:, part.flip_map]) / 2
    return (1 / (1 + np.exp(-y))).reshape(n, -1).astype(np.float32)


@torch.no_grad()
def read_renders(part: Part, model: PartNet, r: Renders) -> np.ndarray:
    """The network's weights ``[N, C]`` (:attr:`Part.names` order) on renders ``r``, from crops of their
    true landmarks, read as the run time reads them (:func:`views`)."""
    model.eval()
    cols, s, rng = _columns(part, r.names), model.cfg.size, np.random.default_rng(0)
    out = []
    for i0 in range(0, len(r), 64):
        ids = range(i0, min(len(r), i0 + 64))
        x = np.stack([[part_sample(part, r, i, side, s, None, rng, cols)[0] for side in part.sides] for i in ids])
        v = views(part, x)
        y = model(torch.from_numpy(np.ascontiguousarray(v)).reshape(-1, 1, s, s)).float().numpy()
        out.append(combine(part, y, len(ids)))
    return np.concatenate(out)


def truth(part: Part, r: Renders) -> np.ndarray:
    """The renders' weights ``[N, C]`` of the part's controls (:attr:`Part.names` order)."""
    cols = _columns(part, r.names)
    return np.concatenate([r.weights[:, cols[s]] for s in part.sides], 1)


def validate(part: Part, model: PartNet, r: Renders) -> dict:
    """MAE over the part's controls and per control on renders ``r`` (true-landmark crops, no floors); the
    network is left in the mode it came in."""
    was = model.training
    err = np.abs(read_renders(part, model, r) - truth(part, r)).mean(0)
    model.train(was)
    return {"mae": float(err.mean()), "per_control": {n: round(float(e), 4) for n, e in zip(part.names, err)}}


@dataclass
class PartTrainConfig(Schedule):
    steps: int = 8000
    batch: int = 128  # crops per step
    threads: int = 2
    model: PartConfig = field(default_factory=PartConfig)


def part_config(part: Part, size: int | None = None) -> PartConfig:
    """The network config of a part: its controls a crop, at ``size`` px (default :attr:`Part.size`)."""
    return PartConfig(n_controls=part.per_crop, size=size or part.size)


def train_part(part: Part, train_dirs: list, val_dir: str | os.PathLike, out_dir: str | os.PathLike,
               cfg: PartTrainConfig, resume: bool = True, progress: bool = True,
               init: str | os.PathLike | None = None) -> dict:
    """Train a part network on renders (binary cross-entropy on the soft weights, as the face network's);
    ``best.pt`` is the checkpoint of the lowest validation MAE. Returns a summary (also ``summary.json``).
    ``init``: a rig model file with this part's network (e.g. the shipped one) to fine-tune from; the
    optimiser and the schedule start fresh, and an existing ``ckpt.pt`` in ``out_dir`` (with ``resume``)
    still wins."""
    torch.set_num_threads(cfg.threads)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tr, va = render_sets(train_dirs, val_dir)
    cols = _columns(part, tr.names)
    if cfg.model.n_controls != part.per_crop:
        raise PerfcapError(f"{part.what} reads {part.per_crop} controls a crop, not {cfg.model.n_controls}")
    model = network_from(PartNet, cfg, part_of(part, init) if init is not None else None)
    ck = out / "ckpt.pt"
    opt, rng, step, best, history, t_spent = begin_training(model, cfg, ck, resume, part.what + " training checkpoint")
    meta = {"part": part.key, "train": [str(d) for d in train_dirs], "val": str(val_dir), "train_renders": len(tr),
            "val_renders": len(va), "controls": part.names, "size": int(tr.images.shape[1])}
    if init is not None:
        meta["init"] = Path(init).name
    bar = progress_bar(cfg.steps, f"face {part.key} train", step, dynamic_ncols=True) if progress else None
    model.train()
    ema = None
    k = len(part.sides)
    while step < cfg.steps:
        t0 = time.time()
        batch = [part_sample(part, tr, int(i), part.sides[int(j)], cfg.model.size, part.aug, rng, cols)
                 for i, j in zip(rng.integers(0, len(tr), cfg.batch), rng.integers(0, k, cfg.batch))]
        x = torch.from_numpy(np.stack([b[0] for b in batch]))[:, None]
        y = torch.from_numpy(np.stack([b[1] for b in batch]))
        for g in opt.param_groups:
            g["lr"] = _lr(step, cfg)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16):
            logits = model(x)
        loss = F.binary_cross_entropy_with_logits(logits.float(), y)
        descend(model, opt, loss)
        step += 1
        t_spent += time.time() - t0
        ema = float(loss.detach()) if ema is None else 0.98 * ema + 0.02 * float(loss.detach())
        if bar is not None:
            bar.update(1)
            bar.set_postfix({"loss": f"{ema:.4f}"}, refresh=False)
        if step % cfg.eval_every == 0 or step == cfg.steps:
            v = validate(part, model, va)
            history.append({"step": step, "mae": v["mae"], "train_loss": ema, "time_s": round(t_spent, 1)})
            print(f"step {step} val {part.key} MAE {v['mae']:.4f} time {t_spent:.0f}s", file=sys.stderr, flush=True)
            if v["mae"] < best:
                best = v["mae"]
                save_checkpoint(out / "best.pt", model, opt, rng, cfg, meta, step, best, history, t_spent)
        if step % cfg.ckpt_every == 0 or step == cfg.steps:
            save_checkpoint(ck, model, opt, rng, cfg, meta, step, best, history, t_spent)
    return finish_training(out, bar, model, cfg, meta, step, {"best_val_mae": best}, history, t_spent)


def load_part(part: Part, doc: dict, p: Path) -> PartNet:
    """The network of a model file's part entry (or of a part training checkpoint)."""
    model = net_from(doc, p, PartNet, PartConfig, part.what)
    if model.cfg.n_controls != part.per_crop:
        raise PerfcapError(f"{p}: not {part.what} ({model.cfg.n_controls} controls a crop, not {part.per_crop})")
    return model


def part_of(part: Part, rig: str | os.PathLike) -> PartNet:
    """The part network of a rig model file (float32, eval mode); a file without one is refused."""
    p = Path(rig)
    pkg = load_checkpoint(p, "a perfcap face rig model")
    if part.key not in pkg:
        raise PerfcapError(f"{p}: this rig model has no {part.key} network to start from")
    return load_part(part, pkg[part.key], p)


def check_share(share: float) -> None:
    """Refuse a part network's share outside (0, 1]."""
    if not 0.0 < share <= 1.0:
        raise PerfcapError(f"a part network's share must be in (0, 1], not {share}")


def attach_part(part: Part, rig: str | os.PathLike, ckpt: str | os.PathLike, out: str | os.PathLike,
                val_dir: str | os.PathLike, half: bool = True, share: float = 1.0) -> Path:
    """A rig model file ``out``: ``rig`` with the part network of ``ckpt`` (fp16 when ``half``) and its
    per-control floors, measured on the validation renders ``val_dir`` as shipped. ``share``: the part
    network's weight in the part's controls, the face network's reading the rest (1: the part network's
    reading replaces the face network's; choose it on validation renders, the user path)."""
    check_share(share)
    pkg = load_checkpoint(rig, "a perfcap face rig model")
    st = load_checkpoint(ckpt, part.what + " training checkpoint")
    doc = {"format": f"perfcap-face-{part.key}", "model": shipped_weights(st["model"], half),
           "model_config": st["model_config"], "step": st["step"], "train_time_s": st.get("time_s"),
           "history": st["history"], "meta": {**st["meta"], "controls": part.names, "share": float(share)}}
    model = load_part(part, doc, Path(ckpt))
    va = load_renders([val_dir])
    w, t = read_renders(part, model, va), truth(part, va)
    if part.flip:  # one floor for a control and its mirror's, as the reading is one for a face and its mirror
        m = np.concatenate([part.flip_map + j * part.per_crop for j in range(len(part.sides))])
        f = floors(np.concatenate([w, w[:, m]]), np.concatenate([t, t[:, m]]))
        f = f[np.minimum(np.arange(len(m)), m)]  # the pair's floor (the two sums differ only in rounding)
    else:
        f = floors(w, t)
    doc["meta"]["dead_zone"] = f.tolist()
    doc["meta"]["dead_zone_from"] = str(val_dir)
    pkg[part.key] = doc
    with atomic_path(out, [rig, ckpt]) as tmp:
        torch.save(plain(pkg), tmp)
    return Path(out)


class PartReader:
    """A part network of a rig model file, for the tracking loop: :meth:`read` gives the part's controls
    of one frame from its landmarks; :meth:`inputs` and :meth:`read_inputs` read ``batch`` frames at once
    (the network is compiled for that batch), 0.4 ms a frame against 2.5 for one frame alone for the eyes:
    a small network's time is the per-layer overhead of each call. In bf16 where the CPU has bf16 units
    (:func:`perfcap.config.cpu_has_fast_bf16`): v2's eye validation MAE 0.0770 either way (true-landmark
    crops), twice as fast on a Xeon with AMX."""

    def __init__(self, part: Part, doc: dict, names: list[str], path: Path, batch: int, bf16: bool | None = None):
        model = load_part(part, doc, path)
        self.part, self.size = part, model.cfg.size
        meta = doc.get("meta", {})
        if list(meta.get("controls", [])) != part.names:
            raise PerfcapError(f"{path}: not {part.what} (its controls are not {', '.join(part.names[:2])} ...)")
        self.index = [names.index(n) for n in part.names]
        dz = meta.get("dead_zone")
        self.floor = np.asarray(dz, np.float32) if dz is not None and len(dz) == len(part.names) else None
        self.share = float(meta.get("share", 1.0))
        bf16 = cpu_has_fast_bf16() if bf16 is None else bf16
        self.net = inference_net(model, torch.zeros(part.views * batch, 1, self.size, self.size), bf16)

    def inputs(self, rgb: np.ndarray, points: np.ndarray) -> np.ndarray:
        """The network's input ``[K, S, S]`` (:attr:`Part.sides` order) of ``rgb`` whose landmarks are
        ``points [68, 2]`` px."""
        return np.stack([part_input(self.part, rgb, self.part.crop(points, s), s, self.size) for s in self.part.sides])

    def read_inputs(self, x: np.ndarray) -> np.ndarray:
        """``[N, C]`` weights (:attr:`Part.names` order) of ``N`` frames' inputs ``x [N, K, S, S]``."""
        v = np.ascontiguousarray(views(self.part, np.asarray(x, np.float32)))
        with torch.inference_mode():
            y = self.net(torch.from_numpy(v).reshape(-1, 1, self.size, self.size))
        w = combine(self.part, y.float().numpy(), len(x))
        return w if self.floor is None else dead_zone(w, self.floor)

    def blend(self, face: np.ndarray, part: np.ndarray) -> np.ndarray:
        """The part's controls ``[..., C]`` from the face network's reading ``face`` and this network's
        ``part``: their mix by :attr:`share` (1: ``part``)."""
        return part if self.share == 1.0 else ((1 - self.share) * face + self.share * part).astype(np.float32)

    def read(self, rgb: np.ndarray, points: np.ndarray) -> np.ndarray:
        """``[C]`` weights (:attr:`Part.names` order) of the part of ``rgb`` whose landmarks are
        ``points [68, 2]`` px."""
        return self.read_inputs(self.inputs(rgb, points)[None])[0]
