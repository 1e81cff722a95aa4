"""Train the per-actor landmark network on one video and its labels.

Split by time (as in production): frames below 80 % of the video train, 80-90 % validate, the last 10 %
test (:func:`time_split`). Each step draws a batch of labelled training frames, crops them around their
labels with random shift/scale/roll, changes their appearance (:mod:`perfcap.face.augment`), and fits
landmarks (L1 in crop units) plus a face score (logistic; negatives are crops off the face and noise).
Checkpoints ``ckpt.pt`` (every ``ckpt_every`` steps and at the end, with optimiser and RNG state, so a
run resumes where it stopped) and ``best.pt`` (lowest validation NME) go to ``out_dir``.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from perfcap.anim.io import atomic_path, write_text_atomic
from perfcap.errors import PerfcapError, no_such
from perfcap.modelfile import load_checkpoint, plain
from perfcap.face.augment import AugmentConfig, jitter_crop, normalize, photometric, to_gray
from perfcap.face.crop import Crop, crop_from_points, crop_matrix, to_crop, warp
from perfcap.face.labels import Labels, check_against_video, interocular
from perfcap.face.model import LandmarkNet, ModelConfig, n_params
from perfcap.face.video import read_frames, video_info


def time_split(n_frames: int) -> dict[str, tuple[int, int]]:
    """``{"train": (0, a), "val": (a, b), "test": (b, n)}`` half-open frame ranges: 80 / 10 / 10 %."""
    a, b = int(round(0.8 * n_frames)), int(round(0.9 * n_frames))
    return {"train": (0, a), "val": (a, b), "test": (b, n_frames)}


@dataclass
class Schedule:
    """What every face training shares: steps, batch, AdamW with a warm-up and a cosine (:func:`_lr`),
    precision, seed, how often it validates and checkpoints, threads."""

    steps: int = 6000
    batch: int = 64
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup: int = 200
    bf16: bool = True  # bfloat16 autocast for the forward/backward (fp32 master weights)
    seed: int = 0
    eval_every: int = 500
    ckpt_every: int = 250
    threads: int = 1


@dataclass
class TrainConfig(Schedule):
    neg_frac: float = 0.15  # share of each batch that holds no face
    augment: bool = True
    model: ModelConfig = field(default_factory=ModelConfig)


def make_sample(
    rgb: np.ndarray, pts: np.ndarray | None, size: int, aug: AugmentConfig, rng: np.random.Generator,
    base: Crop | None = None, negative: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """One training crop. Returns ``(x [S, S] float32 normalised, target [K, 2] crop units -1..1)``.

    A ``negative`` sample is a crop displaced off the face (or pure noise): its target is unused.
    """
    c = base if base is not None else crop_from_points(pts)
    if negative:
        u = rng.random()
        if u < 0.45:  # noise: smooth or fine, grey or coloured, at a random scale
            r = int(rng.choice([3, 6, 12, 24, 48, size]))
            n = rng.uniform(0, 255, (r, r, 3)) if rng.random() < 0.7 else rng.uniform(0, 255, (r, r, 1)).repeat(3, 2)
            img = cv2_resize(n.astype(np.float32), size)
            g = photometric(np.clip(img, 0, 255).astype(np.uint8), aug, rng)
            if rng.random() < 0.3:  # noise over an off-face crop
                a = rng.uniform(0, 2 * np.pi)
                c2 = Crop(c.cx + c.size * np.cos(a), c.cy + c.size * np.sin(a), c.size, 0.0)
                g = 0.5 * g + 0.5 * to_gray(warp(rgb, crop_matrix(c2, size), size))
            return normalize(g), np.zeros((0 if pts is None else len(pts), 2), np.float32)
        a = rng.uniform(0, 2 * np.pi)
        d = rng.uniform(0.75, 1.3) * c.size
        c = Crop(c.cx + d * np.cos(a), c.cy + d * np.sin(a), c.size * rng.uniform(0.5, 1.6), rng.uniform(-0.5, 0.5))
    else:
        c = jitter_crop(c, aug, rng)
    m = crop_matrix(c, size)
    img = photometric(warp(rgb, m, size), aug, rng)
    tgt = np.zeros((0, 2), np.float32) if pts is None else (to_crop(pts, m) / (size - 1) * 2 - 1).astype(np.float32)
    return normalize(img), tgt


def cv2_resize(img: np.ndarray, size: int) -> np.ndarray:
    import cv2

    interp = cv2.INTER_CUBIC if img.shape[0] < size else cv2.INTER_AREA
    return cv2.resize(img, (size, size), interpolation=interp)


def _lr(step: int, cfg: TrainConfig) -> float:
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    t = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
    return cfg.lr * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * min(1.0, t))))


@torch.no_grad()
def val_nme(model: LandmarkNet, images: np.ndarray, pts: np.ndarray, bf16: bool = False) -> float:
    """Mean NME on frames ``images`` [N, H, W, 3] with labels ``pts`` [N, K, 2], crops from the labels."""
    model.eval()
    s = model.cfg.size
    errs = []
    for i0 in range(0, len(images), 128):
        xs, ms = [], []
        for img, p in zip(images[i0 : i0 + 128], pts[i0 : i0 + 128]):
            m = crop_matrix(crop_from_points(p), s)
            xs.append(normalize(to_gray(warp(img, m, s))))
            ms.append(m)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            out, _ = model(torch.from_numpy(np.stack(xs))[:, None])
        q = (out.float().numpy() + 1) / 2 * (s - 1)
        for j, m in enumerate(ms):
            a = np.linalg.inv(m[:, :2])
            src = (q[j] - m[:, 2]) @ a.T
            gt = pts[i0 + j]
            errs.append(np.linalg.norm(src - gt, axis=-1).mean() / interocular(gt))
    model.train()
    return float(np.mean(errs))


def progress_bar(total: int | None, desc: str, initial: int = 0, **kw):
    """The face stage's progress bar on stderr: redrawn every second on a terminal, every 30 s in a log."""
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, file=sys.stderr,
                mininterval=1.0 if sys.stderr.isatty() else 30.0, **kw)


