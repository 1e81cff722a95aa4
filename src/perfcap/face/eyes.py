"""The eyes at twice the face network's resolution: blinks, gaze, squint and wide from a crop of each eye.

The face network (:class:`perfcap.face.model.RigNet`) reads a 96 px crop of the whole face, in which an eye
is about 11 px wide. The eye network (:class:`perfcap.face.model.EyeNet`) reads a 48 px crop around each
eye, about 22 px wide there, placed on the face network's landmarks (:func:`eye_crop`: the eye corners, the
face's roll). The subject's right eye is mirrored, so one network reads both eyes and every face trains it
twice. Its 14 controls (:data:`EYE_CONTROLS` of each side) replace the face network's in
:class:`perfcap.face.rig.RigTracker`; it rides in the rig model file (``pkg["eyes"]``, :func:`attach_eyes`).

Trained on renders at 288 px (``perfcap face render --size 288``), so that the eye has the pixels to show:
each crop from the render's true landmarks, with a jitter of its place and size that covers the face
network's landmark error, and the tracker's appearance changes (:mod:`perfcap.face.augment`).
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from perfcap.anim.io import atomic_path
from perfcap.config import cpu_has_fast_bf16
from perfcap.errors import PerfcapError
from perfcap.face.augment import AugmentConfig, jitter_crop, normalize, photometric, to_gray
from perfcap.face.crop import Crop, crop_matrix, warp
from perfcap.face.model import EyeConfig, EyeNet
from perfcap.face.rig_train import Renders, dead_zone, floors, load_renders, render_sets
from perfcap.face.train import (Schedule, _lr, begin_training, descend, finish_training, net_from, network_from,
                               progress_bar, save_checkpoint, shipped_weights)
from perfcap.modelfile import inference_net, load_checkpoint, plain

EYE_CONTROLS = ("eyeBlink", "eyeLookDown", "eyeLookIn", "eyeLookOut", "eyeLookUp", "eyeSquint", "eyeWide")
SIDES = "LR"  # the subject's left eye (iBUG 42-47, the image's right for a camera facing them), then right
CORNERS = {"L": (42, 45), "R": (36, 39)}  # iBUG inner and outer corners of each eye
EYE_MARGIN = 2.0  # crop side / corner-to-corner eye width
# the landmark error of the face network moves the crop: its shift covers 0.2 eye widths each way
EYE_AUG = AugmentConfig(shift=0.1, scale=0.15, roll_deg=8.0, p_lowres=0.4, p_occlude=0.1, occlude=(0.15, 0.4))
WHAT = "a perfcap eye network"


def eye_names(side: str) -> list[str]:
    """The ICT control names of one eye (``eyeBlink_L`` ...), in :data:`EYE_CONTROLS` order."""
    return [f"{c}_{side}" for c in EYE_CONTROLS]


ALL_NAMES = eye_names("L") + eye_names("R")


def eye_crop(points: np.ndarray, side: str) -> Crop:
    """The crop of one eye from 68 landmarks ``[68, 2]`` px: centred between its corners (which stay put
    through a blink), :data:`EYE_MARGIN` x their distance wide, rolled with the face (outer corners 36-45)."""
    p = np.asarray(points, float)
    a, b = p[CORNERS[side][0]], p[CORNERS[side][1]]
    d = p[45] - p[36]
    c = (a + b) / 2
    return Crop(float(c[0]), float(c[1]), float(EYE_MARGIN * max(np.linalg.norm(b - a), 1e-3)),
                float(np.arctan2(d[1], d[0])))


def eye_input(rgb: np.ndarray, crop: Crop, side: str, size: int, aug: AugmentConfig | None = None,
              rng: np.random.Generator | None = None) -> np.ndarray:
    """The network input ``[S, S]`` of one eye of an RGB image: the crop, in gray (with ``aug``'s appearance
    changes when given), the right eye mirrored to look like a left one."""
    patch = warp(rgb, crop_matrix(crop, size), size)
    g = photometric(patch, aug, rng) if aug is not None else to_gray(patch)
    return normalize(np.ascontiguousarray(g[:, ::-1] if side == "R" else g))


def eye_sample(r: Renders, i: int, side: str, size: int, aug: AugmentConfig | None,
               rng: np.random.Generator, cols: dict[str, list[int]]) -> tuple[np.ndarray, np.ndarray]:
    """One training crop of render ``i``'s eye ``side``: ``(x [S, S], weights [7])``; ``aug`` None: the
    crop of the true landmarks, no appearance change."""
    c = eye_crop(r.landmarks[i], side)
    if aug is not None:
        c = jitter_crop(c, aug, rng)
    return eye_input(r.images[i], c, side, size, aug, rng), r.weights[i, cols[side]]


def _columns(names: list[str]) -> dict[str, list[int]]:
    missing = [n for n in ALL_NAMES if n not in names]
    if missing:
        raise PerfcapError(f"the rig's controls lack the eye controls {', '.join(missing)}")
    return {s: [names.index(n) for n in eye_names(s)] for s in SIDES}


@torch.no_grad()
def read_renders(model: EyeNet, r: Renders) -> np.ndarray:
    """The network's weights ``[N, 14]`` (:data:`ALL_NAMES` order) on renders ``r``, from crops of their
    true landmarks."""
    model.eval()
    cols, s, rng = _columns(r.names), model.cfg.size, np.random.default_rng(0)
    out = []
    for i0 in range(0, len(r), 64):
        ids = range(i0, min(len(r), i0 + 64))
        x = np.stack([eye_sample(r, i, side, s, None, rng, cols)[0] for side in SIDES for i in ids])
        w = torch.sigmoid(model(torch.from_numpy(x)[:, None]).float()).numpy().reshape(2, len(ids), -1)
        out.append(np.concatenate([w[0], w[1]], 1))
    return np.concatenate(out)


def truth(r: Renders) -> np.ndarray:
    """The renders' eye weights ``[N, 14]`` (:data:`ALL_NAMES` order)."""
    cols = _columns(r.names)
    return np.concatenate([r.weights[:, cols["L"]], r.weights[:, cols["R"]]], 1)


