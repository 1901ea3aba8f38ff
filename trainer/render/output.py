"""What every render backend returns."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class RenderOutput:
    """values [V,H,W,C], alpha [V,H,W,1] (accumulated opacity), depth [V,H,W,1] (expected depth: the
    alpha-weighted mean z of the composited Gaussians, 0 where nothing was hit)."""

    values: torch.Tensor
    alpha: torch.Tensor
    depth: torch.Tensor
