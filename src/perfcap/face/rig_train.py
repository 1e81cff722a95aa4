"""Train the image-to-rig network (:class:`perfcap.face.model.RigNet`) on synthetic renders.

Data: folders written by ``perfcap face render`` (:mod:`perfcap.face.synth`): training shards, and one
validation shard that picks the checkpoint (``best.pt``: lowest validation weight error plus rotation error
/ 30 deg). Each step crops a batch of renders around their landmarks with random shift, scale and roll,
changes their appearance as for the tracker (:mod:`perfcap.face.augment`: light, colour, gamma, blur,
noise, JPEG, low resolution, occluders, shading), and fits
- the 53 weights: binary cross-entropy on soft targets (its optimum is the mean; L1's is the median, which
  is 0 for a control that is 0 most of the time: the collapse issue 9 found in speech),
- the head rotation as the crop shows it (:func:`perfcap.face.pose.crop_view`): L1 on the 6D form,
- 68 landmarks (L1, crop units; the tracking loop crops the next frame from them),
- a face score (logistic; negatives are backgrounds (real frames' strips, noise, ramps, plain colours) and
  parts of faces: a crop zoomed in on an eye or pushed off the face).
Checkpoints hold tensors and plain data only (``ckpt.pt`` every ``ckpt_every`` steps, resumable).
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from perfcap.anim.io import atomic_path, read_npz
from perfcap.anim.rotations import mat_angle, sixd_to_mat
from perfcap.errors import PerfcapError, no_such
from perfcap.face.augment import AugmentConfig, jitter_crop, normalize, photometric, to_gray
from perfcap.face.crop import Crop, crop_from_points, crop_matrix, to_crop, warp
from perfcap.face.labels import IBUG68_FLIP
from perfcap.face.model import RigConfig, RigNet
from perfcap.face.pose import Camera, crop_view, head_in_view, head_matrix
from perfcap.face.synth import background
from perfcap.face.train import (Schedule, _lr, begin_training, descend, export_model, finish_training, load_net,
                               network_from, progress_bar, save_checkpoint)
from perfcap.modelfile import load_checkpoint, plain


@dataclass
class RigTrainConfig(Schedule):
    steps: int = 5000
    batch: int = 96
    threads: int = 2
    neg_frac: float = 0.15
    w_points: float = 1.0
    # x10: at 1 the landmarks and rotation (large, early errors) drove the shared features and the weights
    # stayed near their mean (val MAE 0.118 at step 1000, worse than a constant)
    w_weights: float = 10.0
    w_rotation: float = 1.0
    w_face: float = 0.05
    real_frac: float = 0.0  # share of each batch from a real actor's video (landmark loss only), if given
    # share of the faces mirrored (left and right controls swapped): twice the faces, and a network that
    # reads a face and its mirror image alike (averaging the two readings had cut validation's rotation
    # error by a tenth; the runtime now does so too, perfcap.face.rig.MirrorAverage)
    flip: float = 0.5
    model: RigConfig = field(default_factory=RigConfig)


@dataclass
class Renders:
    """Render arrays (see :func:`perfcap.face.synth.generate`) concatenated over folders."""

    images: np.ndarray
    landmarks: np.ndarray
    weights: np.ndarray
    pose: np.ndarray
    camera: np.ndarray
    names: list[str]

    def __len__(self) -> int:
        return len(self.images)

    def head(self, n: int) -> "Renders":
        """The first ``n`` renders."""
        return Renders(self.images[:n], self.landmarks[:n], self.weights[:n], self.pose[:n], self.camera[:n],
                       self.names)


def load_renders(folders: list[str | os.PathLike]) -> Renders:
    """The renders of ``folders``, concatenated; a folder rendered at another size (``--size``) is resized
    to the first folder's, its landmarks and camera with it."""
    parts = []
    for d in folders:
        p = Path(d) / "renders.npz"
        if not p.exists():
            raise no_such(p, hint="a folder written by 'perfcap face render'")
        parts.append(read_npz(p, "face renders (perfcap face render)"))
    names = [str(n) for n in parts[0]["names"]]
    if any([str(n) for n in z["names"]] != names for z in parts):
        raise PerfcapError(f"the render folders {', '.join(map(str, folders))} hold different controls")
    size = parts[0]["images"].shape[1]
    images = np.empty((sum(len(z["images"]) for z in parts), size, size, 3), np.uint8)
    row = 0
    for z in parts:  # filled in place: the renders are the largest arrays a training holds
        n, s = len(z["images"]), size / z["images"].shape[1]
        images[row:row + n] = z["images"] if s == 1 else [cv2.resize(im, (size, size), interpolation=cv2.INTER_AREA
                                                               if s < 1 else cv2.INTER_LINEAR) for im in z["images"]]
        if s != 1:  # pixel centres at integers: x' = (x + 0.5) s - 0.5
            z["landmarks"] = (z["landmarks"] + 0.5) * s - 0.5
            z["camera"] = np.concatenate([z["camera"][:, :1] * s, (z["camera"][:, 1:] + 0.5) * s - 0.5], 1)
        row += n
        z.pop("images")
    cat = {k: np.concatenate([z[k] for z in parts]).astype(np.float32) for k in ("landmarks", "weights", "pose", "camera")}
    return Renders(images=images, names=names, **cat)


