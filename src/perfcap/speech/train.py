"""Training the U-Net on cached TTS data (see :mod:`perfcap.speech.data`), nanoGPT style: one loop.

Each step draws ``batch`` random crops of ``crop_s`` seconds from the training utterances and augments them
on the fly, on the audio, before the features are computed:

- speed (tempo) 0.8..1.25x by resampling; the target curves are re-timed by the same factor;
- loudness -20..+6 dB; additive white or pink noise at 5..40 dB SNR; room reverberation (a synthetic
  exponentially decaying impulse response, RT60 0.15..0.9 s, mixed with the dry signal);
- pitch: drawn at generation time (espeak-ng pitch/range, mbrola ``-f``); the speed change also shifts it.

Loss: L1 on all controls (jawOpen x3, mouthClose x2) plus L1 on the frame-to-frame velocity.
Checkpoints (model, optimiser, step, RNG) every ``ckpt_every`` steps to ``out/ckpt.pt``; ``resume=True``
continues from it. The best validation jawOpen correlation is kept as ``out/best.pt``.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from scipy.signal import fftconvolve

from perfcap.errors import PerfcapError
from perfcap.speech import data as data_mod
from perfcap.speech.controls import CONTROLS, INDEX, N_CONTROLS
from perfcap.speech.features import FPS, HOP, N_FEATURES, SR, mfcc
from perfcap.speech.model import UNet1D, UNetConfig, save


@dataclass
class TrainConfig:
    data: str = ""
    out: str = "runs/speech"
    steps: int = 6000
    batch: int = 16
    crop_s: float = 4.0
    lr: float = 2e-3
    weight_decay: float = 1e-2
    warmup: int = 200
    ckpt_every: int = 500
    eval_every: int = 1000
    seed: int = 0
    threads: int = 1
    bf16: bool = False
    widths: tuple[int, ...] = (64, 96, 128, 160)
    aug: bool = True
    p_speed: float = 0.7
    p_noise: float = 0.5
    p_reverb: float = 0.35
    extra: dict = field(default_factory=dict)


# ------------------------------------------------------------------------------------- augmentation
def pink_noise(n: int, rng: np.random.Generator) -> np.ndarray:
    f = np.fft.rfft(rng.standard_normal(n))
    f /= np.sqrt(np.arange(1, len(f) + 1))
    x = np.fft.irfft(f, n)
    return x / (x.std() + 1e-9)


def room_ir(rng: np.random.Generator, rt60: float) -> np.ndarray:
    """A synthetic room impulse response at 16 kHz: direct path + exponentially decaying noise."""
    n = int(rt60 * SR)
    t = np.arange(n) / SR
    ir = rng.standard_normal(n) * np.exp(-6.9 * t / rt60)
    ir[: int(0.003 * SR)] = 0
    ir[0] = 1.0
    return ir / np.sqrt((ir ** 2).sum())


def augment(audio: np.ndarray, rng: np.random.Generator, cfg: TrainConfig) -> np.ndarray:
    """Loudness, noise and reverberation on 16 kHz audio ``[samples]`` (same length out)."""
    x = audio.astype(np.float64)
    if rng.random() < cfg.p_reverb:
        wet = fftconvolve(x, room_ir(rng, rng.uniform(0.15, 0.9)))[: len(x)]
        mix = rng.uniform(0.3, 1.0)
        x = (1 - mix) * x + mix * wet * (np.abs(x).max() / (np.abs(wet).max() + 1e-9))
    x = x * 10 ** (rng.uniform(-20, 6) / 20)
    if rng.random() < cfg.p_noise:
        noise = rng.standard_normal(len(x)) if rng.random() < 0.5 else pink_noise(len(x), rng)
        p_sig = np.mean(x ** 2) + 1e-10
        snr = rng.uniform(5, 40)
        x = x + noise * np.sqrt(p_sig / 10 ** (snr / 10))
    return np.clip(x, -1, 1).astype(np.float32)


def crop(utt: dict, n_frames: int, speed: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A random crop of ``n_frames`` output frames at ``speed`` (>1 faster): audio ``[(n_frames-1)*160]``
    and re-timed curves ``[n_frames, N_CONTROLS]``. Short utterances are padded with silence (rest)."""
    a = utt["audio"].astype(np.float32) / 32768.0
    c = utt["curves"].astype(np.float32)
    n_src = int(math.ceil(n_frames * speed)) + 2  # source frames needed
    start = int(rng.integers(-n_src // 4, max(1, len(c) - n_src * 3 // 4)))
    # source time of output frame k: (start + k*speed) frames
    src_t = start + np.arange(n_frames) * speed
    ci = np.clip(src_t, 0, len(c) - 1)
    k0 = np.floor(ci).astype(int)
    k1 = np.minimum(k0 + 1, len(c) - 1)
    w = (ci - k0)[:, None]
    curves = (1 - w) * c[k0] + w * c[k1]
    curves[(src_t < 0) | (src_t > len(c) - 1)] = 0.0
    n_out = (n_frames - 1) * HOP
    s_pos = start * HOP + np.arange(n_out) * speed  # source sample positions
    valid = (s_pos >= 0) & (s_pos < len(a) - 1)
    sp = np.clip(s_pos, 0, len(a) - 2)
    i0 = sp.astype(int)
    fr = sp - i0
    out = (1 - fr) * a[i0] + fr * a[i0 + 1]
    out[~valid] = 0.0
    return out.astype(np.float32), curves.astype(np.float32)


def make_batch(utts: list[dict], cfg: TrainConfig, rng: np.random.Generator, aug: bool = True):
    n_frames = int(cfg.crop_s * FPS)
    feats, targets = [], []
    for _ in range(cfg.batch):
        u = utts[int(rng.integers(len(utts)))]
        speed = rng.uniform(0.8, 1.25) if aug and rng.random() < cfg.p_speed else 1.0
        a, c = crop(u, n_frames, speed, rng)
        if aug:
            a = augment(a, rng, cfg)
        f = mfcc(a)[:n_frames]
        feats.append(f)
        targets.append(c)
    return torch.from_numpy(np.stack(feats)), torch.from_numpy(np.stack(targets))


# ------------------------------------------------------------------------------------- loss, metrics
_W = torch.ones(N_CONTROLS)
_W[INDEX["jawOpen"]] = 3.0
_W[INDEX["mouthClose"]] = 2.0


def loss_fn(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """L1 (weighted) + 0.5 * L1 of velocities; ``[B, T, C]`` each."""
    l1 = ((pred - target).abs() * _W).mean()
    vel = ((pred[:, 1:] - pred[:, :-1]) - (target[:, 1:] - target[:, :-1])).abs().mean() * 0.5 * FPS / 10
    return l1 + vel


def pearson(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a - a.mean(), b - b.mean()
    d = np.sqrt((a * a).sum() * (b * b).sum())
    return float((a * b).sum() / d) if d > 0 else float("nan")


@torch.no_grad()
def quick_eval(model: UNet1D, val: list[dict], max_utts: int = 120) -> dict:
    """Per-language jawOpen r and mean MAE on (a subset of) the held-out utterances, no augmentation."""
    model.eval()
    res: dict[str, list] = {}
    for u in val[:max_utts]:
        f = torch.from_numpy(mfcc(u["audio"].astype(np.float32) / 32768.0))[None]
        p = model(f)[0].numpy()
        t = u["curves"].astype(np.float32)
        n = min(len(p), len(t))
        res.setdefault(u["meta"]["language"], []).append((p[:n], t[:n]))
    out = {}
    for lang, pairs in res.items():
        P = np.concatenate([p for p, _ in pairs])
        T = np.concatenate([t for _, t in pairs])
        out[lang] = {"jawOpen_r": round(pearson(P[:, INDEX["jawOpen"]], T[:, INDEX["jawOpen"]]), 4),
                     "mae": round(float(np.abs(P - T).mean()), 4)}
    model.train()
    return out


# ------------------------------------------------------------------------------------- the loop
def train(cfg: TrainConfig, resume: bool = False, progress: bool = True) -> Path:
    """Train; returns the path of the best checkpoint (``out/best.pt``)."""
    from tqdm import tqdm

    torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    train_utts = data_mod.load_split(cfg.data, "train")
    val_utts = data_mod.load_split(cfg.data, "val")
    rng = np.random.default_rng(cfg.seed)
    torch.manual_seed(cfg.seed)
    # interleave val languages so a subset covers all of them
    rs = np.random.default_rng(1)
    val_utts = [val_utts[i] for i in rs.permutation(len(val_utts))]

    model = UNet1D(UNetConfig(n_in=N_FEATURES, n_out=N_CONTROLS, widths=tuple(cfg.widths)))
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    step, best, history = 0, -1.0, []
    ck_path = out / "ckpt.pt"
    if resume:
        if not ck_path.exists():
            raise PerfcapError(f"nothing to resume: {ck_path} not found")
        ck = torch.load(ck_path, weights_only=False)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["opt"])
        step, best, history = ck["step"], ck["best"], ck["history"]
        rng.bit_generator.state = ck["rng"]
    else:
        # feature normalisation from un-augmented training crops
        fs = np.concatenate([mfcc(train_utts[i]["audio"].astype(np.float32) / 32768.0)
                             for i in rng.choice(len(train_utts), min(300, len(train_utts)), replace=False)])
        model.mean.copy_(torch.from_numpy(fs.mean(0)))
        model.std.copy_(torch.from_numpy(fs.std(0) + 1e-3))

    def lr_at(s: int) -> float:
        if s < cfg.warmup:
            return cfg.lr * (s + 1) / cfg.warmup
        return cfg.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * (s - cfg.warmup) / max(1, cfg.steps - cfg.warmup))))

    def checkpoint() -> None:
        tmp = ck_path.with_suffix(".tmp")
        torch.save({"model": model.state_dict(), "opt": opt.state_dict(), "step": step, "best": best,
                    "history": history, "rng": rng.bit_generator.state, "config": asdict(cfg)}, tmp)
        tmp.replace(ck_path)

    model.train()
    t0 = time.time()
    bar = tqdm(total=cfg.steps, initial=step, desc="speech train", disable=not progress, unit="step")
    run_loss = None
    while step < cfg.steps:
        for g in opt.param_groups:
            g["lr"] = lr_at(step)
        x, y = make_batch(train_utts, cfg, rng, aug=cfg.aug)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16):
            pred = model(x)
        loss = loss_fn(pred.float(), y)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        step += 1
        run_loss = loss.item() if run_loss is None else 0.98 * run_loss + 0.02 * loss.item()
        bar.update(1)
        bar.set_postfix(loss=f"{run_loss:.4f}", lr=f"{lr_at(step):.1e}")
        if step % cfg.eval_every == 0 or step == cfg.steps:
            ev = quick_eval(model, val_utts)
            history.append({"step": step, "loss": round(run_loss, 5), "val": ev, "time_s": round(time.time() - t0, 1)})
            bar.write(json.dumps(history[-1]))
            score = float(np.mean([v["jawOpen_r"] for v in ev.values()]))
            if score > best:
                best = score
                save(model, out / "best.pt", extra={"step": step, "val": ev, "train_config": asdict(cfg),
                                                    "controls": CONTROLS})
        if step % cfg.ckpt_every == 0 or step == cfg.steps:
            checkpoint()
    bar.close()
    save(model, out / "last.pt", extra={"step": step, "train_config": asdict(cfg), "controls": CONTROLS})
    (out / "history.json").write_text(json.dumps(history, indent=1))
    return out / "best.pt"
