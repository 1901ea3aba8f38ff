"""`render`: 3D Gaussians + pinhole cameras -> images of any number of channels, alpha and expected depth."""

from __future__ import annotations

from typing import Literal

import torch

from liftgs.trainer.render.output import RenderOutput
from liftgs.trainer.render.projection import project

Backend = Literal["auto", "torch", "gsplat", "dense"]


def gsplat_available() -> bool:
    try:
        import gsplat  # noqa: F401
    except ImportError:
        return False
    return torch.cuda.is_available()


def render(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    opacities: torch.Tensor,
    values: torch.Tensor,
    cam_to_world: torch.Tensor,
    K: torch.Tensor,
    width: int,
    height: int,
    background: torch.Tensor | None = None,
    backend: Backend = "auto",
    near_plane: float = 0.01,
    eps2d: float = 0.3,
) -> RenderOutput:
    """Splat N Gaussians into V views.

    means [N,3] world metres, quats [N,4] (w,x,y,z; normalised here), scales [N,3] metres, opacities [N]
    in [0,1], values [N,C] (RGB, mask probabilities, features...), cam_to_world [V,4,4] (OpenCV camera),
    K [V,3,3] (pixel centres at integer coordinates), background [C] or None. Differentiable in means,
    quats, scales, opacities and values. `backend`: "torch" (any device), "gsplat" (CUDA), "dense" (the
    reference, O(pixels x Gaussians)), "auto" = gsplat when installed and the tensors are on CUDA.
    near_plane (metres) culls Gaussians at or behind it; eps2d (px^2) is the 2D low-pass filter of 3DGS
    (gsplat's names and defaults; every backend gets the same values from here).
    """
    if values.ndim != 2 or values.shape[0] != means.shape[0]:
        raise ValueError(f"values must be [N, C] with N = {means.shape[0]}, got {tuple(values.shape)}")
    if backend == "auto":
        backend = "gsplat" if means.is_cuda and gsplat_available() else "torch"
    if backend == "gsplat":
        from liftgs.trainer.render.gsplat_backend import render_gsplat

        return render_gsplat(
            means,
            quats,
            scales,
            opacities,
            values,
            cam_to_world,
            K,
            width,
            height,
            background,
            near_plane=near_plane,
            eps2d=eps2d,
        )
    V = cam_to_world.shape[0]
    if means.shape[0] == 0:
        zeros = values.new_zeros(V, height, width, 1)
        img = values.new_zeros(V, height, width, values.shape[1])
        if background is not None:
            img = img + background.reshape(1, 1, 1, -1)
        return RenderOutput(img, zeros, zeros.clone())
    proj = project(
        means,
        quats,
        scales,
        cam_to_world.to(means.dtype),
        K.to(means.dtype),
        width,
        height,
        near_plane=near_plane,
        eps2d=eps2d,
    )
    if backend == "torch":
        from liftgs.trainer.render.torch_backend import rasterize
    elif backend == "dense":
        from liftgs.trainer.render.reference import rasterize_dense as rasterize
    else:
        raise ValueError(f"unknown render backend {backend!r}; expected auto, torch, gsplat or dense")
    image, alpha, depth = rasterize(proj, opacities, values, width, height, background)
    return RenderOutput(image, alpha, depth)
