"""The 1D convolutional U-Net: MFCC frames in, animation curves out, both at 100 frames/s.

    features [B, 39, T] -> inc -> down1 -> down2 -> down3 (bottleneck, T/8)
                            |       |       |
    curves  [B, C, T]  <- out <- up1  <-  up2  <-  up3       (skip connections concatenated)

The first step folds pairs of 10 ms frames into channels (``fold`` = 2: ``[B, 78, T/2]``) and the output
conv unfolds them back (``2 * C`` channels -> ``[B, C, T]``), so the U-Net runs at 50 Hz for half the cost
while the curves keep the 10 ms grid. Each block is two (conv k=5, BatchNorm, GELU). Max pooling halves time
at each level, so the bottleneck sees about +-1 s of audio; the skips keep the 10 ms detail. Output: sigmoid,
0..1 per control; with a cue head (``n_cues`` = 9), nine more channels after the curves, the logits of
Rhubarb's mouth shapes, learned from the reference phones' shapes, so the cues come from the audio and not
from thresholds on curves the network has smoothed.

Input normalisation, in the forward pass so every caller (animate, evaluate, train, finetune) gets the same:

- ``norm="cmvn"`` (channel and speaker normalisation, :func:`local_cmvn`): over a sliding window of
  ``norm_window`` frames (2 s), the cepstra c1..c12 lose their loudness-weighted local mean (a microphone's or
  a room's colouring is a constant added to the cepstrum; so is much of a speaker's timbre) and the log energy
  c0 is taken relative to the window's loudest frame (gain). The window is local, not the whole utterance, so a
  one-hour file streams in chunks and gives the same result as a whole pass (the chunk margin covers it).
- ``norm="both"``: the raw features and the cmvn'd static cepstra side by side (39 + 13 channels), so the
  network can read a channel-free spectrum for speech and still hear what a long stationary sound (a scream, a
  sustained vowel) is, which cmvn alone subtracts away.
- then the training set's feature mean/std (buffers in the model), for every setting (``"global"``: only this,
  the first shipped model's).
"""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass, replace

import torch
import torch.nn as nn
import torch.nn.functional as F

from perfcap.speech.controls import CUE_SHAPES


@dataclass
class UNetConfig:
    n_in: int = 39
    n_out: int = 23
    widths: tuple[int, ...] = (48, 64, 96, 128)
    kernel: int = 5
    dropout: float = 0.1
    fold: int = 2
    norm: str = "global"  # "global", "cmvn" or "both"
    norm_window: int = 201  # frames (100 Hz) of the cmvn window
    n_cues: int = 0  # mouth-shape logits after the curves (``controls.CUE_SHAPES`` order); 0: no cue head


# frames within this of the window's loudest frame count as speech for the local mean: 30 dB in the natural
# log of energy that c0 holds
SPEECH_RANGE = 3.0 * 2.302585


def local_cmvn(feats: torch.Tensor, window: int) -> torch.Tensor:
    """Channel/speaker normalisation of raw features ``[B, T, 39]`` over a sliding ``window`` (frames, odd).

    c0 (log energy) minus the window's maximum; c1..c12 minus their mean over the window's speech frames
    (within :data:`SPEECH_RANGE` of its loudest); deltas unchanged (differences are already offset-free).
    """
    x = feats.transpose(1, 2)  # [B, 39, T]
    h = window // 2
    c0 = x[:, :1]
    peak = F.max_pool1d(c0, window, stride=1, padding=h)
    w = (c0 > peak - SPEECH_RANGE).to(x.dtype)
    ceps = x[:, 1:13]
    # a window with no speech frame has num = 0: its cepstra stay as they are
    ceps = ceps - window_sum(ceps * w, window) / window_sum(w, window).clamp_min(1.0)
    return torch.cat([c0 - peak, ceps, x[:, 13:]], 1).transpose(1, 2)


def window_sum(x: torch.Tensor, window: int) -> torch.Tensor:
    """Sum of ``x [B, C, T]`` over a centred ``window`` (frames, odd), zeros beyond the ends: a difference
    of running sums (float64, so a long block keeps its precision), one pass whatever the window, where
    ``avg_pool1d`` reads every frame ``window`` times."""
    h, t = window // 2, x.shape[-1]
    run = F.pad(x.double().cumsum(-1), (1, 0))  # run[..., k] = sum of the first k frames
    i = torch.arange(t)
    return (run[..., (i + h + 1).clamp_max(t)] - run[..., (i - h).clamp_min(0)]).to(x.dtype)


