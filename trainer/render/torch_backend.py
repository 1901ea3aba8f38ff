"""Pure-torch Gaussian rasterizer: vectorised (pixel, Gaussian) pairs from each Gaussian's 3-sigma
footprint, sorted by pixel then depth, composited front to back segment-wise. Memory scales with the sum of
the footprints, not with pixels x Gaussians; wide values (masks + features) are accumulated by a custom
autograd function that never stores the gathered [pairs, C] values (a sparse pixel x Gaussian matrix
product on the CPU, chunks elsewhere)."""

from __future__ import annotations

import itertools
import warnings
from collections.abc import Iterator

import torch

from liftgs.trainer.render.projection import Projected

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4
CHUNK_ELEMENTS = 1 << 24  # pairs x channels per accumulation step
PAIR_BLOCK = 1 << 18  # footprint pairs per block of the alpha cut


class WeightedScatter(torch.autograd.Function):
    """out[p] = sum over pairs i with pixel[i] = p of weight[i] * values[gauss[i]].

    weight [P], gauss [P] int64, pixel [P] int64, values [N,C] -> [n_pixels, C].

    On the CPU in float32 / float64 with the pairs sorted by pixel (as rasterize orders them) this is a
    sparse [n_pixels, N] CSR matrix times values (MKL's SpMM; rows are whole pixels, so any thread count
    gives the same sums); the backward is its transpose times the gradient (pairs re-sorted by Gaussian)
    and, for the weights, the gradient . values sampled at the pairs (`torch.sparse.sampled_addmm`).
    Elsewhere the gathered values are accumulated in chunks of CHUNK_ELEMENTS; neither way stores the
    gathered [pairs, C] values."""

    @staticmethod
    def forward(ctx, weight, gauss, pixel, values, n_pixels):  # type: ignore[override]
        ctx.save_for_backward(weight, gauss, pixel, values)
        ctx.n_pixels = n_pixels
        ctx.matrix = None  # the CSR matrix, when that path runs: the backward's sampling pattern too
        if _sparse_path(values, pixel):
            ctx.matrix = _csr(pixel, gauss, weight, (n_pixels, len(values)))
            return ctx.matrix @ values
        out = values.new_zeros(n_pixels, values.shape[1])
        step = max(1, CHUNK_ELEMENTS // max(1, values.shape[1]))
        for lo in range(0, len(weight), step):
            sl = slice(lo, lo + step)
            out.index_add_(0, pixel[sl], weight[sl, None] * values.index_select(0, gauss[sl]))
        return out

    @staticmethod
    def backward(ctx, grad_out):  # type: ignore[override]
        weight, gauss, pixel, values = ctx.saved_tensors
        if ctx.matrix is not None:
            grad_out = grad_out.contiguous()
            grad_w = grad_v = None
            if ctx.needs_input_grad[0]:  # beta 0: the matrix gives the pattern only, its values are ignored
                grad_w = torch.sparse.sampled_addmm(ctx.matrix, grad_out, values.T, beta=0.0).values()
            if ctx.needs_input_grad[3]:
                order = torch.argsort(gauss, stable=True)
                rows, cols, vals = (t.index_select(0, order) for t in (gauss, pixel, weight))
                by_gauss = _csr(rows, cols, vals, (len(values), ctx.n_pixels))
                grad_v = by_gauss @ grad_out
            return grad_w, None, None, grad_v, None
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


def _sparse_path(values: torch.Tensor, pixel: torch.Tensor) -> bool:
    """Whether WeightedScatter takes the CSR path: CPU, float32 / float64, pairs sorted by pixel."""
    if values.is_cuda or values.dtype not in (torch.float32, torch.float64) or len(pixel) < 2:
        return False
    return bool((pixel[1:] >= pixel[:-1]).all())


def _csr(rows: torch.Tensor, cols: torch.Tensor, vals: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """A [size] CSR matrix of entries (rows[i], cols[i]) = vals[i]; rows [P] int64 sorted ascending."""
    offsets = torch.zeros(size[0] + 1, dtype=torch.int64)
    torch.cumsum(torch.bincount(rows, minlength=size[0]), 0, out=offsets[1:])
    with warnings.catch_warnings():  # "Sparse CSR tensor support is in beta state": used within its API
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(offsets, cols, vals.contiguous(), size)


def footprint_pairs(proj: Projected, width: int, height: int) -> Iterator[tuple[torch.Tensor, ...]]:
    """All (projection row, Gaussian, pixel) triples with the pixel inside the Gaussian's 3-sigma square,
    in blocks of whole Gaussians of about PAIR_BLOCK pairs (the cut that follows works in cache-sized
    pieces).

    Yields (row = view * N + Gaussian [P], gauss [P], px [P], py [P]) int64. Gathers are index_select on
    flat rows: advanced indexing (`x[rows]`, `x[view, gauss]`) is several times slower on the CPU, and so
    is its backward."""
    n = proj.valid.shape[1]
    flat = torch.nonzero(proj.valid.reshape(-1)).squeeze(1)  # view * N + Gaussian
    r = proj.radius.reshape(-1).index_select(0, flat)
    m = proj.mean2d.detach().reshape(-1, 2).index_select(0, flat)
    x0 = torch.clamp(torch.ceil(m[:, 0] - r), min=0).long()
    x1 = torch.clamp(torch.floor(m[:, 0] + r), max=width - 1).long()
    y0 = torch.clamp(torch.ceil(m[:, 1] - r), min=0).long()
    y1 = torch.clamp(torch.floor(m[:, 1] + r), max=height - 1).long()
    wx, wy = (x1 - x0 + 1).clamp(min=0), (y1 - y0 + 1).clamp(min=0)
    count = wx * wy
    end = torch.cumsum(count, 0)
    start = end - count
    total = int(end[-1]) if len(end) else 0
    # block k: the Gaussians whose pairs start in [k PAIR_BLOCK, (k + 1) PAIR_BLOCK)
    bounds = [*torch.searchsorted(start, torch.arange(0, total, PAIR_BLOCK)).tolist(), len(flat)]
    for lo, hi in itertools.pairwise(bounds):
        if hi <= lo:
            continue
        owner = torch.repeat_interleave(torch.arange(lo, hi, device=flat.device), count[lo:hi])
        local = torch.arange(int(start[lo]), int(end[hi - 1]), device=flat.device) - start.index_select(
            0, owner
        )
        width_of = wx.index_select(0, owner)
        px = x0.index_select(0, owner) + local % width_of
        py = y0.index_select(0, owner) + local // width_of
        row = flat.index_select(0, owner)
        yield row, row % n, px, py


def _pair_alpha(
    proj: Projected,
    opacities: torch.Tensor,
    row: torch.Tensor,
    gauss: torch.Tensor,
    px: torch.Tensor,
    py: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(sigma [P], alpha [P]) of pairs (row = view * N + Gaussian [P], gauss [P], px [P], py [P]): the
    Mahalanobis half-distance of the pixel from the Gaussian's 2D mean and its clamped alpha."""
    mean = proj.mean2d.reshape(-1, 2).index_select(0, row)
    conic = proj.conic.reshape(-1, 3).index_select(0, row)
    dx, dy = px.to(mean.dtype) - mean[:, 0], py.to(mean.dtype) - mean[:, 1]
    sigma = 0.5 * (conic[:, 0] * dx * dx + conic[:, 2] * dy * dy) + conic[:, 1] * dx * dy
    return sigma, torch.clamp(opacities.index_select(0, gauss) * torch.exp(-sigma), max=ALPHA_MAX)


def visible_pairs(
    proj: Projected, opacities: torch.Tensor, width: int, height: int
) -> tuple[torch.Tensor, ...]:
    """The footprint pairs whose alpha reaches ALPHA_MIN (sigma >= 0), found without autograd.

    Returns (row = view * N + Gaussian [P], gauss [P], px [P], py [P]) int64. Only these pairs enter the
    differentiable part of rasterize, so its gathers and their backward run over them, not over every
    pixel of every 3-sigma square (a little over half of which is cut here at the trainer's sizes)."""
    with torch.no_grad():
        parts = []
        for row, gauss, px, py in footprint_pairs(proj, width, height):
            sigma, alpha = _pair_alpha(proj, opacities, row, gauss, px, py)
            kept = torch.nonzero((sigma >= 0) & (alpha >= ALPHA_MIN)).squeeze(1)
            parts.append([t.index_select(0, kept) for t in (row, gauss, px, py)])
        if not parts:
            return tuple(torch.zeros(0, dtype=torch.int64, device=opacities.device) for _ in range(4))
        return tuple(torch.cat(ts) for ts in zip(*parts, strict=True))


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
    row, gauss, px, py = visible_pairs(proj, opacities, width, height)
    _, alpha = _pair_alpha(proj, opacities, row, gauss, px, py)  # the same bits as the cut's, with autograd
    pixel = (row.div(N, rounding_mode="floor") * height + py) * width + px
    # depth order within each view (ties by index), then group pairs by pixel
    device = values.device
    rank = torch.empty((V, N), dtype=torch.long, device=device)
    rank.scatter_(
        1,
        torch.sort(proj.depth.detach(), dim=1, stable=True).indices,
        torch.arange(N, device=device).expand(V, N).contiguous(),
    )
    order = torch.argsort(pixel * N + rank.reshape(-1).index_select(0, row))
    pixel, alpha = pixel.index_select(0, order), alpha.index_select(0, order)
    # transmittance before each pair: exclusive cumulative product of (1 - alpha) within its pixel
    log_keep = torch.log1p(-alpha)
    csum = torch.cumsum(log_keep, 0)
    first = torch.ones_like(pixel, dtype=torch.bool)
    first[1:] = pixel[1:] != pixel[:-1]
    seg_start = torch.cummax(
        torch.where(first, torch.arange(len(pixel), device=device), torch.zeros_like(pixel)), 0
    ).values
    before = csum - log_keep - (csum.index_select(0, seg_start) - log_keep.index_select(0, seg_start))
    T = torch.exp(before)
    # 3DGS stops before the pair that would drop T below 1e-4: the pairs behind it weigh nothing and are
    # dropped (exactly: their weight and its gradient are zero), so what follows runs over composited pairs
    included = torch.nonzero((T * (1 - alpha)) >= T_MIN).squeeze(1)
    weight = (alpha * T).index_select(0, included)
    pixel = pixel.index_select(0, included)
    composited = order.index_select(0, included)  # rows and Gaussians gathered once, in final order
    row, gauss = row.index_select(0, composited), gauss.index_select(0, composited)
    image = WeightedScatter.apply(weight, gauss, pixel, values, n_pix)
    depth_v = proj.depth.reshape(V * N).index_select(0, row)
    acc = torch.zeros(n_pix, dtype=values.dtype, device=device).index_add(0, pixel, weight)
    depth_sum = torch.zeros(n_pix, dtype=values.dtype, device=device).index_add(0, pixel, weight * depth_v)
    if background is not None:
        image = image + (1 - acc)[:, None] * background.reshape(1, C)
    depth = depth_sum / acc.clamp(min=1e-10)
    shape = (V, height, width)
    return image.reshape(*shape, C), acc.reshape(*shape, 1), depth.reshape(*shape, 1)
