"""Zero-shot grounding measured on scenes with ground truth: for each object a text query (e.g. "the red
box"), the mask the model answers with, the best mask among all its slots (the oracle: what a perfect
choice of slot would give; masks cleaned alike), and text sensitivity.

Text sensitivity is 1 - IoU between the mask a query's chosen slot predicts with the query's own text and
the mask the same slot predicts when the scene's queries are rotated by one (each slot is decoded with
another object's text). 0: the slot's mask ignores the text (slot identity alone decides it, and a fixed
colour -> slot table learned on the training rooms is wrong on new ones); 1: the mask follows the text
entirely.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from liftgs.evaluation.grounding import box_iou, points_box
from liftgs.inference.cleanup import COMPONENT_RADIUS, largest_component
from liftgs.inference.query import (
    EncodedCloud,
    clean_answers,
    decode_queries,
    embed_queries,
    encode_cloud,
    select_masks,
)
from liftgs.schemas.reader import Chunk
from liftgs.schemas.text_tower import ClipTextTower
from liftgs.trainer.model.lift_gs import LiftGS


@dataclass(frozen=True)
class ZeroShotResult:
    """Per query: mask IoU with its object, best IoU over every slot, text sensitivity, box IoU."""

    iou: float
    oracle_iou: float
    sensitivity: float
    box_iou: float


def mask_iou(a: np.ndarray, b: np.ndarray, empty: float = 0.0) -> float:
    """IoU of two bool masks; `empty` when both are empty."""
    union = (a | b).sum()
    return float((a & b).sum() / union) if union else empty


def mask_box_iou(xyz: np.ndarray, mask: np.ndarray, target: np.ndarray) -> float:
    """Box IoU of the extremes of a mask's points and of the target's (xyz [N,3]; masks [N] bool); 0 for
    an empty mask."""
    return box_iou(points_box(xyz[mask]), points_box(xyz[target])) if mask.any() else 0.0


def one_mask_results(
    xyz: np.ndarray,
    masks: list[np.ndarray],
    gt_instance: np.ndarray,
    instance_ids: list[int],
    sensitivities: list[float],
) -> list[ZeroShotResult]:
    """Results of a method with one mask [N] bool per query and no slots (its best-slot IoU is its IoU),
    against each query's object (instance id in gt_instance [N]); `sensitivities` per query."""
    out = []
    for mask, instance, sensitivity in zip(masks, instance_ids, sensitivities, strict=True):
        target = gt_instance == instance
        iou = mask_iou(mask, target)
        out.append(ZeroShotResult(iou, iou, sensitivity, mask_box_iou(xyz, mask, target)))
    return out


def zero_shot_queries(
    model: LiftGS,
    clip: ClipTextTower,
    cloud: Chunk,
    queries: list[str],
    instance_ids: list[int],
    component_radius: float = COMPONENT_RADIUS,
    encoded: EncodedCloud | None = None,
) -> list[ZeroShotResult]:
    """Each query against its object (instance id in cloud.gt_instance), the cloud encoded once (or
    `encoded`: encode_cloud of this cloud, shared by several query sets)."""
    encoded = encode_cloud(model, cloud.xyz, cloud.rgb) if encoded is None else encoded
    text = embed_queries(clip, queries)
    prediction = decode_queries(model, encoded, text).predictions[-1]
    answers = clean_answers(select_masks(prediction, text.spans), cloud.xyz, component_radius)
    all_probs = prediction.masks.sigmoid().cpu().numpy()  # [m', N] every slot
    all_masks = all_probs > 0.5
    rolled = queries[1:] + queries[:1]
    other = decode_queries(model, encoded, embed_queries(clip, rolled)).predictions[-1]
    other_masks = other.masks.sigmoid().cpu().numpy() > 0.5
    cleaned: dict[int, np.ndarray] = {}  # slot -> cleaned mask, made only for slots that touch a target
    out = []
    for answer, instance in zip(answers, instance_ids, strict=True):
        target = cloud.gt_instance == instance
        touching = np.flatnonzero(all_masks[:, target].any(axis=1))  # other slots have IoU 0 with it
        for slot in touching:
            if slot not in cleaned:
                cleaned[slot] = largest_component(
                    cloud.xyz, all_masks[slot], component_radius, all_probs[slot]
                )
        raw = all_masks[answer.mask_index]
        box = mask_box_iou(cloud.xyz, answer.mask, target)
        out.append(
            ZeroShotResult(
                iou=mask_iou(answer.mask, target),
                oracle_iou=max((mask_iou(cleaned[slot], target) for slot in touching), default=0.0),
                sensitivity=1.0 - mask_iou(raw, other_masks[answer.mask_index], empty=1.0)
                if len(queries) > 1
                else 0.0,
                box_iou=box,
            )
        )
    return out


def summarize_zero_shot(results: list[ZeroShotResult]) -> dict[str, float]:
    """Means over the queries, and box accuracy at IoU 0.25 and 0.5."""
    if not results:
        return {"queries": 0}
    return {
        "queries": len(results),
        "mask_iou": float(np.mean([r.iou for r in results])),
        "oracle_iou": float(np.mean([r.oracle_iou for r in results])),
        "text_sensitivity": float(np.mean([r.sensitivity for r in results])),
        "Acc@0.25": float(np.mean([r.box_iou >= 0.25 for r in results])),
        "Acc@0.5": float(np.mean([r.box_iou >= 0.5 for r in results])),
    }
