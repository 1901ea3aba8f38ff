"""Stub ONNX bundles with the exact signatures of real SAM and CLIP exports (docs/DESIGN.md,
"Model bundles")."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import torch


def export_onnx(module: torch.nn.Module, args: tuple[torch.Tensor, ...], path: Path, **kwargs: Any) -> None:
    """torch.onnx.export with the TorchScript exporter (dynamo=False), as the bundle contract asks: its
    graphs match what segment-anything and open_clip export scripts produce. Its deprecation notices are
    silenced here, where the choice is deliberate."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", torch.jit.TracerWarning)  # model code's Python-side shape checks
        torch.onnx.export(module, args, str(path), dynamo=False, opset_version=17, **kwargs)
