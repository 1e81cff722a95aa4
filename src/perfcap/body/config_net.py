"""The configuration network: an actor's marker offsets from many frames of a take at once.

A solve must find the marker configuration (each marker's offset from its joints) on the take itself.
Measured from the poses of a first network pass, it leans on the layout's mean configuration that pass
was given (models/body/solver.card.md: 0.9 cm rms per axis from the truth in the directions a take pins
down, which costs the joints 12 against 4 mm). This network reads the take instead: each of ``N`` frames
(:func:`frame_features`: the corrupted markers in the local frame fitted with the mean configuration,
the offsets they show from the first pass's joints, and their visibility) goes through the same MLP,
the features are pooled over the frames (mean and max), and a head maps them to what to add to the
frames' average offset change (:meth:`ConfigNet.base`): the change from the layout mean ``[M, K, 3]``
cm in the joints' frames.

Trained on the solver's training stream (:meth:`perfcap.body.data.Stream.sample_sets`: sets of frames
of one take worn by one sampled actor) with a mean squared error, so its output is the expected
configuration given what the frames show, the prior over actors included.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn


@dataclass
class ConfigNetConfig:
    num_markers: int = 41
    num_influences: int = 1
    width: int = 512
    frame_layers: int = 3  # dense ReLU layers applied to each frame
    head_layers: int = 2  # dense ReLU layers after pooling

    @property
    def in_dim(self) -> int:
        return self.num_markers * 7

    @property
    def out_dim(self) -> int:
        return self.num_markers * self.num_influences * 3


def frame_features(markers: torch.Tensor, visible: torch.Tensor, joint_rot: torch.Tensor, joint_pos: torch.Tensor,
                   joints: torch.Tensor, weights: torch.Tensor, mean_offsets: torch.Tensor,
                   clamp_cm: float = 10.0) -> torch.Tensor:
    """What one frame shows of the configuration ``[..., M*7]``: local markers ``[..., M, 3]`` cm; each
    marker's offset from the first pass's joints ``R_j1^T (x - sum_k w_k p_k)`` in its first joint's
    frame, less the layout's mean ``mean_offsets [M, 3]`` and clamped to ``clamp_cm`` (a marker the
    outlier test missed must not outweigh the others), zero where unseen; and ``visible [..., M]``.
    ``joint_rot [..., J, 3, 3]``, ``joint_pos [..., J, 3]``: the first network pass (given the mean
    configuration) over all skeleton joints, in the same frame; ``joints [M, K]``, ``weights [M, K]``:
    the layout's."""
    rest = markers - (weights[..., None] * joint_pos[..., joints, :]).sum(-2)
    shown = (rest[..., None, :] @ joint_rot[..., joints[:, 0], :, :])[..., 0, :]
    shown = (shown - mean_offsets).clamp(-clamp_cm, clamp_cm) * visible[..., None]
    lead = markers.shape[:-2]
    return torch.cat([markers.reshape(lead + (-1,)), shown.reshape(lead + (-1,)), visible.reshape(lead + (-1,))], -1)


def _mlp(dims: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(dims[:-1], dims[1:]):
        layers += [nn.Linear(a, b), nn.ReLU()]
    return nn.Sequential(*layers)


class ConfigNet(nn.Module):
    """``forward(x [S, N, in_dim]) -> [S, out_dim]`` normalized; ``estimate(markers [S, N, M, 3], visible
    [S, N, M]) -> delta [S, M, K, 3]`` cm, the change from the layout's mean offsets."""

    def __init__(self, cfg: ConfigNetConfig):
        super().__init__()
        self.cfg = cfg
        w = cfg.width
        self.frame = _mlp([cfg.in_dim] + [w] * cfg.frame_layers)
        self.head = nn.Sequential(_mlp([2 * w] + [w] * cfg.head_layers), nn.Linear(w, cfg.out_dim))
        self.register_buffer("x_mean", torch.zeros(cfg.in_dim))
        self.register_buffer("x_std", torch.ones(cfg.in_dim))
        self.register_buffer("y_std", torch.ones(cfg.out_dim))

    def base(self, x: torch.Tensor) -> torch.Tensor:
        """The classic estimate ``[S, out_dim]`` cm: each marker's shown offset change averaged over the
        frames that see it (first influence; the others 0). The network learns what to add to it."""
        m, k = self.cfg.num_markers, self.cfg.num_influences
        shown = x[..., 3 * m:6 * m].float().reshape(*x.shape[:2], m, 3).sum(1)
        seen = x[..., 6 * m:].float().sum(1).clamp_min(1.0)[..., None]
        out = torch.zeros(x.shape[0], m, k, 3)
        out[:, :, 0] = shown / seen
        return out.reshape(x.shape[0], -1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Normalized correction to :meth:`base` ``[S, out_dim]``."""
        h = self.frame((x - self.x_mean) / self.x_std)  # [S, N, W]
        return self.head(torch.cat([h.mean(1), h.amax(1)], dim=-1))

    def estimate(self, features: torch.Tensor) -> torch.Tensor:
        """``features [S, N, in_dim]`` (:func:`frame_features`) -> the change ``[S, M, K, 3]`` cm."""
        y = self.base(features) + self(features).float() * self.y_std
        return y.reshape(y.shape[0], self.cfg.num_markers, self.cfg.num_influences, 3)

    def set_normalization(self, x: torch.Tensor, y: torch.Tensor, eps: float = 1e-2) -> None:
        """Statistics from packed sets ``[S, N, in_dim]`` and their true changes ``[S, out_dim]``."""
        self.y_std.copy_((y - self.base(x)).std(0).clamp_min(eps))
        x = x.reshape(-1, x.shape[-1])
        self.x_mean.copy_(x.mean(0))
        self.x_std.copy_(x.std(0).clamp_min(eps))

    def config_dict(self) -> dict:
        return asdict(self.cfg)
