"""A small residual CNN: grayscale face crop ``[B, 1, S, S]`` (values about -1..1) -> landmarks and a
face score.

Outputs ``(points [B, K, 2], logit [B])``: ``points`` in crop units (``-1..1`` across the crop, x right,
y down; crop pixel = ``(p + 1) / 2 * (S - 1)``), ``logit`` > 0 where the crop holds a face (used to
detect a lost track). Regression from a flattened low-resolution feature map keeps the spatial layout.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass
class ModelConfig:
    n_points: int = 68
    size: int = 96  # crop side in pixels
    widths: tuple[int, ...] = (24, 48, 96, 144)  # one stage each, stride 2
    stem: int = 16
    blocks: int = 2  # residual blocks per stage
    hidden: int = 256

    def to_dict(self) -> dict:
        return asdict(self)


class Block(nn.Module):
    """Basic residual block: two 3x3 convs, BN, ReLU; a strided 1x1 shortcut when the shape changes."""

    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.c1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.b1 = nn.BatchNorm2d(cout)
        self.c2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.b2 = nn.BatchNorm2d(cout)
        self.short = None
        if stride != 1 or cin != cout:
            self.short = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.b1(self.c1(x)))
        y = self.b2(self.c2(y))
        return F.relu(y + (x if self.short is None else self.short(x)))


def backbone(stem: int, widths: tuple[int, ...], blocks: int) -> tuple[nn.Module, nn.Module, int]:
    """A strided 3x3 stem, then one stride-2 stage of ``blocks`` residual blocks per width: ``(stem, body,
    output channels)``; the input side shrinks by ``2 ** (len(widths) + 1)``."""
    layers, cin = [], stem
    for w in widths:
        layers.append(Block(cin, w, 2))
        layers += [Block(w, w, 1) for _ in range(blocks - 1)]
        cin = w
    return (nn.Sequential(nn.Conv2d(1, stem, 3, 2, 1, bias=False), nn.BatchNorm2d(stem), nn.ReLU()),
            nn.Sequential(*layers), cin)


class LandmarkNet(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.stem, self.body, cin = backbone(cfg.stem, cfg.widths, cfg.blocks)
        side = cfg.size // 2 ** (len(cfg.widths) + 1)
        self.head = nn.Sequential(
            nn.Flatten(), nn.Linear(cin * side * side, cfg.hidden), nn.ReLU(), nn.Linear(cfg.hidden, 2 * cfg.n_points + 1)
        )
        nn.init.zeros_(self.head[-1].weight)
        nn.init.zeros_(self.head[-1].bias)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        y = self.head(self.body(self.stem(x)))
        k = self.cfg.n_points
        return y[:, : 2 * k].reshape(-1, k, 2), y[:, 2 * k]


def n_params(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


@dataclass
class RigConfig:
    """The image-to-rig network: a face crop to the rig's controls, its head rotation, landmarks, face score."""

    n_controls: int = 53
    n_points: int = 68
    size: int = 96  # crop side in pixels
    widths: tuple[int, ...] = (24, 48, 96, 160)
    stem: int = 16
    blocks: int = 2
    hidden: int = 256

    def to_dict(self) -> dict:
        return asdict(self)


class RigNet(nn.Module):
    """Grayscale crop ``[B, 1, S, S]`` -> ``(points [B, K, 2] crop units -1..1, logit [B] face score,
    control logits [B, C] (sigmoid: weights 0..1), rotation 6D [B, 6])``. The rotation is the head's in the
    crop's own view (:func:`perfcap.face.pose.crop_view`): what the crop shows, whatever its roll and place
    in the frame."""

    def __init__(self, cfg: RigConfig):
        super().__init__()
        self.cfg = cfg
        self.stem, self.body, cin = backbone(cfg.stem, cfg.widths, cfg.blocks)
        side = -(-cfg.size // 2 ** (len(cfg.widths) + 1))
        self.n_out = 2 * cfg.n_points + 1 + cfg.n_controls + 6
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(cin * side * side, cfg.hidden), nn.ReLU(),
                                  nn.Linear(cfg.hidden, self.n_out))
        nn.init.zeros_(self.head[-1].weight)
        with torch.no_grad():  # start at: no face score, weights 0.05, the identity rotation
            b = torch.zeros(self.n_out)
            b[2 * cfg.n_points + 1: 2 * cfg.n_points + 1 + cfg.n_controls] = -3.0
            b[-6:] = torch.tensor([1.0, 0, 0, 0, 1.0, 0])
            self.head[-1].bias.copy_(b)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        y = self.head(self.body(self.stem(x)))
        k, c = self.cfg.n_points, self.cfg.n_controls
        return (y[:, : 2 * k].reshape(-1, k, 2), y[:, 2 * k], y[:, 2 * k + 1: 2 * k + 1 + c], y[:, -6:])


@dataclass
class PartConfig:
    """A part network (:mod:`perfcap.face.parts`): one crop of a part of the face to its controls (the
    defaults: one eye's, the subject's left eye or the right one mirrored)."""

    n_controls: int = 7  # perfcap.face.parts.EYE_CONTROLS
    size: int = 48  # crop side in pixels
    widths: tuple[int, ...] = (32, 64, 128)
    stem: int = 16
    blocks: int = 2
    hidden: int = 128

    def to_dict(self) -> dict:
        return asdict(self)


class PartNet(nn.Module):
    """Grayscale crop of a part ``[B, 1, S, S]`` -> control logits ``[B, C]`` (sigmoid: weights 0..1). The
    face network sees an eye about 11 px wide in its 96 px crop; the eye network sees it at about twice that."""

    def __init__(self, cfg: PartConfig):
        super().__init__()
        self.cfg = cfg
        self.stem, self.body, cin = backbone(cfg.stem, cfg.widths, cfg.blocks)
        side = -(-cfg.size // 2 ** (len(cfg.widths) + 1))
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(cin * side * side, cfg.hidden), nn.ReLU(),
                                  nn.Linear(cfg.hidden, cfg.n_controls))
        nn.init.zeros_(self.head[-1].weight)
        nn.init.constant_(self.head[-1].bias, -2.0)  # start at weights 0.12, about their mean

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.body(self.stem(x)))
