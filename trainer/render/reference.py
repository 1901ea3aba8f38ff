"""Dense float64 reference rasterizer: every Gaussian tested at every pixel, composited in depth order one
Gaussian at a time. Memory O(pixels x Gaussians): for tests and benchmarks only."""

from __future__ import annotations

import torch

from liftgs.trainer.render.projection import Projected
from liftgs.trainer.render.torch_backend import ALPHA_MAX, ALPHA_MIN, T_MIN


def rasterize_dense(
    proj: Projected,
    opacities: torch.Tensor,
    values: torch.Tensor,
    width: int,
    height: int,
    background: torch.Tensor | None,
    alpha_max: float = ALPHA_MAX,
    bounded: bool = True,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Same contract as torch_backend.rasterize. With bounded=False and alpha_max=0.999 it follows gsplat's
    rule instead: every pixel where alpha >= 1/255 counts, however many sigmas from the centre."""
    V = proj.depth.shape[0]
    ys, xs = torch.meshgrid(
        torch.arange(height, dtype=values.dtype, device=values.device),
        torch.arange(width, dtype=values.dtype, device=values.device),
        indexing="ij",
    )
    px, py = xs.reshape(-1, 1), ys.reshape(-1, 1)  # [HW,1]
    images, alphas, depths = [], [], []
    for v in range(V):
        m, q, r = proj.mean2d[v], proj.conic[v], proj.radius[v]
        dx, dy = px - m[None, :, 0], py - m[None, :, 1]  # [HW,N]
        inside = ((dx.abs() <= r[None]) & (dy.abs() <= r[None]) | (not bounded)) & proj.valid[v][None]
        sigma = 0.5 * (q[None, :, 0] * dx * dx + q[None, :, 2] * dy * dy) + q[None, :, 1] * dx * dy
        alpha = torch.clamp(opacities[None] * torch.exp(-sigma), max=alpha_max)
        alpha = torch.where(inside & (sigma >= 0) & (alpha >= ALPHA_MIN), alpha, torch.zeros_like(alpha))
        T = torch.ones(px.shape[0], dtype=values.dtype, device=values.device)
        done = torch.zeros(px.shape[0], dtype=torch.bool, device=values.device)
        color = torch.zeros(px.shape[0], values.shape[1], dtype=values.dtype, device=values.device)
        acc = torch.zeros(px.shape[0], dtype=values.dtype, device=values.device)
        dsum = torch.zeros(px.shape[0], dtype=values.dtype, device=values.device)
        for g in torch.sort(proj.depth[v].detach(), stable=True).indices.tolist():
            a = alpha[:, g]
            test_T = T * (1 - a)
            done = done | ((a > 0) & (test_T < T_MIN))
            w = torch.where(done | (a <= 0), torch.zeros_like(a), a * T)
            color = color + w[:, None] * values[g][None]
            acc = acc + w
            dsum = dsum + w * proj.depth[v, g]
            T = torch.where(done | (a <= 0), T, test_T)
        if background is not None:
            color = color + (1 - acc)[:, None] * background[None]
        images.append(color.reshape(height, width, -1))
        alphas.append(acc.reshape(height, width, 1))
        depths.append((dsum / acc.clamp(min=1e-10)).reshape(height, width, 1))
    return torch.stack(images), torch.stack(alphas), torch.stack(depths)