def descend(model: torch.nn.Module, opt: torch.optim.Optimizer, loss: torch.Tensor, clip: float = 5.0) -> None:
    """One optimiser step on ``loss``, the gradient's norm clipped at ``clip``."""
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), clip)
    opt.step()


def begin_training(model: torch.nn.Module, cfg: Schedule, ck: Path, resume: bool, what: str
          ) -> tuple[torch.optim.Optimizer, np.random.Generator, int, float, list, float]:
    """The optimiser (AdamW) and the draws (seeded) of a training, resumed from the checkpoint ``ck`` when
    ``resume`` and it exists (the model's, optimiser's and RNG states loaded in place): ``(optimiser, rng,
    step, best validation score, history, seconds trained)``."""
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    rng = np.random.default_rng(cfg.seed)
    torch.manual_seed(cfg.seed)
    if not (resume and ck.exists()):
        return opt, rng, 0, float("inf"), [], 0.0
    st = load_checkpoint(ck, what)
    model.load_state_dict(st["model"])
    opt.load_state_dict(st["opt"])
    rng.bit_generator.state = st["rng"]
    torch.set_rng_state(st["torch_rng"])
    print(f"resumed from {ck} at step {st['step']}", file=sys.stderr)
    return opt, rng, st["step"], st["best"], st["history"], st.get("time_s", 0.0)


def network_from(net, cfg: Schedule, start: torch.nn.Module | None) -> torch.nn.Module:
    """A new ``net(cfg.model)`` for training: initialised at random, or, to fine-tune, a copy of ``start``
    (whose config then replaces ``cfg.model``; float32 copies: a shipped model stores fp16)."""
    if start is None:
        return net(cfg.model)
    cfg.model = start.cfg
    model = net(cfg.model)
    model.load_state_dict(start.state_dict())
    return model


def save_checkpoint(path: Path, model: torch.nn.Module, opt: torch.optim.Optimizer, rng: np.random.Generator,
                    cfg, meta: dict, step: int, best: float, history: list, t_spent: float) -> None:
    """A resumable training checkpoint of tensors and plain data (it loads with ``weights_only``)."""
    st = {"model": model.state_dict(), "opt": opt.state_dict(), "step": step, "best": best, "history": history,
          "rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(), "config": asdict(cfg),
          "model_config": cfg.model.to_dict(), "meta": meta, "time_s": t_spent}
    with atomic_path(path) as tmp:
        torch.save(plain(st), tmp)