def validate(model: EyeNet, r: Renders) -> dict:
    """MAE over the 14 eye controls and per control on renders ``r`` (true-landmark crops, no floors)."""
    err = np.abs(read_renders(model, r) - truth(r)).mean(0)
    model.train()
    return {"eye_mae": float(err.mean()), "per_control": {n: round(float(e), 4) for n, e in zip(ALL_NAMES, err)}}


@dataclass
class EyeTrainConfig(Schedule):
    steps: int = 8000
    batch: int = 128  # eye crops per step
    threads: int = 2
    model: EyeConfig = field(default_factory=EyeConfig)


def train_eyes(train_dirs: list, val_dir: str | os.PathLike, out_dir: str | os.PathLike, cfg: EyeTrainConfig,
               resume: bool = True, progress: bool = True, init: str | os.PathLike | None = None) -> dict:
    """Train the eye network on renders (binary cross-entropy on the soft weights, as the face network's);
    ``best.pt`` is the checkpoint of the lowest validation MAE. Returns a summary (also ``summary.json``).
    ``init``: a rig model file with an eye network (e.g. the shipped one) to fine-tune from; the optimiser
    and the schedule start fresh, and an existing ``ckpt.pt`` in ``out_dir`` (with ``resume``) still wins."""
    torch.set_num_threads(cfg.threads)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tr, va = render_sets(train_dirs, val_dir)
    cols = _columns(tr.names)
    model = network_from(EyeNet, cfg, eyes_of(init) if init is not None else None)
    ck = out / "ckpt.pt"
    opt, rng, step, best, history, t_spent = begin_training(model, cfg, ck, resume, WHAT + " training checkpoint")
    meta = {"train": [str(d) for d in train_dirs], "val": str(val_dir), "train_renders": len(tr),
            "val_renders": len(va), "controls": ALL_NAMES, "size": int(tr.images.shape[1])}
    if init is not None:
        meta["init"] = Path(init).name
    bar = progress_bar(cfg.steps, "face eyes train", step, dynamic_ncols=True) if progress else None
    model.train()
    ema = None
    while step < cfg.steps:
        t0 = time.time()
        batch = [eye_sample(tr, int(i), SIDES[int(k)], cfg.model.size, EYE_AUG, rng, cols)
                 for i, k in zip(rng.integers(0, len(tr), cfg.batch), rng.integers(0, 2, cfg.batch))]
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
        ema = float(loss) if ema is None else 0.98 * ema + 0.02 * float(loss)
        if bar is not None:
            bar.update(1)
            bar.set_postfix({"loss": f"{ema:.4f}"}, refresh=False)
        if step % cfg.eval_every == 0 or step == cfg.steps:
            v = validate(model, va)
            history.append({"step": step, "eye_mae": v["eye_mae"], "train_loss": ema, "time_s": round(t_spent, 1)})
            print(f"step {step} val eye MAE {v['eye_mae']:.4f} time {t_spent:.0f}s", file=sys.stderr, flush=True)
            if v["eye_mae"] < best:
                best = v["eye_mae"]
                save_checkpoint(out / "best.pt", model, opt, rng, cfg, meta, step, best, history, t_spent)
        if step % cfg.ckpt_every == 0 or step == cfg.steps:
            save_checkpoint(ck, model, opt, rng, cfg, meta, step, best, history, t_spent)
    return finish_training(out, bar, model, cfg, meta, step, {"best_val_eye_mae": best}, history, t_spent)


