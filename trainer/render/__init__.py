"""Differentiable Gaussian splatting (docs/DESIGN.md, "Model"): one `render` function, a pure-torch
backend that runs anywhere and is the test oracle, and gsplat on CUDA."""

from trainer.render.api import render
from trainer.render.output import RenderOutput

__all__ = ["RenderOutput", "render"]
