"""Referential-grounding accuracy: top-1 prediction correct when the axis-aligned box of its masked points
overlaps the target's box with IoU >= 0.25 / 0.5; split into "unique" (the target's category occurs once in
the scene) and "multiple" (distractors of the same category), as ScanRefer reports it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def points_box(xyz: np.ndarray) -> np.ndarray:
    """xyz [P,3] -> [2,3] (min corner, max corner); P >= 1."""
    return np.stack([xyz.min(0), xyz.max(0)])


IOU_EPS = 1e-8  # ScanRefer's box IoU adds this to the union: an IoU of exactly 0.5 fails Acc@0.5 there


def box_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two axis-aligned boxes [2,3] (min, max), as ScanRefer computes it: inter / (union + 1e-8)."""
    inter = np.clip(np.minimum(a[1], b[1]) - np.maximum(a[0], b[0]), 0, None).prod()
    union = (a[1] - a[0]).prod() + (b[1] - b[0]).prod() - inter
    return float(inter / (union + IOU_EPS))


@dataclass(frozen=True)
class GroundingResult:
    """One referring expression: IoU of the predicted box with the target's, and whether the target's
    category repeats in the scene."""

    iou: float
    multiple: bool


def grounding_accuracy(results: list[GroundingResult]) -> dict:
    """{"overall" | "unique" | "multiple": {"Acc@0.25", "Acc@0.5", "count"}}; None where a split is empty."""
    out = {}
    for split, keep in (
        ("overall", lambda r: True),
        ("unique", lambda r: not r.multiple),
        ("multiple", lambda r: r.multiple),
    ):
        ious = np.array([r.iou for r in results if keep(r)])
        out[split] = {
            "Acc@0.25": round(float((ious >= 0.25).mean()), 6) if len(ious) else None,
            "Acc@0.5": round(float((ious >= 0.5).mean()), 6) if len(ious) else None,
            "count": len(ious),
        }
    return out
