"""Preview PNGs written during training: for one view of a sample, side by side, the target image, the
rendered RGB, the rendered masks of the queries matched to the pseudo-label segments and those segments'
masks, each segment in its own colour (the same colour for a matched pair)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from liftgs.trainer.data.batch import View
from liftgs.trainer.model.lift_gs import SampleOutput
from liftgs.trainer.objective import matched_masks, render_view


def segment_colours(n: int) -> np.ndarray:
    """[n,3] float RGB in 0-1, well separated hues (golden-ratio steps)."""
    hsv = np.stack([(np.arange(n) * 0.618034 % 1.0) * 180, np.full(n, 200), np.full(n, 255)], 1)
    return cv2.cvtColor(hsv.astype(np.uint8)[None], cv2.COLOR_HSV2RGB)[0].astype(np.float32) / 255.0


def paint_masks(masks: np.ndarray, colours: np.ndarray) -> np.ndarray:
    """masks [S,H,W] float 0-1 (soft or hard) -> [H,W,3] float: each pixel the colour of its strongest
    mask, scaled by that mask's value."""
    if len(masks) == 0:
        return np.zeros((*masks.shape[1:], 3), np.float32)
    best = masks.argmax(0)
    return colours[best] * masks.max(0)[..., None]


@torch.no_grad()
def preview_panel(out: SampleOutput, view: View, backend: str = "auto") -> np.ndarray:
    """[H, 4W, 3] uint8 RGB: target | rendered RGB | matched rendered masks | pseudo-label masks."""
    out = out.float()
    h, w = view.image.shape[:2]
    rgb = render_view(out.gaussians, out.gaussians.rgb, view, backend)
    colours = segment_colours(len(view.masks))
    if len(view.masks):
        predicted, targets = matched_masks(out, view, backend)
    else:
        predicted, targets = torch.zeros(0, h, w), view.masks
    tiles = [
        view.image.cpu().numpy(),
        rgb.clamp(0, 1).cpu().numpy(),
        paint_masks(predicted.cpu().numpy(), colours),
        paint_masks(targets.cpu().numpy().astype(np.float32), colours),
    ]
    return (np.concatenate(tiles, axis=1) * 255).round().astype(np.uint8)


def write_preview(path: Path, panel: np.ndarray) -> None:
    """panel [H,W,3] uint8 RGB -> PNG at path (folders created)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(panel, cv2.COLOR_RGB2BGR)):
        raise OSError(f"{path}: could not write the preview PNG")
