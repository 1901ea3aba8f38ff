"""Differentiable Gaussian splatting (docs/DESIGN.md, "Model"): one `render` function, a pure-torch
backend that runs anywhere and is the test oracle, and gsplat on CUDA."""

from liftgs.trainer.render.api import render
from liftgs.trainer.render.output import RenderOutput

__all__ = ["RenderOutput", "render"]
