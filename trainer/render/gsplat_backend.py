"""gsplat backend (CUDA): `gsplat.rasterization` with the same inputs and outputs as the torch backend.

gsplat puts pixel centres at +0.5 (pixel j spans [j, j+1]); ours are at integers (OpenCV), so the principal
point is shifted by half a pixel on the way in. Wide values are rendered in chunks of 32 channels (gsplat's
kernels are specialised for up to 32+ channels and memory grows with the channel count). Known difference:
gsplat clamps alpha at 0.999 (the torch backend at 0.99, as 3DGS) and evaluates every pixel of the 16x16
tiles a footprint touches, so results agree to ~1e-3 for opacities below 0.99, not bit for bit.
"""

from __future__ import annotations

import torch

from trainer.render.api import RenderOutput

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
) -> RenderOutput:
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
    outs, alpha, depth = [], None, None
    for lo in range(0, values.shape[1], CHANNEL_CHUNK):
        chunk = values[:, lo : lo + CHANNEL_CHUNK]
        mode = "RGB+ED" if alpha is None else "RGB"
        bg = (
            None
            if background is None
            else background[lo : lo + CHANNEL_CHUNK][None].expand(len(viewmats), -1)
        )
        img, alphas, _ = rasterization(
            means,
            quats,
            scales,
            opacities,
            chunk,
            viewmats,
            Ks,
            width,
            height,
            near_plane=0.01,
            eps2d=0.3,
            render_mode=mode,
            backgrounds=bg,
            packed=False,
            rasterize_mode="classic",
        )
        if alpha is None:
            depth = img[..., -1:]
            img = img[..., :-1]
            alpha = alphas
        outs.append(img)
    return RenderOutput(torch.cat(outs, dim=-1), alpha, depth)
