"""What the pseudo-labels themselves tell apart: lifting (evaluation.lifting) with the ground-truth
instances in place of any segmentation. Not a method (it reads ground truth), a bound: a query answers
with the whole object whose mean lifted feature is nearest its text (cosine), and "no match" when that
cosine is below a threshold (evaluation.lifting.no_match_threshold, fitted on validation rooms). Where
this bound fails, the CLIP features the labeler wrote do not separate the queries (e.g. "the red chair"
scores as high in a room with a red table and a blue chair as in one with a red chair), and no model
distilled from them can be expected to; where it succeeds and a model does not, the model is the limit.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from liftgs.evaluation.skills import Method
from liftgs.evaluation.zero_shot import mask_iou


def instance_features(
    features: np.ndarray, gt_instance: np.ndarray, min_points: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """features [N,F] float32 (evaluation.lifting.lift_features: unit rows, zero where no segment saw the
    point), gt_instance [N] int (0: no object) -> (ids [I] int64, [I,F] float32): each object's unit mean
    feature over its seen points, for the objects with >= min_points seen points."""
    seen = np.linalg.norm(features, axis=1) > 0
    ids, means = [], []
    for i in np.unique(gt_instance[gt_instance > 0]):
        rows = seen & (gt_instance == i)
        if rows.sum() >= min_points:
            mean = features[rows].astype(np.float64).mean(0)
            ids.append(int(i))
            means.append(mean / max(float(np.linalg.norm(mean)), 1e-12))
    width = features.shape[1]
    return np.asarray(ids, np.int64), np.asarray(means, np.float32).reshape(len(ids), width)


def nearest_instances(means: np.ndarray, text: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """means [I,F] unit object features, text [Q,F] unit query embeddings -> (row in means [Q] int64,
    its cosine [Q] float32); row -1 and cosine -inf when there is no object."""
    if not len(means):
        return np.full(len(text), -1, np.int64), np.full(len(text), -np.inf, np.float32)
    scores = np.asarray(text, np.float32) @ means.T  # [Q,I]
    best = scores.argmax(axis=1)
    return best, scores[np.arange(len(text)), best]


def ceiling_scores(
    features: np.ndarray, gt_instance: np.ndarray, text: np.ndarray, min_points: int = 1
) -> list[float]:
    """Per query [Q,F]: the cosine of the nearest object's mean feature (nearest_instances), the score the
    ceiling's "no match" threshold is fitted on."""
    means = instance_features(features, gt_instance, min_points)[1]
    return nearest_instances(means, text)[1].tolist()


def ceiling_method(
    features: np.ndarray,
    gt_instance: np.ndarray,
    encode: Callable[[list[str]], np.ndarray],
    threshold: float,
    min_points: int = 1,
) -> Method:
    """The bound as an evaluation.skills method on one room: texts -> (the nearest object's points [N]
    bool per text, text sensitivities (1 - IoU with the object each text gets when the texts are rotated
    by one), "no match" where the cosine < threshold). features [N,F] (lift_features), gt_instance [N];
    encode: texts -> [Q,F] unit text embeddings."""
    ids, means = instance_features(features, gt_instance, min_points)

    def masks_of(text: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
        best, cosine = nearest_instances(means, text)
        empty = np.zeros(len(gt_instance), bool)
        return [gt_instance == ids[b] if b >= 0 else empty for b in best], cosine

    def answer(texts: list[str]) -> tuple[list[np.ndarray], list[float], list[bool]]:
        text = encode(texts)
        masks, cosine = masks_of(text)
        rolled = masks_of(np.roll(text, -1, axis=0))[0]
        sensitivities = [
            1.0 - mask_iou(m, r, empty=1.0) if len(texts) > 1 else 0.0
            for m, r in zip(masks, rolled, strict=True)
        ]
        return masks, sensitivities, [bool(c < threshold) for c in cosine]

    return answer