class Block(nn.Module):
    def __init__(self, cin: int, cout: int, k: int, dropout: float = 0.0):
        super().__init__()
        self.c1 = nn.Conv1d(cin, cout, k, padding=k // 2, bias=False)
        self.n1 = nn.BatchNorm1d(cout)
        self.c2 = nn.Conv1d(cout, cout, k, padding=k // 2, bias=False)
        self.n2 = nn.BatchNorm1d(cout)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.gelu(self.n1(self.c1(x)))
        return F.gelu(self.n2(self.c2(self.drop(x))))


class UNet1D(nn.Module):
    def __init__(self, cfg: UNetConfig):
        super().__init__()
        self.cfg = cfg
        w, k = cfg.widths, cfg.kernel
        n_feat = cfg.n_in + 13 if cfg.norm == "both" else cfg.n_in
        self.register_buffer("mean", torch.zeros(n_feat))
        self.register_buffer("std", torch.ones(n_feat))
        self.inc = Block(n_feat * cfg.fold, w[0], k)
        self.downs = nn.ModuleList(Block(w[i], w[i + 1], k, cfg.dropout) for i in range(len(w) - 1))
        self.ups = nn.ModuleList(Block(w[i + 1] + w[i], w[i], k, cfg.dropout) for i in range(len(w) - 1))
        self.out = nn.Conv1d(w[0], (cfg.n_out + cfg.n_cues) * cfg.fold, 1)

    def normalise(self, feats: torch.Tensor) -> torch.Tensor:
        """Raw features ``[B, T, 39]`` -> the network's input features before the mean/std (see the module doc)."""
        if self.cfg.norm == "cmvn":
            return local_cmvn(feats, self.cfg.norm_window)
        if self.cfg.norm == "both":
            return torch.cat([feats, local_cmvn(feats, self.cfg.norm_window)[..., :13]], -1)
        return feats

    @property
    def stride(self) -> int:
        """Time must be a multiple of this (the input is padded to it in :meth:`forward`)."""
        return self.cfg.fold * 2 ** (len(self.cfg.widths) - 1)

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        """``feats`` ``[B, T, 39]`` (raw features) -> ``[B, T, n_out + n_cues]``: the curves in 0..1, then
        (with a cue head) the mouth shapes' logits."""
        T = feats.shape[1]
        B, f = feats.shape[0], self.cfg.fold
        feats = self.normalise(feats)
        x = ((feats - self.mean) / self.std).transpose(1, 2)
        pad = (-T) % self.stride
        if pad:
            x = F.pad(x, (0, pad), mode="replicate")
        Tp = x.shape[2]
        # fold: [B, C, Tp] -> [B, C*f, Tp/f]
        x = x.reshape(B, -1, Tp // f, f).permute(0, 1, 3, 2).reshape(B, -1, Tp // f)
        x = self.inc(x)
        skips = [x]
        for d in self.downs:
            x = d(F.max_pool1d(x, 2))
            skips.append(x)
        skips.pop()
        for u in reversed(self.ups):
            x = F.interpolate(x, scale_factor=2, mode="nearest")
            x = u(torch.cat([x, skips.pop()], 1))
        y = self.out(x)  # [B, n_out*f, Tp/f] -> unfold [B, n_out, Tp]
        y = y.reshape(B, -1, f, Tp // f).permute(0, 1, 3, 2).reshape(B, -1, Tp)
        n = self.cfg.n_out
        if self.cfg.n_cues:
            y = torch.cat([torch.sigmoid(y[:, :n]), y[:, n:]], 1)
        else:
            y = torch.sigmoid(y)
        return y[:, :, :T].transpose(1, 2)


def with_cue_head(model: UNet1D, n_cues: int) -> UNet1D:
    """A copy of ``model`` with a mouth-shape head of ``n_cues`` logits beside its curves (0: none): every
    weight kept (the output convolution's curve channels too, so the curves stay as they were), a new head's
    channels fresh."""
    if model.cfg.n_cues == n_cues:
        return copy.deepcopy(model)
    new = UNet1D(replace(model.cfg, n_cues=n_cues))
    sd = {k: v for k, v in model.state_dict().items() if not k.startswith("out.")}
    new.load_state_dict(sd, strict=False)
    k = model.cfg.n_out * model.cfg.fold  # channel c * fold + phase: the curves' channels come first
    with torch.no_grad():
        new.out.weight[:k] = model.out.weight[:k]
        new.out.bias[:k] = model.out.bias[:k]
    return new


def save(model: UNet1D, path, extra: dict | None = None, half: bool = True) -> None:
    """Save weights (fp16 when ``half``; normalisation buffers kept fp32) with the config and metadata."""
    sd = {k: (v.half() if half and v.is_floating_point() and k not in ("mean", "std") else v)
          for k, v in model.state_dict().items()}
    cfg = asdict(model.cfg)
    from perfcap.anim.io import atomic_path

    with atomic_path(path) as tmp:
        torch.save({"config": cfg, "state_dict": sd, "extra": extra or {}}, tmp)


def load(path, map_location: str = "cpu") -> tuple[UNet1D, dict]:
    """Load a model saved by :func:`save` (weights cast back to fp32), eval mode.

    ``weights_only``: the file holds tensors and plain data only, so nothing in it can run code on load;
    a damaged or foreign file is one :class:`~perfcap.errors.PerfcapError` (:mod:`perfcap.modelfile`)."""
    from pathlib import Path

    from perfcap.errors import PerfcapError
    from perfcap.modelfile import build_model, config_from, load_checkpoint

    p, what = Path(path), "a perfcap speech model"
    ck = load_checkpoint(p, what)
    cfg = config_from(UNetConfig, ck.get("config"), p, what)
    if cfg.norm not in ("global", "cmvn", "both") or not 0 <= cfg.dropout < 1 or min(cfg.widths) < 1 \
            or cfg.kernel < 1 or cfg.fold < 1 or cfg.norm_window < 1 or cfg.n_cues not in (0, len(CUE_SHAPES)):
        raise PerfcapError(f"{p}: not {what} (config out of range: {cfg})")
    extra = ck.get("extra", {})
    if not isinstance(extra, dict):
        raise PerfcapError(f"{p}: not {what} (extra is not a table)")
    return build_model(lambda: UNet1D(cfg), ck.get("state_dict"), p, what), extra
