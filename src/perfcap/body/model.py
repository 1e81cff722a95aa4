"""The solver network: a residual MLP from corrupted local markers to local joint transforms.

Input (normalized): corrupted marker positions in the local frame ``[M*3]`` (zero where occluded),
the visibility mask ``[M]``, and the pre-weighted marker offsets ``w_mk o_mk`` ``[M*K*3]``.
Output (normalized): per solved joint a 3x3 rotation (row-major, orthogonalized after) and a position
``[J*12]`` in the local frame. Holden 2018: dense ReLU layers of width 2048 with skip connections.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn


@dataclass
class ModelConfig:
    num_markers: int = 41
    num_influences: int = 1
    num_joints: int = 21  # solved joints (the skeleton's joints but the static top root)
    width: int = 2048
    blocks: int = 2  # residual blocks of two dense layers each

    @property
    def in_dim(self) -> int:
        return self.num_markers * 4 + self.num_markers * self.num_influences * 3

    @property
    def out_dim(self) -> int:
        return self.num_joints * 12


class ResBlock(nn.Module):
    def __init__(self, width: int):
        super().__init__()
        self.fc1 = nn.Linear(width, width)
        self.fc2 = nn.Linear(width, width)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return h + self.fc2(torch.relu(self.fc1(torch.relu(h))))


class Solver(nn.Module):
    """``forward(x [B, in_dim]) -> y [B, out_dim]``, both packed and normalized (what training and DDP use);
    ``solve(markers [B,M,3], visible [B,M], config [B,M,K,3]) -> (rot [B,J,3,3], pos [B,J,3] cm)``."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.inp = nn.Linear(cfg.in_dim, cfg.width)
        self.blocks = nn.ModuleList(ResBlock(cfg.width) for _ in range(cfg.blocks))
        self.out = nn.Linear(cfg.width, cfg.out_dim)
        # Normalization statistics, set from the training stream before training.
        self.register_buffer("x_mean", torch.zeros(cfg.in_dim))
        self.register_buffer("x_std", torch.ones(cfg.in_dim))
        self.register_buffer("y_mean", torch.zeros(cfg.out_dim))
        self.register_buffer("y_std", torch.ones(cfg.out_dim))

    @staticmethod
    def pack_input(markers: torch.Tensor, visible: torch.Tensor, config: torch.Tensor) -> torch.Tensor:
        b = markers.shape[0]
        return torch.cat([markers.reshape(b, -1), visible.reshape(b, -1), config.reshape(b, -1)], dim=1)

    @staticmethod
    def pack_output(rot: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        b = rot.shape[0]
        return torch.cat([rot.reshape(b, -1, 9), pos.reshape(b, -1, 3)], dim=2).reshape(b, -1)

    def unpack_output(self, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        y = y.reshape(y.shape[0], self.cfg.num_joints, 12)
        return y[..., :9].reshape(y.shape[0], -1, 3, 3), y[..., 9:]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.inp((x - self.x_mean) / self.x_std)
        for blk in self.blocks:
            h = blk(h)
        return self.out(torch.relu(h))

    def denormalize(self, y_n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.unpack_output(y_n.float() * self.y_std + self.y_mean)

    def solve(self, markers, visible, config):
        return self.denormalize(self(self.pack_input(markers, visible, config)))

    def set_normalization(self, x: torch.Tensor, y: torch.Tensor, eps: float = 1e-2) -> None:
        """Statistics from packed inputs ``[N, in_dim]`` and outputs ``[N, out_dim]`` of the stream."""
        self.x_mean.copy_(x.mean(0))
        self.x_std.copy_(x.std(0).clamp_min(eps))
        self.y_mean.copy_(y.mean(0))
        self.y_std.copy_(y.std(0).clamp_min(eps))

    def config_dict(self) -> dict:
        return asdict(self.cfg)
