"""Training the U-Net on cached speech data (see :mod:`perfcap.speech.data`), nanoGPT style: one loop.

Each step draws ``batch`` random crops of ``crop_s`` seconds from the training utterances (real and neural-TTS
ones drawn with probability ``real_share``, see :func:`group_of`) and augments them on the fly, on the audio,
before the features are computed (:func:`augment`): what real recordings have and TTS lacks.

- speed (tempo) 0.8..1.25x by resampling, which moves pitch and formants (vocal-tract length) with it; the
  target curves are re-timed by the same factor;
- microphone colouring (random peaking/shelving EQ, +-9 dB), band limits (telephone 300-3400 Hz, or a
  low-pass 3.5..7 kHz) and codecs (8 kHz mu-law), loudness -20..+6 dB;
- room reverberation (a synthetic exponentially decaying impulse response, RT60 0.15..0.9 s);
- background noise at 0..30 dB SNR: white, pink, or babble (other training utterances mixed down).

Loss (:func:`loss_fn`): each control's error divided by that control's spread in the training targets, so a
control that is small most of the time weighs as much as ``jawOpen``; squared error (whose optimum is the mean)
beside L1 (whose optimum is the median: 0 for a control that is 0 most of the time, which is how the first
model lost ``mouthClose``, ``mouthPress`` and ``mouthRoll``); the lip aperture's own error, weighted up on the
frames where the rules shut the lips; frame-to-frame velocity. With a cue head (``cue_head``, or a starting
model that has one): the cross-entropy of its mouth shapes against the reference's (:func:`shape_targets`),
weighted ``cue_weight``.

Checkpoints (model, optimiser, step, RNG) every ``ckpt_every`` steps to ``out/ckpt.pt``; ``resume=True``
continues from it. The best validation score (:func:`val_score`) is kept as ``out/best.pt``.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from scipy.signal import fftconvolve, lfilter, resample_poly, sosfilt, butter

from perfcap.anim.io import atomic_path, write_text_atomic
from perfcap.errors import no_such
from perfcap.speech import data as data_mod
from perfcap.speech.controls import CONTROLS, CUE_SHAPES, INDEX, N_CONTROLS, lip_aperture
from perfcap.speech.evaluate import closure_counts, kind_of, pearson, phones_of, reference_shapes
from perfcap.speech.features import FPS, HOP, N_FEATURES, SR, mfcc
from perfcap.speech.model import UNet1D, UNetConfig, load, save, with_cue_head

REST = CUE_SHAPES.index("X")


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
    norm: str = "cmvn"  # feature normalisation in the model: "cmvn" (local), "both" (raw + cmvn) or "global"
    loss: str = "balanced"  # "balanced" (per-control scale, L1 + L2, lip aperture) or "l1" (the first model's)
    real_share: float = 0.3  # share of crops drawn from real and neural-TTS utterances (when there are any)
    aug: bool = True
    p_speed: float = 0.7
    p_noise: float = 0.5
    p_reverb: float = 0.35
    p_mic: float = 0.5
    p_band: float = 0.3
    snr_db: tuple[float, float] = (0.0, 30.0)
    init: str = ""  # start from this model file (its weights and normalisation) instead of a fresh one
    cue_head: bool = False  # learn Rhubarb's mouth shapes beside the curves (see model.with_cue_head)
    cue_weight: float = 0.05  # the cue head's cross-entropy, against the curves' loss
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


def peaking_eq(x: np.ndarray, f0_hz: float, gain_db: float, q: float) -> np.ndarray:
    """One peaking biquad (RBJ cookbook) on 16 kHz ``x`` ``[samples]``: a microphone's or a room's bump."""
    a_ = 10 ** (gain_db / 40)
    w0 = 2 * np.pi * f0_hz / SR
    alpha = np.sin(w0) / (2 * q)
    b = np.array([1 + alpha * a_, -2 * np.cos(w0), 1 - alpha * a_])
    a = np.array([1 + alpha / a_, -2 * np.cos(w0), 1 - alpha / a_])
    return lfilter(b / a[0], a / a[0], x)


def mic_colour(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Random microphone colouring: 2-4 peaking filters (100 Hz..6 kHz, +-9 dB) and a gentle tilt."""
    for _ in range(int(rng.integers(2, 5))):
        x = peaking_eq(x, float(np.exp(rng.uniform(np.log(100), np.log(6000)))), rng.uniform(-9, 9),
                       rng.uniform(0.5, 2.5))
    return lfilter([1.0, -rng.uniform(-0.5, 0.9)], [1.0], x)  # pre-emphasis-like tilt, either way


