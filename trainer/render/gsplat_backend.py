"""gsplat backend (CUDA): `gsplat.rasterization` with the same inputs and outputs as the torch backend.

gsplat puts pixel centres at +0.5 (pixel j spans [j, j+1]); ours are at integers (OpenCV), so the principal
point is shifted by half a pixel on the way in. Wide values (masks + features: 300+ channels) go through
gsplat's own channel chunking (32 at a time), which projects and bins the Gaussians once for all chunks.

Where the two backends differ, by design: the torch backend bounds a footprint by the 3-sigma square of
3DGS and clamps alpha at 0.99; gsplat keeps every pixel where alpha >= 1/255 (its box reaches 3.33 sigma)
and clamps at 0.999. For opacities below 0.35 the footprints coincide (beyond 3 sigma alpha < 1/255) and
the outputs agree to float32 rounding; above, gsplat adds the faint rims (alpha up to 0.011) the torch
backend drops.
"""

from __future__ import annotations

import torch

from liftgs.trainer.render.output import RenderOutput

CHANNEL_CHUNK = 32


def render_gsplat(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    opacities: torch.Tensor,
    values: torch.Tensor,
    cam_to_world: torch.Tensor,
    K: torch.Tensor,
    width: int,
    height: int,
    background: torch.Tensor | None,
    *,
    near_plane: float,
    eps2d: float,
) -> RenderOutput:
    """Same shapes as `render`: values [V,H,W,C], alpha [V,H,W,1], expected depth [V,H,W,1]."""
    if not means.is_cuda:
        raise RuntimeError(
            "the gsplat backend needs CUDA tensors (gsplat has no CPU path); use backend='torch'"
        )
    try:
        from gsplat import rasterization
    except ImportError as exc:
        raise RuntimeError("backend='gsplat' needs the gsplat package: pip install 'liftgs[gpu]'") from exc
    viewmats = torch.linalg.inv(cam_to_world)
    Ks = K.clone()
    Ks[:, 0, 2] += 0.5
    Ks[:, 1, 2] += 0.5
    image, alpha, _ = rasterization(
        means,
        quats,
        scales,
        opacities,
        values,
        viewmats,
        Ks,
        width,
        height,
        near_plane=near_plane,
        eps2d=eps2d,
        render_mode="RGB+ED",
        backgrounds=None if background is None else background[None].expand(len(viewmats), -1),
        packed=False,
        rasterize_mode="classic",
        channel_chunk=CHANNEL_CHUNK,
    )
    return RenderOutput(image[..., :-1], alpha, image[..., -1:])
