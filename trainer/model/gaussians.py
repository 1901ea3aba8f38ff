"""Gaussian head: a pointwise MLP from encoder features to one 3D Gaussian per point (paper section 3.4)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn


@dataclass
class Gaussians:
    """N Gaussians: means [N,3], quats [N,4] (w,x,y,z, unit), scales [N,3] metres, opacities [N], rgb [N,3]
    in [0,1], features [N,F] (for the feature loss)."""

    means: torch.Tensor
    quats: torch.Tensor
    scales: torch.Tensor
    opacities: torch.Tensor
    rgb: torch.Tensor
    features: torch.Tensor


class GaussianHead(nn.Module):
    """centre = point + offset bounded by `max_offset`, scales in [min_scale, max_scale] via a sigmoid
    (initially small), normalised quaternion, sigmoid opacity with bias -2, sigmoid RGB, feature vector."""

    def __init__(
        self,
        in_channels: int,
        feature_dim: int,
        hidden: int = 128,
        max_offset: float = 0.05,
        min_scale: float = 0.005,
        max_scale: float = 0.15,
    ):
        super().__init__()
        self.max_offset, self.min_scale, self.max_scale = max_offset, min_scale, max_scale
        self.mlp = nn.Sequential(
            nn.Linear(in_channels, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU()
        )
        self.out = nn.Linear(hidden, 3 + 3 + 4 + 1 + 3 + feature_dim)
        with torch.no_grad():
            self.out.weight.mul_(0.1)
            self.out.bias.zero_()
            self.out.bias[3:6] = -2.0  # scales start near min_scale + 12% of the range
            self.out.bias[6] = 1.0  # identity rotation
            self.out.bias[10] = -2.0  # opacity ~0.12

    def forward(self, points: torch.Tensor, features: torch.Tensor) -> Gaussians:
        """points [N,3], features [N,C] -> Gaussians."""
        o = self.out(self.mlp(features))
        offset = torch.tanh(o[:, :3]) * self.max_offset
        scales = self.min_scale + (self.max_scale - self.min_scale) * torch.sigmoid(o[:, 3:6])
        quats = nn.functional.normalize(o[:, 6:10], dim=-1)
        return Gaussians(
            points + offset, quats, scales, torch.sigmoid(o[:, 10]), torch.sigmoid(o[:, 11:14]), o[:, 14:]
        )
