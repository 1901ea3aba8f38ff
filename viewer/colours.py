"""Colours for ids and overlays: a fixed, well-spread palette so that the same id has the same colour in
every panel and every run."""

from __future__ import annotations

import cv2
import numpy as np

UNLABELED = np.array([90, 90, 90], np.uint8)  # points or pixels without an id


def id_colours(ids: np.ndarray) -> np.ndarray:
    """ids [N] int (negative = none) -> [N,3] uint8: hue by the golden ratio per id, gray for none."""
    ids = np.asarray(ids)
    hue = (ids.astype(np.float64) * 0.618033988749895) % 1.0
    sat = 0.55 + 0.35 * ((ids // 7) % 2)
    val = 0.95 - 0.25 * ((ids // 3) % 2)
    hsv = np.stack([hue * 180.0, sat * 255.0, val * 255.0], -1).astype(np.uint8).reshape(-1, 1, 3)
    rgb = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB).reshape(-1, 3)
    return np.where((ids < 0)[:, None], UNLABELED, rgb).astype(np.uint8)


def semantics_overlay(color: np.ndarray, semantics: np.ndarray, alpha: float = 0.5) -> np.ndarray:
    """color [H,W,3] uint8 RGB, semantics [H,W] int32 (-1 = none) -> [H,W,3] uint8: each segment tinted
    with its id colour, segment outlines drawn white; pixels of no segment keep the image."""
    seg = np.asarray(semantics)
    tint = id_colours(seg.reshape(-1)).reshape(*seg.shape, 3).astype(np.float32)
    out = color.astype(np.float32)
    has = seg >= 0
    out[has] = (1 - alpha) * out[has] + alpha * tint[has]
    edge = np.zeros(seg.shape, bool)
    edge[:, 1:] |= seg[:, 1:] != seg[:, :-1]
    edge[1:, :] |= seg[1:, :] != seg[:-1, :]
    out[edge] = 255.0
    return out.round().astype(np.uint8)


def component_colours(components: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """components [N,3] float (features already projected on their principal directions, viewer.lift),
    valid [N] bool -> [N,3] uint8: each component scaled to 0-255 between its 2nd and 98th percentile over
    the valid rows (the usual picture of a feature field), gray where not valid."""
    out = np.tile(UNLABELED, (len(components), 1))
    rows = np.asarray(components, np.float64)[valid]
    if not len(rows):
        return out
    lo, hi = np.percentile(rows, 2, axis=0), np.percentile(rows, 98, axis=0)
    scaled = np.clip((rows - lo) / np.maximum(hi - lo, 1e-9), 0.0, 1.0)
    out[valid] = (scaled * 255).round().astype(np.uint8)
    return out
