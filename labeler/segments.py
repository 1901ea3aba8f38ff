"""Semantics and Index2Semantics of one frame (paper appendix A.1): paint masks into one segment-index
map, then one CLIP feature per surviving segment."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import find_objects

from liftgs.labeler.amg import Mask
from liftgs.labeler.bundles import ClipImageTower


@dataclass
class FrameSegments:
    """semantics [H,W] int32 (-1 = none); per segment s (row s): features [S,F] float16 L2-normalised,
    area [S] int64 painted pixels, box [S,4] float32 xyxy (inclusive max), pred_iou [S], stability [S]."""

    semantics: np.ndarray
    features: np.ndarray
    area: np.ndarray
    box: np.ndarray
    pred_iou: np.ndarray
    stability: np.ndarray


def paint_semantics(
    masks: list[Mask], shape: tuple[int, int], min_pixels: int
) -> tuple[np.ndarray, list[int]]:
    """Paint masks largest first (so small objects stay on top), drop segments left with fewer than
    `min_pixels` visible pixels, renumber densely (segment 0 = the largest kept mask). Returns
    (semantics [H,W] int32, -1 = none; index into `masks` of each segment)."""
    order = sorted(range(len(masks)), key=lambda i: -masks[i].area)
    painted = np.full(shape, -1, np.int32)
    for rank, i in enumerate(order):
        painted[masks[i].segmentation] = rank
    counts = np.bincount(painted[painted >= 0].ravel(), minlength=len(order))
    survivors = [order[rank] for rank in range(len(order)) if counts[rank] >= min_pixels]
    # paint the survivors again, so a dropped segment's pixels fall back to the mask beneath it
    semantics = np.full(shape, -1, np.int32)
    for new, i in enumerate(survivors):
        semantics[masks[i].segmentation] = new
    return semantics, survivors


def segment_boxes(semantics: np.ndarray, n: int) -> np.ndarray:
    """[n,4] float32 xyxy boxes (inclusive max) of the painted pixels of segments 0..n-1."""
    boxes = np.zeros((n, 4), np.float32)
    for s, found in enumerate(find_objects(semantics + 1, max_label=n)):
        if found is not None:
            ys, xs = found
            boxes[s] = (xs.start, ys.start, xs.stop - 1, ys.stop - 1)
    return boxes


def segment_crop(image: np.ndarray, segment: np.ndarray, box: np.ndarray, margin: float) -> np.ndarray:
    """Square crop of one segment: its box grown by `margin` of its size, background blanked to black,
    padded to a square (centred). image [H,W,3] uint8, segment [H,W] bool -> [S,S,3] uint8."""
    h, w = segment.shape
    x0, y0, x1, y1 = box
    mx, my = margin * (x1 - x0 + 1), margin * (y1 - y0 + 1)
    x0, y0 = int(max(0, np.floor(x0 - mx))), int(max(0, np.floor(y0 - my)))
    x1, y1 = int(min(w - 1, np.ceil(x1 + mx))), int(min(h - 1, np.ceil(y1 + my)))
    crop = np.where(segment[y0 : y1 + 1, x0 : x1 + 1, None], image[y0 : y1 + 1, x0 : x1 + 1], 0).astype(
        np.uint8
    )
    ch, cw = crop.shape[:2]
    side = max(ch, cw)
    square = np.zeros((side, side, 3), np.uint8)
    oy, ox = (side - ch) // 2, (side - cw) // 2
    square[oy : oy + ch, ox : ox + cw] = crop
    return square


def frame_segments(
    image: np.ndarray,
    masks: list[Mask],
    clip: ClipImageTower,
    *,
    min_pixels: int = 100,
    margin: float = 0.1,
    batch: int = 32,
) -> tuple[FrameSegments, float]:
    """Semantics + one CLIP feature per segment for one frame. image [H,W,3] uint8.

    Returns (segments, seconds spent in the CLIP image tower)."""
    semantics, source = paint_semantics(masks, image.shape[:2], min_pixels)
    n = len(source)
    boxes = segment_boxes(semantics, n)
    area = np.bincount(semantics[semantics >= 0].ravel(), minlength=n).astype(np.int64)
    features = np.zeros((n, clip.spec.embed_dim), np.float16)
    model_s = 0.0
    for lo in range(0, n, batch):
        crops = [segment_crop(image, semantics == s, boxes[s], margin) for s in range(lo, min(n, lo + batch))]
        pixels = clip.preprocess(crops)
        t = time.perf_counter()
        features[lo : lo + len(crops)] = clip.encode_images(pixels).astype(np.float16)
        model_s += time.perf_counter() - t
    return FrameSegments(
        semantics=semantics,
        features=features,
        area=area,
        box=boxes,
        pred_iou=np.array([masks[i].pred_iou for i in source], np.float32),
        stability=np.array([masks[i].stability for i in source], np.float32),
    ), model_s