def train(
    video: str | os.PathLike, labels: Labels, out_dir: str | os.PathLike, cfg: TrainConfig,
    resume: bool = True, progress: bool = True, init: str | os.PathLike | None = None,
) -> dict:
    """Train; returns a summary dict (also written to ``out_dir/summary.json``).

    ``init``: a shipped model or a training checkpoint to start from (fine-tuning): its weights and its
    :class:`ModelConfig` replace ``cfg.model``; the optimiser and the schedule start fresh. Its landmark
    count must be that of ``labels``. An existing ``ckpt.pt`` in ``out_dir`` (with ``resume``) still wins:
    the run resumes there, so an interrupted fine-tune goes on where it stopped.
    """
    torch.set_num_threads(cfg.threads)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    info = video_info(video)
    n_frames = info.n_frames or int(labels.frames.max()) + 1
    check_against_video(labels, n_frames, info.width, info.height)
    lab = labels.valid()
    sp = time_split(n_frames)
    tr = lab.subset((lab.frames >= sp["train"][0]) & (lab.frames < sp["train"][1]))
    va = lab.subset((lab.frames >= sp["val"][0]) & (lab.frames < sp["val"][1]))
    if len(tr.frames) < 1:
        raise PerfcapError(f"no labelled frames in the training split (frames {sp['train'][0]}-{sp['train'][1] - 1})")
    start = None
    if init is not None:
        start, _ = load_model(init)
        if start.cfg.n_points != lab.n_points:
            raise PerfcapError(f"{init}: the model has {start.cfg.n_points} landmarks, the labels have "
                               f"{lab.n_points}; fine-tuning needs the same landmark set")
    cfg.model.n_points = lab.n_points  # with ``init``, its config replaces cfg.model (network_from)
    # validation: every 4th labelled val frame keeps it quick
    va = va.subset(np.arange(len(va.frames)) % 4 == 0)
    need = np.concatenate([tr.frames, va.frames])
    idx, imgs = read_frames(video, need)
    pos = {int(f): i for i, f in enumerate(idx)}
    tr_img = np.stack([imgs[pos[int(f)]] for f in tr.frames])
    va_img = np.stack([imgs[pos[int(f)]] for f in va.frames]) if len(va.frames) else None
    del imgs

    model = network_from(LandmarkNet, cfg, start)
    del start
    ck = out / "ckpt.pt"
    opt, rng, step, best, history, t_spent = begin_training(model, cfg, ck, resume, "a perfcap face training checkpoint")
    aug = AugmentConfig() if cfg.augment else AugmentConfig.off()
    s = cfg.model.size
    meta = {"video": Path(video).name, "n_frames": n_frames, "split": sp, "train_frames": len(tr.frames),
            "val_frames": len(va.frames), "labels_meta": labels.meta, "width": info.width, "height": info.height,
            "fps": info.fps}
    if init is not None:
        meta["init"] = Path(init).name

    def save(path: Path) -> None:
        save_checkpoint(path, model, opt, rng, cfg, meta, step, best, history, t_spent)

    bar = progress_bar(cfg.steps, "face train", step, dynamic_ncols=True) if progress else None
    model.train()
    n_neg = int(round(cfg.batch * cfg.neg_frac))
    loss_ema = None
    while step < cfg.steps:
        t0 = time.time()
        ids = rng.integers(0, len(tr.frames), cfg.batch)
        xs, ys = [], []
        for j, i in enumerate(ids):
            x, y = make_sample(tr_img[i], tr.points[i], s, aug, rng, negative=j < n_neg)
            xs.append(x)
            ys.append(y if j >= n_neg else np.zeros_like(tr.points[i]))
        x = torch.from_numpy(np.stack(xs))[:, None]
        y = torch.from_numpy(np.stack(ys))
        is_face = torch.ones(cfg.batch)
        is_face[:n_neg] = 0
        for g in opt.param_groups:
            g["lr"] = _lr(step, cfg)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16):
            pred, logit = model(x)
        pred, logit = pred.float(), logit.float()
        l_pts = (pred[n_neg:] - y[n_neg:]).abs().mean()
        l_face = F.binary_cross_entropy_with_logits(logit, is_face)
        loss = l_pts + 0.05 * l_face
        descend(model, opt, loss)
        step += 1
        t_spent += time.time() - t0
        lp = float(l_pts.detach())
        loss_ema = lp if loss_ema is None else 0.98 * loss_ema + 0.02 * lp
        if bar is not None:
            bar.update(1)
            bar.set_postfix(l1=f"{loss_ema:.4f}", face=f"{float(l_face.detach()):.3f}", refresh=False)
        if (step % cfg.eval_every == 0 or step == cfg.steps) and va_img is not None:
            v = val_nme(model, va_img, va.points)
            history.append({"step": step, "val_nme": v, "train_l1": loss_ema, "time_s": round(t_spent, 1)})
            print(f"step {step} val_nme {v:.4f} train_l1 {loss_ema:.4f} time {t_spent:.0f}s", file=sys.stderr, flush=True)
            if v < best:
                best = v
                save(out / "best.pt")
        if step % cfg.ckpt_every == 0 or step == cfg.steps:
            save(ck)
    return finish_training(out, bar, model, cfg, meta, step, {"best_val_nme": best}, history, t_spent)


