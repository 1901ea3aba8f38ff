"""What every exporter shares: loading a local Hugging Face folder, the parity report, file copies."""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np


class ExportError(Exception):
    """An export that cannot be made; the message names the file or package and what was expected."""


EXTRA_INSTALL = (
    "pip install 'liftgs[export]' installs transformers and segment-anything; segment_anything imports "
    "torchvision, the build matching your torch"
)


def need(package: str, install: str = EXTRA_INSTALL) -> Any:
    """import `package`, or ExportError naming it and how to install it."""
    import importlib

    try:
        return importlib.import_module(package)
    except ImportError as exc:
        raise ExportError(
            f"this export needs the Python package {package!r}, which does not import here ({exc}); "
            f"install it ({install})"
        ) from None


def load_weights_only(path: Path) -> Any:
    """torch.load(path, weights_only=True) on the CPU: tensors and plain values only; ExportError naming the
    file for anything else (a pickle that needs code to load, a truncated or foreign file)."""
    import torch

    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ExportError(
            f"{path}: not loadable as weights (torch.load with weights_only=True; a checkpoint that needs "
            f"code to load is refused): {exc}"
        ) from None


def load_hf(folder: Path, classes: dict[str, str]) -> tuple[Any, str]:
    """(model in eval mode, its config's model_type) from a local Hugging Face folder (config.json + weights),
    never downloading. `classes`: accepted model_type -> transformers class name."""
    config_path = folder / "config.json"
    if not config_path.is_file():
        raise ExportError(f"{folder}: no config.json; expected a Hugging Face model folder (save_pretrained)")
    try:
        model_type = json.loads(config_path.read_text()).get("model_type", "")
    except json.JSONDecodeError as exc:
        raise ExportError(f"{config_path}: invalid JSON: {exc}") from None
    if model_type not in classes:
        raise ExportError(
            f"{config_path}: model_type {model_type!r}, expected one of {sorted(classes)} for this export"
        )
    transformers = need("transformers")
    cls = getattr(transformers, classes[model_type])
    try:
        model = cls.from_pretrained(str(folder), local_files_only=True)
    except Exception as exc:
        raise ExportError(f"{folder}: {classes[model_type]} could not load it: {exc}") from None
    return model.eval(), model_type


def copy_if_present(source: Path, out: Path, names: tuple[str, ...]) -> list[str]:
    """Copy the named files that exist in `source` into `out`; returns the copied names."""
    copied = []
    for name in names:
        if (source / name).is_file():
            shutil.copy(source / name, out / name)
            copied.append(name)
    return copied


@dataclass
class Parity:
    """Max abs difference of each output, ONNX vs torch, on one test input."""

    diffs: dict[str, float]
    tolerance: float

    @property
    def ok(self) -> bool:
        return all(d <= self.tolerance for d in self.diffs.values())

    def lines(self) -> list[str]:
        return [
            f"  {name:<32} max |onnx - torch| = {d:.2e}"
            + ("" if d <= self.tolerance else "  (over tolerance)")
            for name, d in self.diffs.items()
        ]


def max_abs(a: np.ndarray, b: Any) -> float:
    b = b.detach().cpu().numpy() if hasattr(b, "detach") else np.asarray(b)
    if a.shape != b.shape:
        raise ExportError(f"ONNX output shape {a.shape} differs from torch's {b.shape}")
    return float(np.abs(a.astype(np.float64) - b.astype(np.float64)).max()) if a.size else 0.0


def probe_image(side: int, seed: int = 0) -> np.ndarray:
    """[side, side*4/3, 3] uint8: colour gradients plus rectangles (not square: the padding is exercised)."""
    rng = np.random.default_rng(seed)
    h, w = side, side * 4 // 3
    y, x = np.mgrid[0:h, 0:w]
    image = np.stack([x * 255 // w, y * 255 // h, (x + y) * 255 // (h + w)], -1).astype(np.uint8)
    for _ in range(4):
        x0, y0 = rng.integers(0, w // 2), rng.integers(0, h // 2)
        image[y0 : y0 + h // 3, x0 : x0 + w // 3] = rng.integers(0, 255, 3)
    return image


def probe_prompts(h: int, w: int) -> np.ndarray:
    """[3,2] float32 point prompts (x, y) spread over an h x w probe image, for the SAM parity checks."""
    return np.array([[w * 0.25, h * 0.3], [w * 0.6, h * 0.5], [w * 0.8, h * 0.8]], np.float32)
