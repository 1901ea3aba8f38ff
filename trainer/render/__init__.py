"""Differentiable Gaussian splatting (DESIGN section 8): one `render` function, a pure-torch backend that
runs anywhere and is the test oracle, and gsplat on CUDA."""

from trainer.render.api import RenderOutput, render

__all__ = ["RenderOutput", "render"]