def finish_training(out: Path, bar, model: torch.nn.Module, cfg: Schedule, meta: dict, step: int, best: dict,
                    history: list, t_spent: float) -> dict:
    """Close the progress bar and write ``out/summary.json``: steps, ``best`` (its validation score under
    the training's own name), time, history, parameters, config, metadata. Returns the summary."""
    if bar is not None:
        bar.close()
    summary = {"steps": step, **best, "train_time_s": round(t_spent, 1), "history": history,
               "params": n_params(model), "config": asdict(cfg), "meta": meta}
    write_text_atomic(out / "summary.json", json.dumps(summary, indent=1, default=str))
    return summary


def export_model(ckpt: str | os.PathLike, out: str | os.PathLike, half: bool = True,
                 fmt: str = "perfcap-face-model", what: str = "a perfcap face training checkpoint") -> Path:
    """Write the shipped form of a checkpoint: weights (fp16 when ``half``), model config, metadata."""
    st = load_checkpoint(ckpt, what)
    pkg = {"format": fmt, "version": 1, "model": shipped_weights(st["model"], half), "model_config": st["model_config"],
           "meta": st["meta"], "step": st["step"], "train_time_s": st.get("time_s"), "history": st["history"]}
    with atomic_path(out, [ckpt]) as tmp:
        torch.save(plain(pkg), tmp)
    return Path(out)


def shipped_weights(state: dict, half: bool = True) -> dict:
    """A state dict as shipped: floating-point tensors in fp16 when ``half``."""
    return {k: (v.half() if half and v.is_floating_point() else v) for k, v in state.items()}


def load_net(path: str | os.PathLike, net, config_cls, what: str) -> tuple[torch.nn.Module, dict]:
    """A shipped model or a training checkpoint -> ``(net(config) in eval mode, float32, package dict)``;
    configs whose sizes cannot build a network are refused."""
    p = Path(path)
    if not p.exists():
        raise no_such(p, hint=what)
    st = load_checkpoint(p, what)  # tensors and plain data: no code runs on load
    return net_from(st, p, net, config_cls, what), st


def net_from(doc: dict, p: Path, net, config_cls, what: str) -> torch.nn.Module:
    """``net(config)`` from a loaded model entry ``doc`` (``model_config``, ``model``) of the file ``p``, in
    eval mode, float32; configs whose sizes cannot build a network are refused."""
    from perfcap.modelfile import build_model, config_from

    cfg = config_from(config_cls, doc.get("model_config"), p, what)
    sizes = [v for v in vars(cfg).values() if isinstance(v, int)] + list(cfg.widths)
    if cfg.size < 2 ** (len(cfg.widths) + 1) or min(sizes) < 1:
        raise PerfcapError(f"{p}: not {what} (config out of range: {cfg})")
    return build_model(lambda: net(cfg), doc.get("model"), p, what)


def load_model(path: str | os.PathLike) -> tuple[LandmarkNet, dict]:
    """A shipped landmark model or a training checkpoint -> ``(model in eval mode, float32), package``."""
    return load_net(path, LandmarkNet, ModelConfig, "a perfcap face model")