def band_limit(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A telephone line (300-3400 Hz through 8 kHz mu-law) or a low-pass at 3.5..7 kHz."""
    if rng.random() < 0.5:
        y = sosfilt(butter(4, [300, 3400], "bandpass", fs=SR, output="sos"), x)
        y8 = resample_poly(y, 1, 2)
        peak = np.abs(y8).max() + 1e-9
        mu = 255.0
        q = np.round(np.sign(y8 / peak) * np.log1p(mu * np.abs(y8 / peak)) / np.log1p(mu) * 127) / 127
        y8 = np.sign(q) * np.expm1(np.abs(q) * np.log1p(mu)) / mu * peak
        return resample_poly(y8, 2, 1)[: len(x)]
    return sosfilt(butter(6, rng.uniform(3500, 7000), "lowpass", fs=SR, output="sos"), x)


def augment(audio: np.ndarray, rng: np.random.Generator, cfg: TrainConfig,
            babble: list[np.ndarray] | None = None) -> np.ndarray:
    """Microphone, band limit, codec, reverberation, loudness and noise on 16 kHz ``audio`` ``[samples]``
    (same length out). ``babble``: other utterances' audio to mix down as background speech."""
    x = audio.astype(np.float64)
    if rng.random() < cfg.p_mic:
        x = mic_colour(x, rng)
    if rng.random() < cfg.p_reverb:
        wet = fftconvolve(x, room_ir(rng, rng.uniform(0.15, 0.9)))[: len(x)]
        mix = rng.uniform(0.3, 1.0)
        x = (1 - mix) * x + mix * wet * (np.abs(x).max() / (np.abs(wet).max() + 1e-9))
    if rng.random() < cfg.p_band:
        x = band_limit(x, rng)
    x = x * 10 ** (rng.uniform(-20, 6) / 20)
    if rng.random() < cfg.p_noise:
        kind = rng.random()
        if babble and kind < 0.3:  # background talkers: 2-5 other utterances, far away
            noise = np.zeros(len(x))
            for _ in range(int(rng.integers(2, 6))):
                b = babble[int(rng.integers(len(babble)))]
                o = int(rng.integers(0, max(1, len(b) - len(x))))
                seg = b[o:o + len(x)].astype(np.float64)
                noise[: len(seg)] += seg
            noise /= noise.std() + 1e-9
        elif kind < 0.65:
            noise = rng.standard_normal(len(x))
        else:
            noise = pink_noise(len(x), rng)
        p_sig = np.mean(x ** 2) + 1e-10
        snr = rng.uniform(*cfg.snr_db)
        x = x + noise * np.sqrt(p_sig / 10 ** (snr / 10))
    peak = np.abs(x).max()
    if peak > 1:  # a recording that clipped would have been set lower: keep the shape, not the clipping
        x = x / peak
    return x.astype(np.float32)


def crop(utt: dict, n_frames: int, speed: float, rng: np.random.Generator
         ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """A random crop of ``n_frames`` output frames at ``speed`` (>1 faster): audio ``[(n_frames-1)*160]``,
    re-timed curves ``[n_frames, N_CONTROLS]`` and, when the utterance has them (``utt["shapes"]``, indices
    into ``CUE_SHAPES``), its mouth shapes ``[n_frames]`` (the nearest source frame's). Short utterances are
    padded with silence (rest)."""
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
    shapes = None
    if "shapes" in utt:
        shapes = utt["shapes"][np.clip(np.round(src_t).astype(int), 0, len(c) - 1)]
        shapes[(src_t < 0) | (src_t > len(c) - 1)] = REST
    return out.astype(np.float32), curves.astype(np.float32), shapes


def group_of(meta: dict) -> str:
    """``"real"`` for real recordings (also processed ones) and neural TTS (voices closer to a person's; the kinds of
    :func:`perfcap.speech.evaluate.kind_of`), else ``"synthetic"``."""
    return "real" if kind_of(meta) in ("real", "real_processed", "neural_tts") else "synthetic"


def join_short(utts: list[dict], min_frames: int = 300) -> list[dict]:
    """Consecutive utterances of the same voice joined until each lasts ``min_frames`` (100 Hz), so a crop of
    isolated words (FSDD's digits) is not mostly padding. Each piece is cut to whole 10 ms frames first, so the
    joined curves stay on the joined audio's frame grid."""
    out: list[dict] = []
    run: list[dict] = []

    def flush() -> None:
        if not run:
            return
        if len(run) == 1:
            out.append(run[0])
        else:
            a = np.concatenate([u["audio"][: (len(u["audio"]) // HOP) * HOP] for u in run])
            c = np.concatenate([u["curves"][: len(u["audio"]) // HOP] for u in run])
            c = np.concatenate([c, c[-1:]])  # frames = samples // HOP + 1
            out.append({"audio": a, "curves": c, "meta": {**run[0]["meta"], "joined": len(run)}})
            if "shapes" in run[0]:
                sh = np.concatenate([u["shapes"][: len(u["audio"]) // HOP] for u in run])
                out[-1]["shapes"] = np.concatenate([sh, sh[-1:]])
        run.clear()

    for u in utts:
        if run and (u["meta"].get("voice") != run[0]["meta"].get("voice")
                    or u["meta"].get("engine") != run[0]["meta"].get("engine")):
            flush()
        run.append(u)
        if sum(len(x["curves"]) for x in run) >= min_frames:
            flush()
    flush()
    return out


def draw_weights(utts: list[dict], real_share: float) -> np.ndarray:
    """Sampling probabilities ``[len(utts)]``: ``real_share`` of the draws go to the real group (when it is
    not empty), each utterance within its group weighted by its length."""
    real = np.array([group_of(u["meta"]) == "real" for u in utts])
    dur = np.array([len(u["curves"]) for u in utts], np.float64)
    w = np.zeros(len(utts))
    for mask, share in ((real, real_share), (~real, 1 - real_share)):
        if mask.any():
            w[mask] = share * dur[mask] / dur[mask].sum()
    return w / w.sum()


def make_batch(utts: list[dict], cfg: TrainConfig, rng: np.random.Generator, aug: bool = True,
               p: np.ndarray | None = None):
    """Features ``[batch, frames, 39]``, targets ``[batch, frames, N_CONTROLS]`` and mouth shapes
    ``[batch, frames]`` (int64, ``None`` when the utterances have none) of random crops."""
    n_frames = int(cfg.crop_s * FPS)
    feats, targets, shapes = [], [], []
    idx = rng.choice(len(utts), cfg.batch, p=p)
    babble = [utts[int(i)]["audio"] for i in rng.integers(0, len(utts), 6)] if aug else None
    for i in idx:
        u = utts[int(i)]
        speed = rng.uniform(0.8, 1.25) if aug and rng.random() < cfg.p_speed else 1.0
        a, c, sh = crop(u, n_frames, speed, rng)
        if aug:
            a = augment(a, rng, cfg, babble)
        feats.append(mfcc(a)[:n_frames])
        targets.append(c)
        shapes.append(sh)
    sh = torch.from_numpy(np.stack(shapes).astype(np.int64)) if shapes[0] is not None else None
    return torch.from_numpy(np.stack(feats)), torch.from_numpy(np.stack(targets)), sh


def shape_targets(u: dict) -> np.ndarray:
    """The reference mouth shapes of an utterance ``[frames]`` (indices into ``CUE_SHAPES``): the rules
    curves' shapes with ``H`` from the phones, as :func:`perfcap.speech.evaluate.reference_shapes` scores."""
    sh = reference_shapes(u["curves"].astype(np.float32), phones_of(u["meta"]))
    return (sh[:, None] == np.array(list(CUE_SHAPES))[None]).argmax(1).astype(np.int8)


# ------------------------------------------------------------------------------------- loss, metrics
_W = torch.ones(N_CONTROLS)
_W[INDEX["jawOpen"]] = 3.0
_W[INDEX["mouthClose"]] = 2.0
_CLOSE = INDEX["mouthClose"]


def control_scale(utts: list[dict], n: int = 400) -> torch.Tensor:
    """Each control's spread in the training targets ``[N_CONTROLS]``: its std, floored at 0.02 so a control
    the rules never drive does not get a huge weight."""
    c = np.concatenate([u["curves"].astype(np.float32) for u in utts[:n]])
    return torch.from_numpy(np.maximum(c.std(0), 0.02).astype(np.float32))


def loss_fn(pred: torch.Tensor, target: torch.Tensor, scale: torch.Tensor | None = None,
            kind: str = "balanced") -> torch.Tensor:
    """Curves ``[B, T, C]`` each. ``"l1"``: weighted L1 + velocity L1 (the first model's loss). ``"balanced"``:
    per-control scaled L1 + L2 (jawOpen x3, mouthClose x2), lip-aperture L1 (x10 on the frames where the rules shut the lips), velocity."""
    vel = ((pred[:, 1:] - pred[:, :-1]) - (target[:, 1:] - target[:, :-1])).abs()
    if kind == "l1":
        return ((pred - target).abs() * _W).mean() + vel.mean() * 0.5 * FPS / 10
    e = (pred - target) / scale
    per = (e.abs() + 0.5 * e * e) * _W  # jawOpen and mouthClose still count most
    ap_t = lip_aperture(target)
    shut = (target[..., _CLOSE] > 0.02) & (ap_t < 0.03)  # the rules' closures (p, b, m)
    ap = (lip_aperture(pred) - ap_t).abs() * (1 + 9 * shut.float()) / 0.05
    return 0.1 * per.mean() + 0.05 * ap.mean() + (vel / scale).mean() * 0.02 * FPS / 10


def val_key(meta: dict) -> str:
    """Validation group: the language of synthetic voices, else the engine (``piper``, ``fsdd``, ...)."""
    return meta["language"] if group_of(meta) == "synthetic" else meta.get("engine", "real")


@torch.no_grad()
def quick_eval(model: UNet1D, val: list[dict], max_utts: int = 120) -> dict:
    """Per validation group (:func:`val_key`): jawOpen r, mean r over the controls the rules drive, the
    bilabial closures shut and (with a cue head) its mouth-shape frame accuracy, on up to ``max_utts // 3``
    held-out utterances of each group."""
    model.eval()
    res: dict[str, list] = {}
    per_key: dict[str, int] = {}
    for u in val:
        key = val_key(u["meta"])
        per_key[key] = per_key.get(key, 0) + 1
        if per_key[key] > max_utts // 3:
            continue
        f = torch.from_numpy(mfcc(u["audio"].astype(np.float32) / 32768.0))[None]
        y = model(f)[0].numpy()
        p, t = y[:, :N_CONTROLS], u["curves"].astype(np.float32)
        n = min(len(p), len(t))
        hits = -1
        if model.cfg.n_cues:
            sh = u["shapes"] if "shapes" in u else shape_targets(u)  # train() computes them once
            hits = int((y[:n, N_CONTROLS:].argmax(1) == sh[:n]).sum())
        res.setdefault(key, []).append((p[:n], t[:n], closure_counts(p[:n], phones_of(u["meta"])), hits))
    out = {}
    for key, items in res.items():
        P = np.concatenate([p for p, _, _, _ in items])
        T = np.concatenate([t for _, t, _, _ in items])
        driven = [i for i in range(N_CONTROLS) if T[:, i].std() > 0.01]
        shut, total = (sum(c[k] for _, _, c, _ in items) for k in (0, 1))
        out[key] = {"jawOpen_r": round(pearson(P[:, INDEX["jawOpen"]], T[:, INDEX["jawOpen"]]), 4),
                    "driven_r": round(float(np.mean([pearson(P[:, i], T[:, i]) for i in driven])), 4),
                    "closures": round(shut / total, 4) if total else None,
                    "mae": round(float(np.abs(P - T).mean()), 4)}
        if model.cfg.n_cues:
            out[key]["cues"] = round(sum(h for _, _, _, h in items) / len(P), 4)
    model.train()
    return out


def val_score(ev: dict) -> float:
    """Checkpoint choice: mean over groups of the mean of jawOpen r, mean driven r, closures shut (driven r
    where a group has none) and, with a cue head, its mouth-shape accuracy."""
    def group(v: dict) -> float:
        parts = [v["jawOpen_r"], v["driven_r"], v["closures"] if v["closures"] is not None else v["driven_r"]]
        return float(np.mean(parts + ([v["cues"]] if "cues" in v else [])))
    return float(np.mean([group(v) for v in ev.values()]))


# ------------------------------------------------------------------------------------- the loop
def new_model(cfg: TrainConfig, train_utts: list[dict], rng: np.random.Generator) -> UNet1D:
    """A fresh U-Net whose feature mean/std come from un-augmented training utterances."""
    model = UNet1D(UNetConfig(n_in=N_FEATURES, n_out=N_CONTROLS, widths=tuple(cfg.widths), norm=cfg.norm))
    pick = rng.choice(len(train_utts), min(300, len(train_utts)), replace=False)
    with torch.no_grad():
        fs = [model.normalise(torch.from_numpy(mfcc(train_utts[i]["audio"].astype(np.float32) / 32768.0))[None])
              for i in pick]
    fs = torch.cat([f[0] for f in fs]).numpy()
    model.mean.copy_(torch.from_numpy(fs.mean(0)))
    model.std.copy_(torch.from_numpy(fs.std(0) + 1e-3))
    return model


def train(cfg: TrainConfig, resume: bool = False, progress: bool = True, train_utts: list[dict] | None = None,
          val_utts: list[dict] | None = None, init: UNet1D | None = None) -> Path:
    """Train; returns the path of the best checkpoint (``out/best.pt``).

    By default the utterances are ``cfg.data``'s train and val splits and the model starts fresh (or from
    the model file ``cfg.init``); fine-tuning passes its own utterances and ``init`` (a loaded model, whose
    normalisation is kept). ``cfg.cue_head``: a mouth-shape head is added (:func:`with_cue_head`) and trained
    on the reference phones' shapes.
    """
    from tqdm import tqdm

    torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    train_utts = train_utts if train_utts is not None else data_mod.load_split(cfg.data, "train")
    val_utts = val_utts if val_utts is not None else data_mod.load_split(cfg.data, "val")
    if init is None and cfg.init:
        init = load(cfg.init)[0]
    cues = cfg.cue_head or (init is not None and init.cfg.n_cues > 0)  # a head, once there, keeps learning
    if cues:  # before joining: each utterance's shapes need its own phones
        for u in train_utts + val_utts:
            u["shapes"] = shape_targets(u)
    train_utts = join_short(train_utts)
    rng = np.random.default_rng(cfg.seed)
    torch.manual_seed(cfg.seed)
    # interleave val groups so a subset covers all of them
    rs = np.random.default_rng(1)
    val_utts = [val_utts[i] for i in rs.permutation(len(val_utts))]
    p_draw = draw_weights(train_utts, cfg.real_share)
    scale = control_scale([train_utts[i] for i in rs.permutation(len(train_utts))])

    model = init if init is not None else new_model(cfg, train_utts, rng)
    if cues and not model.cfg.n_cues:
        model = with_cue_head(model, len(CUE_SHAPES))
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    step, best, history = 0, -1.0, []
    ck_path = out / "ckpt.pt"
    if resume:
        if not ck_path.exists():
            raise no_such(ck_path, hint="nothing to resume")
        ck = torch.load(ck_path, weights_only=True)  # tensors and plain data only
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["opt"])
        step, best, history = ck["step"], ck["best"], ck["history"]
        rng.bit_generator.state = ck["rng"]

    def lr_at(s: int) -> float:
        if s < cfg.warmup:
            return cfg.lr * (s + 1) / cfg.warmup
        return cfg.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * (s - cfg.warmup) / max(1, cfg.steps - cfg.warmup))))

    def checkpoint() -> None:
        with atomic_path(ck_path) as tmp:
            torch.save({"model": model.state_dict(), "opt": opt.state_dict(), "step": step, "best": best,
                        "history": history, "rng": rng.bit_generator.state, "config": asdict(cfg)}, tmp)

    model.train()
    t0 = time.time()
    bar = tqdm(total=cfg.steps, initial=step, desc="speech train", disable=not progress, unit="step")
    run_loss = None
    while step < cfg.steps:
        for g in opt.param_groups:
            g["lr"] = lr_at(step)
        x, y, sh = make_batch(train_utts, cfg, rng, aug=cfg.aug, p=p_draw)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16):
            pred = model(x).float()
        loss = loss_fn(pred[..., :N_CONTROLS], y, scale, cfg.loss)
        if sh is not None:
            loss = loss + cfg.cue_weight * torch.nn.functional.cross_entropy(
                pred[..., N_CONTROLS:].reshape(-1, len(CUE_SHAPES)), sh.reshape(-1))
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
            score = val_score(ev)
            history.append({"step": step, "loss": round(run_loss, 5), "val": ev, "score": round(score, 4),
                            "time_s": round(time.time() - t0, 1)})
            bar.write(json.dumps(history[-1]))
            if score > best:
                best = score
                save(model, out / "best.pt", extra={"step": step, "val": ev, "train_config": asdict(cfg),
                                                    "controls": CONTROLS})
        if step % cfg.ckpt_every == 0 or step == cfg.steps:
            checkpoint()
    bar.close()
    save(model, out / "last.pt", extra={"step": step, "train_config": asdict(cfg), "controls": CONTROLS})
    write_text_atomic(out / "history.json", json.dumps(history, indent=1))
    return out / "best.pt"
