"""Prompt images as the paper shows a segment to a captioner (appendix "VLM Captions", Figure "Input Image to
VLM for Captions"): the frame around the segment's box, the segment's pixels alpha-blended toward a
highlight colour, and a red box drawn around it."""

from __future__ import annotations

import cv2
import numpy as np

from liftgs.schemas.captions import CaptionConfig


def context_window(box: np.ndarray, shape: tuple[int, int], context: float) -> tuple[int, int, int, int]:
    """The square window (x0, y0, x1, y1, exclusive max) centred on `box` [4] xyxy (inclusive max), its
    side the box's longer side grown by `context` of it on each side; it may reach outside the image."""
    x0, y0, x1, y1 = (float(v) for v in box)
    side = max(x1 - x0 + 1, y1 - y0 + 1) * (1 + 2 * context)
    cx, cy = (x0 + x1 + 1) / 2, (y0 + y1 + 1) / 2
    wx0, wy0 = round(cx - side / 2), round(cy - side / 2)
    s = max(1, round(side))
    return wx0, wy0, wx0 + s, wy0 + s


def prompt_image(
    image: np.ndarray, segment: np.ndarray, box: np.ndarray, config: CaptionConfig, side: int
) -> np.ndarray:
    """image [H,W,3] uint8 RGB, segment [H,W] bool, box [4] xyxy (inclusive max) -> [side,side,3] uint8: the
    context window (black outside the image) resized to `side`, the segment highlighted, the box in red
    (drawn just outside the segment's box, `config.box_px` wide at `side`)."""
    h, w = segment.shape
    x0, y0, x1, y1 = context_window(box, (h, w), config.context)
    n = x1 - x0
    crop = np.zeros((n, n, 3), np.uint8)
    mask = np.zeros((n, n), bool)
    sx0, sy0, sx1, sy1 = max(0, x0), max(0, y0), min(w, x1), min(h, y1)
    if sx1 > sx0 and sy1 > sy0:
        crop[sy0 - y0 : sy1 - y0, sx0 - x0 : sx1 - x0] = image[sy0:sy1, sx0:sx1]
        mask[sy0 - y0 : sy1 - y0, sx0 - x0 : sx1 - x0] = segment[sy0:sy1, sx0:sx1]
    interpolation = cv2.INTER_AREA if n > side else cv2.INTER_LINEAR
    out = cv2.resize(crop, (side, side), interpolation=interpolation)
    m = cv2.resize(mask.astype(np.uint8), (side, side), interpolation=cv2.INTER_NEAREST).astype(bool)
    a = config.highlight_alpha
    blended = (1 - a) * out[m].astype(np.float32) + a * np.asarray(config.highlight_rgb, np.float32)
    out[m] = np.clip(np.rint(blended), 0, 255).astype(np.uint8)
    scale = side / n
    pad = config.box_px / 2 + 1
    p0 = (round((box[0] - x0) * scale - pad), round((box[1] - y0) * scale - pad))
    p1 = (round((box[2] + 1 - x0) * scale + pad), round((box[3] + 1 - y0) * scale + pad))
    cv2.rectangle(out, p0, p1, tuple(int(c) for c in config.box_rgb), config.box_px)
    return out


def prompt_images(
    image: np.ndarray,
    semantics: np.ndarray,
    boxes: np.ndarray,
    config: CaptionConfig,
    side: int,
    segments: range | None = None,
) -> list[np.ndarray]:
    """One prompt image per segment of a frame (or of `segments`): semantics [H,W] int32 (-1 = none),
    boxes [S,4]."""
    chosen = range(len(boxes)) if segments is None else segments
    return [prompt_image(image, semantics == s, boxes[s], config, side) for s in chosen]