def load_eyes(doc: dict, p: Path) -> EyeNet:
    """The eye network of a model file's ``eyes`` entry (or of an eye training checkpoint)."""
    model = net_from(doc, p, EyeNet, EyeConfig, WHAT)
    if model.cfg.n_controls != len(EYE_CONTROLS):
        raise PerfcapError(f"{p}: not {WHAT} ({model.cfg.n_controls} controls an eye, not {len(EYE_CONTROLS)})")
    return model


def eyes_of(rig: str | os.PathLike) -> EyeNet:
    """The eye network of a rig model file (float32, eval mode); a file without one is refused."""
    p = Path(rig)
    pkg = load_checkpoint(p, "a perfcap face rig model")
    if "eyes" not in pkg:
        raise PerfcapError(f"{p}: this rig model has no eye network to start from")
    return load_eyes(pkg["eyes"], p)


def attach_eyes(rig: str | os.PathLike, eye_ckpt: str | os.PathLike, out: str | os.PathLike,
                val_dir: str | os.PathLike, half: bool = True) -> Path:
    """A rig model file ``out``: the face network of ``rig`` with the eye network of ``eye_ckpt`` (fp16 when
    ``half``) and its per-control floors, measured on the validation renders ``val_dir`` as shipped."""
    pkg = load_checkpoint(rig, "a perfcap face rig model")
    st = load_checkpoint(eye_ckpt, WHAT + " training checkpoint")
    doc = {"format": "perfcap-face-eyes", "model": shipped_weights(st["model"], half), "model_config": st["model_config"], "step": st["step"],
           "train_time_s": st.get("time_s"), "history": st["history"],
           "meta": {**st["meta"], "controls": ALL_NAMES}}
    model = load_eyes(doc, Path(eye_ckpt))
    va = load_renders([val_dir])
    doc["meta"]["dead_zone"] = floors(read_renders(model, va), truth(va)).tolist()
    doc["meta"]["dead_zone_from"] = str(val_dir)
    pkg["eyes"] = doc
    with atomic_path(out, [rig, eye_ckpt]) as tmp:
        torch.save(plain(pkg), tmp)
    return Path(out)


class EyeReader:
    """The eye network of a rig model file, for the tracking loop: :meth:`read` gives the 14 eye controls
    of one frame from its landmarks; :meth:`inputs` and :meth:`read_inputs` read ``batch`` frames at once
    (the network is compiled for that batch), 0.4 ms a frame against 2.5 for one frame alone: a small
    network's time is the per-layer overhead of each call. In bf16 where the CPU has bf16 units
    (:func:`perfcap.config.cpu_has_fast_bf16`): v2's validation MAE 0.0770 either way (true-landmark
    crops), twice as fast on a Xeon with AMX."""

    def __init__(self, doc: dict, names: list[str], path: Path, batch: int, bf16: bool | None = None):
        model = load_eyes(doc, path)
        self.size = model.cfg.size
        meta = doc.get("meta", {})
        if list(meta.get("controls", [])) != ALL_NAMES:
            raise PerfcapError(f"{path}: not {WHAT} (its controls are not {', '.join(ALL_NAMES[:2])} ...)")
        self.index = [names.index(n) for n in ALL_NAMES]
        dz = meta.get("dead_zone")
        self.floor = np.asarray(dz, np.float32) if dz is not None and len(dz) == len(ALL_NAMES) else None
        bf16 = cpu_has_fast_bf16() if bf16 is None else bf16
        self.net = inference_net(model, torch.zeros(2 * batch, 1, self.size, self.size), bf16)

    def inputs(self, rgb: np.ndarray, points: np.ndarray) -> np.ndarray:
        """The network's input ``[2, S, S]`` (:data:`SIDES` order) of ``rgb`` whose landmarks are
        ``points [68, 2]`` px."""
        return np.stack([eye_input(rgb, eye_crop(points, s), s, self.size) for s in SIDES])

    def read_inputs(self, x: np.ndarray) -> np.ndarray:
        """``[N, 14]`` weights (:data:`ALL_NAMES` order) of ``N`` frames' inputs ``x [N, 2, S, S]``."""
        with torch.inference_mode():
            y = self.net(torch.from_numpy(np.ascontiguousarray(x, np.float32)).reshape(-1, 1, self.size, self.size))
        w = torch.sigmoid(y.float()).numpy().reshape(len(x), -1)
        return w if self.floor is None else dead_zone(w, self.floor)

    def read(self, rgb: np.ndarray, points: np.ndarray) -> np.ndarray:
        """``[14]`` weights (:data:`ALL_NAMES` order) of the eyes of ``rgb`` whose landmarks are
        ``points [68, 2]`` px."""
        return self.read_inputs(self.inputs(rgb, points)[None])[0]