def render_sets(train_dirs: list, val_dir: str | os.PathLike) -> tuple[Renders, Renders]:
    """The training renders (all ``train_dirs``) and the validation ones."""
    tr, va = load_renders(train_dirs), load_renders([val_dir])
    if len(tr) == 0:
        raise PerfcapError("no training renders")
    return tr, va


def window_cam(cam_row: np.ndarray, size: int) -> Camera:
    return Camera(float(cam_row[0]), float(cam_row[1]), float(cam_row[2]), size, size)


def rig_sample(r: Renders, i: int, size: int, aug: AugmentConfig | None, rng: np.random.Generator,
               crop: Crop | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One crop of render ``i``: ``(x [S, S] normalised, points [68, 2] crop units, weights [53],
    rotation 6D [6] in the crop's view)``. ``aug`` None: the landmarks' own crop, no appearance change."""
    c = crop if crop is not None else crop_from_points(r.landmarks[i])
    if aug is not None:
        c = jitter_crop(c, aug, rng)
    m = crop_matrix(c, size)
    patch = warp(r.images[i], m, size)
    g = photometric(patch, aug, rng) if aug is not None else to_gray(patch)
    pts = (to_crop(r.landmarks[i], m) / (size - 1) * 2 - 1).astype(np.float32)
    view = crop_view(window_cam(r.camera[i], r.images.shape[1]), c.cx, c.cy, c.angle)
    rv = head_in_view(head_matrix(r.pose[i, :3]), view)
    return normalize(g), pts, r.weights[i], np.concatenate([rv[:, 0], rv[:, 1]]).astype(np.float32)


SIDES = (("_L", "_R"), ("_R", "_L"), ("Left", "Right"), ("Right", "Left"))
# S R S for S = diag(-1, 1, 1) (the image's x mirrored), on the two columns of a 6D rotation
MIRROR_6D = np.array([1.0, -1.0, -1.0, -1.0, 1.0, 1.0], np.float32)
MIRROR_X = np.array([-1.0, 1.0], np.float32)


def mirror_name(name: str) -> str:
    """The control of the other side (``eyeBlink_L`` -> ``eyeBlink_R``, ``jawLeft`` -> ``jawRight``)."""
    for a, b in SIDES:
        if name.endswith(a):
            return name[: -len(a)] + b
    return name


def mirror_controls(names: list[str]) -> np.ndarray:
    """``[C]`` index map: control ``k`` of a mirrored face is control ``map[k]`` of the face."""
    return np.array([names.index(mirror_name(n)) for n in names])


def mirror_crop(x: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A crop ``x [S, S]`` and its landmarks ``[68, 2]`` (crop units, -1..1) mirrored left to right: the
    points renumbered (the left eye's corner becomes the right eye's) and their x negated."""
    return np.ascontiguousarray(x[:, ::-1]), pts[list(IBUG68_FLIP)] * MIRROR_X


def real_sample(rgb: np.ndarray, pts: np.ndarray, size: int, aug: AugmentConfig,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A crop of a real labelled frame: ``(x [S, S], points [68, 2] crop units)``."""
    m = crop_matrix(jitter_crop(crop_from_points(pts), aug, rng), size)
    return normalize(photometric(warp(rgb, m, size), aug, rng)), (to_crop(pts, m) / (size - 1) * 2 - 1).astype(np.float32)


def part_crop(pts: np.ndarray, rng: np.random.Generator) -> Crop:
    """A crop that holds a part of the face, not a face: zoomed in on one landmark (an eye, the mouth: at
    the wrong scale they look like a face to a network that has only seen faces and backgrounds), or the
    face's own crop pushed most of its width off it."""
    c = crop_from_points(pts)
    if rng.random() < 0.6:
        q = pts[rng.integers(len(pts))]
        return Crop(float(q[0]), float(q[1]), c.size * rng.uniform(0.2, 0.5), c.angle + rng.uniform(-0.4, 0.4))
    a = rng.uniform(0, 2 * np.pi)
    d = rng.uniform(0.6, 1.0) * c.size
    return Crop(c.cx + d * np.cos(a), c.cy + d * np.sin(a), c.size * rng.uniform(0.7, 1.4), c.angle)


def negative_sample(size: int, aug: AugmentConfig, rng: np.random.Generator, frames, renders: Renders,
                    real=None) -> np.ndarray:
    """A crop with no whole face in it: a background (real strip, plain, noise, ramp) or a part of a
    render's (or the real actor's) face (:func:`part_crop`)."""
    u = rng.random()
    if u < 0.5:
        if real is not None and rng.random() < 0.5:
            j = rng.integers(len(real[0]))
            img, pts = real[0][j], real[1][j]
        else:
            j = rng.integers(len(renders))
            img, pts = renders.images[j], renders.landmarks[j]
        return normalize(photometric(warp(img, crop_matrix(part_crop(pts, rng), size), size), aug, rng))
    kind = str(rng.choice(["real", "plain", "noise", "ramp"], p=[0.5, 0.1, 0.25, 0.15] if frames else None))
    bg = background(kind if frames or kind != "real" else "noise", size, rng, frames)
    return normalize(photometric(bg, aug, rng))


@torch.no_grad()
def validate(model: RigNet, r: Renders, bf16: bool = False, floor: np.ndarray | None = None) -> dict:
    """Weights MAE, head rotation error (deg, in the view of the crop) and landmark error (crop units) on
    renders ``r``, each cropped around its true landmarks (the network's accuracy given a good crop);
    ``floor``: the shipped per-control floors (:func:`dead_zone`) applied first. The network is left in
    the mode it came in (a training loop's stays in training, a tracker's in eval)."""
    was = model.training
    model.eval()
    s = model.cfg.size
    rng = np.random.default_rng(0)
    maes, rots, pts_err = [], [], []
    for i0 in range(0, len(r), 128):
        ids = range(i0, min(len(r), i0 + 128))
        batch = [rig_sample(r, i, s, None, rng) for i in ids]
        x = torch.from_numpy(np.stack([b[0] for b in batch]))[:, None]
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            p, _, wl, rot = model(x)
        w = torch.sigmoid(wl.float()).numpy()
        if floor is not None:
            w = dead_zone(w, floor)
        maes.append(np.abs(w - np.stack([b[2] for b in batch])).mean(1))
        rp = sixd_to_mat(rot.float().numpy().astype(np.float64))
        rt = sixd_to_mat(np.stack([b[3] for b in batch]).astype(np.float64))
        rots.append(np.rad2deg(mat_angle(rp, rt)))
        pts_err.append(np.abs(p.float().numpy() - np.stack([b[1] for b in batch])).mean((1, 2)))
    model.train(was)
    mae, rot = np.concatenate(maes), np.concatenate(rots)
    return {"weights_mae": float(mae.mean()), "rotation_deg": float(rot.mean()),
            "rotation_deg_p90": float(np.percentile(rot, 90)), "points_l1": float(np.concatenate(pts_err).mean())}


def real_frames(video: str | os.PathLike, labels, every: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """A real actor's training frames (the first 80 % of the video, as the tracker's split; every
    ``every``-th) and their labelled landmarks: ``(images [N, H, W, 3], points [N, 68, 2] px)``."""
    from perfcap.face.train import time_split
    from perfcap.face.video import read_frames, video_info

    lab = labels.valid()
    a, b = time_split(video_info(video).n_frames or int(lab.frames.max()) + 1)["train"]
    keep = (lab.frames >= a) & (lab.frames < b) & (lab.frames % every == 0)
    lab = lab.subset(keep)
    idx, imgs = read_frames(video, lab.frames)
    return imgs, lab.points


def train_rig(train_dirs: list, val_dir: str | os.PathLike, out_dir: str | os.PathLike, cfg: RigTrainConfig,
              resume: bool = True, progress: bool = True, real_backgrounds: bool = True,
              real: tuple[np.ndarray, np.ndarray] | None = None, init: str | os.PathLike | None = None) -> dict:
    """Train; returns a summary dict (also written to ``out_dir/summary.json``).

    ``init``: a shipped rig model or a training checkpoint to start from (fine-tuning): its face network's
    weights and :class:`RigConfig` replace ``cfg.model``; the optimiser and the schedule start fresh. An
    existing ``ckpt.pt`` in ``out_dir`` (with ``resume``) still wins, so an interrupted fine-tune goes on.

    ``real``: ``(images, points)`` of a real actor (:func:`real_frames`); ``cfg.real_frac`` of each batch
    are crops of them, supervised on their landmarks 17-67 only (the jaw contour is defined differently by
    the teacher and by ICT's vertices): the network's features learn real skin, hair and light, which
    renders only approximate."""
    torch.set_num_threads(cfg.threads)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tr, va = render_sets(train_dirs, val_dir)
    frames = []
    if real_backgrounds:
        from perfcap.face.synth import franck_backgrounds

        frames = franck_backgrounds()
    model = network_from(RigNet, cfg, load_rig(init)[0] if init is not None else None)
    ck = out / "ckpt.pt"
    opt, rng, step, best, history, t_spent = begin_training(model, cfg, ck, resume, "a perfcap face rig training checkpoint")
    aug = AugmentConfig()
    s = cfg.model.size
    meta = {"train": [str(d) for d in train_dirs], "val": str(val_dir), "train_renders": len(tr),
            "val_renders": len(va), "names": tr.names}
    if init is not None:
        meta["init"] = Path(init).name

    def save(path: Path) -> None:
        save_checkpoint(path, model, opt, rng, cfg, meta, step, best, history, t_spent)

    bar = progress_bar(cfg.steps, "face rig train", step, dynamic_ncols=True) if progress else None
    model.train()
    n_neg = int(round(cfg.batch * cfg.neg_frac))
    n_real = int(round(cfg.batch * cfg.real_frac)) if real is not None else 0
    cmap = mirror_controls(tr.names)
    ema: dict[str, float] = {}
    while step < cfg.steps:
        t0 = time.time()
        ids = rng.integers(0, len(tr), cfg.batch - n_neg - n_real)
        batch = [rig_sample(tr, int(i), s, aug, rng) for i in ids]
        batch = [(*mirror_crop(x, p), w[cmap], r * MIRROR_6D) if rng.random() < cfg.flip else (x, p, w, r)
                 for x, p, w, r in batch]
        negs = [negative_sample(s, aug, rng, frames, tr, real) for _ in range(n_neg)]
        reals = [real_sample(real[0][j], real[1][j], s, aug, rng) for j in rng.integers(0, len(real[0]), n_real)] \
            if n_real else []
        reals = [mirror_crop(*b) if rng.random() < cfg.flip else b for b in reals]
        x = torch.from_numpy(np.stack(negs + [b[0] for b in reals] + [b[0] for b in batch]))[:, None]
        y_pts = torch.from_numpy(np.stack([b[1] for b in batch]))
        y_w = torch.from_numpy(np.stack([b[2] for b in batch]))
        y_rot = torch.from_numpy(np.stack([b[3] for b in batch]))
        is_face = torch.ones(cfg.batch)
        is_face[:n_neg] = 0
        for g in opt.param_groups:
            g["lr"] = _lr(step, cfg)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16):
            p, logit, wl, rot = model(x)
        k0 = n_neg + n_real
        p_real = p.float()[n_neg:k0]
        p, logit, wl, rot = p.float()[k0:], logit.float(), wl.float()[k0:], rot.float()[k0:]
        losses = {"points": (p - y_pts).abs().mean(),
                  "weights": F.binary_cross_entropy_with_logits(wl, y_w),
                  "rotation": (rot - y_rot).abs().mean(),
                  "face": F.binary_cross_entropy_with_logits(logit, is_face)}
        if n_real:
            y_real = torch.from_numpy(np.stack([b[1] for b in reals]))
            losses["real_points"] = (p_real[:, 17:] - y_real[:, 17:]).abs().mean()
        loss = (cfg.w_points * (losses["points"] + losses.get("real_points", 0.0)) + cfg.w_weights * losses["weights"]
                + cfg.w_rotation * losses["rotation"] + cfg.w_face * losses["face"])
        descend(model, opt, loss)
        step += 1
        t_spent += time.time() - t0
        for k, v in losses.items():
            ema[k] = float(v.detach()) if k not in ema else 0.98 * ema[k] + 0.02 * float(v.detach())
        if bar is not None:
            bar.update(1)
            bar.set_postfix({k: f"{v:.4f}" for k, v in ema.items()}, refresh=False)
        if step % cfg.eval_every == 0 or step == cfg.steps:
            v = validate(model, va)
            history.append({"step": step, **v, "train": dict(ema), "time_s": round(t_spent, 1)})
            print(f"step {step} val weights MAE {v['weights_mae']:.4f} rotation {v['rotation_deg']:.2f} deg "
                  f"points {v['points_l1']:.4f} time {t_spent:.0f}s", file=sys.stderr, flush=True)
            score = v["weights_mae"] + v["rotation_deg"] / 30
            if score < best:
                best = score
                save(out / "best.pt")
        if step % cfg.ckpt_every == 0 or step == cfg.steps:
            save(ck)
    return finish_training(out, bar, model, cfg, meta, step, {"best_val_score": best}, history, t_spent)


DEAD_ZONES = np.linspace(0.0, 0.3, 31)


def dead_zone(w: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Weights ``[..., C]`` with each control's floor ``a [C]`` removed: ``clip((w - a) / (1 - a), 0, 1)``.
    A network trained for the mean leaves a small positive reading on controls it cannot rule out; the
    floor takes it away so an idle face reads 0."""
    return np.clip((w - a) / (1 - a), 0.0, 1.0).astype(np.float32)


@torch.no_grad()
def true_crop_weights(model: RigNet, r: Renders) -> np.ndarray:
    """The network's weights ``[N, C]`` (no floors) on renders ``r``, each cropped from its true landmarks."""
    model.eval()
    rng = np.random.default_rng(0)
    ws = []
    for i0 in range(0, len(r), 128):
        batch = [rig_sample(r, i, model.cfg.size, None, rng) for i in range(i0, min(len(r), i0 + 128))]
        _, _, wl, _ = model(torch.from_numpy(np.stack([b[0] for b in batch]))[:, None])
        ws.append(torch.sigmoid(wl.float()).numpy())
    return np.concatenate(ws)


def calibrate(model: RigNet, r: Renders) -> np.ndarray:
    """The per-control floor ``[C]`` (from :data:`DEAD_ZONES`) that minimises the mean absolute error on
    renders ``r`` (the validation renders, cropped from their true landmarks)."""
    return floors(true_crop_weights(model, r), r.weights[: len(r)])


def floors(w: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Per control, the floor ``[C]`` (from :data:`DEAD_ZONES`) that minimises the mean absolute error of
    readings ``w [N, C]`` against the truth ``t [N, C]``."""
    err = np.stack([np.abs(dead_zone(w, np.full(w.shape[1], a)) - t).mean(0) for a in DEAD_ZONES])
    return DEAD_ZONES[err.argmin(0)].astype(np.float32)


def export_rig(ckpt: str | os.PathLike, out: str | os.PathLike, half: bool = True,
               val_dir: str | os.PathLike | None = None, parts_from: str | os.PathLike | None = None) -> Path:
    """The shipped form of a checkpoint: weights (fp16 when ``half``), config, control names, history, and
    the per-control floors (:func:`calibrate`) measured on the validation renders ``val_dir``; with
    ``parts_from`` (a rig model file with part networks, e.g. the one a fine-tune started from) its eye and
    mouth networks and their floors join the file unchanged."""
    parts = {}
    if parts_from is not None:
        from perfcap.face.parts import PARTS  # parts builds on this module

        src = load_checkpoint(parts_from, "a perfcap face rig model")
        parts = {k: src[k] for k in PARTS if k in src}
    export_model(ckpt, out, half, "perfcap-face-rig", "a perfcap face rig training checkpoint")
    if val_dir is None and not parts:
        return Path(out)
    model, pkg = load_rig(out)  # calibrated as shipped: with the fp16 weights
    if val_dir is not None:
        pkg["meta"]["dead_zone"] = calibrate(model, load_renders([val_dir])).tolist()
        pkg["meta"]["dead_zone_from"] = str(val_dir)
    pkg.update(parts)
    with atomic_path(out) as tmp:
        torch.save(plain(pkg), tmp)
    return Path(out)


def load_rig(path: str | os.PathLike) -> tuple[RigNet, dict]:
    """A shipped rig model or a training checkpoint -> ``(model in eval mode, float32), package``."""
    return load_net(path, RigNet, RigConfig, "a perfcap face rig model")
