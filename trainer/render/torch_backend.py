"""Pure-torch Gaussian rasterizer: vectorised (pixel, Gaussian) pairs from each Gaussian's 3-sigma
footprint, sorted by pixel then depth, composited front to back segment-wise. Memory scales with the sum of
the footprints, not with pixels x Gaussians; wide values (masks + features) are accumulated in chunks by a
custom autograd function that never stores the gathered [pairs, C] values."""

from __future__ import annotations

import torch

from liftgs.trainer.render.projection import Projected

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4
CHUNK_ELEMENTS = 1 << 24  # pairs x channels per accumulation step


class WeightedScatter(torch.autograd.Function):
    """out[p] = sum over pairs i with pixel[i] = p of weight[i] * values[gauss[i]].

    weight [P], gauss [P] int64, pixel [P] int64, values [N,C] -> [n_pixels, C]."""

    @staticmethod
    def forward(ctx, weight, gauss, pixel, values, n_pixels):  # type: ignore[override]
        out = values.new_zeros(n_pixels, values.shape[1])
        step = max(1, CHUNK_ELEMENTS // max(1, values.shape[1]))
        for lo in range(0, len(weight), step):
            sl = slice(lo, lo + step)
            out.index_add_(0, pixel[sl], weight[sl, None] * values.index_select(0, gauss[sl]))
        ctx.save_for_backward(weight, gauss, pixel, values)
        return out

    @staticmethod
    def backward(ctx, grad_out):  # type: ignore[override]
        weight, gauss, pixel, values = ctx.saved_tensors
        grad_w = torch.zeros_like(weight) if ctx.needs_input_grad[0] else None
        grad_v = torch.zeros_like(values) if ctx.needs_input_grad[3] else None
        step = max(1, CHUNK_ELEMENTS // max(1, values.shape[1]))
        for lo in range(0, len(weight), step):
            sl = slice(lo, lo + step)
            g_pix = grad_out.index_select(0, pixel[sl])
            if grad_w is not None:
                grad_w[sl] = (g_pix * values.index_select(0, gauss[sl])).sum(-1)
            if grad_v is not None:
                grad_v.index_add_(0, gauss[sl], weight[sl, None] * g_pix)
        return grad_w, None, None, grad_v, None


def footprint_pairs(proj: Projected, width: int, height: int) -> tuple[torch.Tensor, ...]:
    """All (view, Gaussian, pixel) triples with the pixel inside the Gaussian's 3-sigma square.

    Returns (view [P], gauss [P], px [P], py [P]) int64."""
    vi, gi = torch.nonzero(proj.valid, as_tuple=True)
    r = proj.radius[vi, gi]
    m = proj.mean2d[vi, gi].detach()
    x0 = torch.clamp(torch.ceil(m[:, 0] - r), min=0).long()
    x1 = torch.clamp(torch.floor(m[:, 0] + r), max=width - 1).long()
    y0 = torch.clamp(torch.ceil(m[:, 1] - r), min=0).long()
    y1 = torch.clamp(torch.floor(m[:, 1] + r), max=height - 1).long()
    wx, wy = (x1 - x0 + 1).clamp(min=0), (y1 - y0 + 1).clamp(min=0)
    count = wx * wy
    owner = torch.repeat_interleave(torch.arange(len(vi), device=vi.device), count)
    start = torch.cumsum(count, 0) - count
    local = torch.arange(int(count.sum()), device=vi.device) - start[owner]
    px = x0[owner] + local % wx[owner]
    py = y0[owner] + local // wx[owner]
    return vi[owner], gi[owner], px, py


def rasterize(
    proj: Projected,
    opacities: torch.Tensor,
    values: torch.Tensor,
    width: int,
    height: int,
    background: torch.Tensor | None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """-> (values [V,H,W,C], alpha [V,H,W,1], expected depth [V,H,W,1])."""
    V, N = proj.depth.shape
    C = values.shape[1]
    n_pix = V * height * width
    view, gauss, px, py = footprint_pairs(proj, width, height)
    mean = proj.mean2d[view, gauss]
    conic = proj.conic[view, gauss]
    dx, dy = px.to(mean.dtype) - mean[:, 0], py.to(mean.dtype) - mean[:, 1]
    sigma = 0.5 * (conic[:, 0] * dx * dx + conic[:, 2] * dy * dy) + conic[:, 1] * dx * dy
    alpha = torch.clamp(opacities[gauss] * torch.exp(-sigma), max=ALPHA_MAX)
    keep = (sigma >= 0) & (alpha >= ALPHA_MIN)
    view, gauss, px, py, alpha = view[keep], gauss[keep], px[keep], py[keep], alpha[keep]
    pixel = (view * height + py) * width + px
    # depth order within each view (ties by index), then group pairs by pixel
    device = values.device
    rank = torch.empty((V, N), dtype=torch.long, device=device)
    rank.scatter_(
        1,
        torch.sort(proj.depth.detach(), dim=1, stable=True).indices,
        torch.arange(N, device=device).expand(V, N).contiguous(),
    )
    order = torch.argsort(pixel * N + rank[view, gauss])
    view, gauss, pixel, alpha = view[order], gauss[order], pixel[order], alpha[order]
    # transmittance before each pair: exclusive cumulative product of (1 - alpha) within its pixel
    log_keep = torch.log1p(-alpha)
    csum = torch.cumsum(log_keep, 0)
    first = torch.ones_like(pixel, dtype=torch.bool)
    first[1:] = pixel[1:] != pixel[:-1]
    seg_start = torch.cummax(
        torch.where(first, torch.arange(len(pixel), device=device), torch.zeros_like(pixel)), 0
    ).values
    before = csum - log_keep - (csum[seg_start] - log_keep[seg_start])
    T = torch.exp(before)
    included = (T * (1 - alpha)) >= T_MIN  # 3DGS stops before the pair that would drop T below 1e-4
    weight = torch.where(included, alpha * T, torch.zeros_like(alpha))
    image = WeightedScatter.apply(weight, gauss, pixel, values, n_pix)
    depth_v = proj.depth[view, gauss]
    acc = torch.zeros(n_pix, dtype=values.dtype, device=device).index_add(0, pixel, weight)
    depth_sum = torch.zeros(n_pix, dtype=values.dtype, device=device).index_add(0, pixel, weight * depth_v)
    if background is not None:
        image = image + (1 - acc)[:, None] * background.reshape(1, C)
    depth = depth_sum / acc.clamp(min=1e-10)
    shape = (V, height, width)
    return image.reshape(*shape, C), acc.reshape(*shape, 1), depth.reshape(*shape, 1)
