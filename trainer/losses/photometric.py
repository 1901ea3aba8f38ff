"""Photometric reconstruction terms: L1 and SSIM (Wang et al. 2004: 11x11 Gaussian window, sigma 1.5,
C1 = (0.01 L)^2, C2 = (0.03 L)^2 with L = 1)."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def _gaussian_window(size: int, sigma: float, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    x = torch.arange(size, dtype=dtype, device=device) - (size - 1) / 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    g = g / g.sum()
    return g[:, None] * g[None, :]


def ssim(
    a: torch.Tensor, b: torch.Tensor, window: int = 11, sigma: float = 1.5, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """Mean SSIM of images a, b [V,H,W,C] in [0,1] ('valid' windows only, no padding); with mask [V,H,W]
    bool, the mean over the windows that lie wholly inside the mask."""
    x, y = a.permute(0, 3, 1, 2), b.permute(0, 3, 1, 2)
    c = x.shape[1]
    w = _gaussian_window(window, sigma, x.dtype, x.device).expand(c, 1, window, window)

    def blur(t: torch.Tensor) -> torch.Tensor:
        return F.conv2d(t, w, groups=c)

    mx, my = blur(x), blur(y)
    sxx = blur(x * x) - mx * mx
    syy = blur(y * y) - my * my
    sxy = blur(x * y) - mx * my
    c1, c2 = 0.01**2, 0.03**2
    s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
    if mask is None:
        return s.mean()
    outside = F.max_pool2d((~mask)[:, None].to(s.dtype), window, stride=1)  # any masked-out pixel
    keep = (outside == 0).expand_as(s)
    return s[keep].mean() if keep.any() else s.sum() * 0.0 + 1.0


def rgb_loss(
    rendered: torch.Tensor,
    target: torch.Tensor,
    l1_weight: float = 1.0,
    ssim_weight: float = 1.0,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """l1_weight * |rendered - target| + ssim_weight * (1 - SSIM); images [V,H,W,3] in [0,1]; with mask
    [V,H,W] bool, both over the masked pixels only (pixels nothing can explain are not penalised)."""
    diff = (rendered - target).abs()
    l1 = diff.mean() if mask is None else diff[mask].mean() if mask.any() else diff.sum() * 0.0
    return l1_weight * l1 + ssim_weight * (1 - ssim(rendered, target, mask=mask))
