"""Training-free lifting: the baseline a learned model must beat on the same pseudo-labels (the learning
benchmark's baseline (b); ConceptFusion / OpenMask3D-style feature lifting).

Each fused point takes the mean of the (unit) CLIP features of the segments it projects into, over the
labeled frames that see it: fusion's visibility rule (`schemas.frame.points_agreeing_with_depth`: in front
of the camera, inside the depth map, its depth within `DEPTH_TOLERANCE` of the measured one), then the
nearest pixel of the frame's Semantics map. A text query takes the points whose feature is closer to its
text than to any other query of the scene or to a background text ("wall", "floor", "ceiling": each point
goes to its nearest text), cleaned as the model's answers are (the largest piece within
`COMPONENT_RADIUS`). It answers "no match" when its mask is empty or its points' mean cosine to the text is
below a threshold (`no_match_threshold`, fitted on validation rooms). No training; the same labels, text
tower and cleanup as the model, so the difference is what 3D learning adds.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from liftgs.evaluation.zero_shot import mask_iou
from liftgs.inference.cleanup import COMPONENT_RADIUS, largest_component
from liftgs.schemas.categories import ROOM_SURFACES
from liftgs.schemas.frame import points_agreeing_with_depth
from liftgs.schemas.reader import SceneReader

DEPTH_TOLERANCE = 0.05  # metres: a frame sees a point whose depth it measures within this


def lift_features(scene: SceneReader, xyz: np.ndarray, tolerance: float = DEPTH_TOLERANCE) -> np.ndarray:
    """xyz [N,3] float32 (world frame, metres) -> [N,F] float32: each point's unit mean segment feature
    over the scene's labeled frames that see it; zero rows for points no frame sees inside a segment."""
    xyz = np.asarray(xyz, np.float64)
    width = scene.array("labels", "segments/features").shape[1]
    total = np.zeros((len(xyz), width), np.float32)
    for t in range(scene.num_frames):
        frame = scene.frame(t)
        features = scene.segments(t).features.astype(np.float32)
        if not len(features):
            continue
        features /= np.maximum(np.linalg.norm(features, axis=1, keepdims=True), 1e-12)
        world_to_cam = np.linalg.inv(frame.cam_to_world)
        seen = np.flatnonzero(
            points_agreeing_with_depth(xyz, frame.depth, frame.K_depth, world_to_cam, tolerance)
        )
        cam = xyz[seen] @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
        uv = cam @ frame.K_color.T
        u = np.rint(uv[:, 0] / uv[:, 2]).astype(np.int64)
        v = np.rint(uv[:, 1] / uv[:, 2]).astype(np.int64)
        h, w = frame.semantics.shape
        inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        segment = np.full(len(seen), -1, np.int64)
        segment[inside] = frame.semantics[v[inside], u[inside]]
        hit = segment >= 0
        np.add.at(total, seen[hit], features[segment[hit]])
    norm = np.linalg.norm(total, axis=1, keepdims=True)
    return np.where(norm > 0, total / np.maximum(norm, 1e-12), 0.0).astype(np.float32)


def lifted_masks(
    features: np.ndarray,
    xyz: np.ndarray,
    text: np.ndarray,
    component_radius: float = COMPONENT_RADIUS,
    min_cosine: float = -1.0,
) -> list[np.ndarray]:
    """features [N,F] (lift_features), xyz [N,3], text [Q,F] unit query embeddings -> Q masks [N] bool:
    the points nearest (cosine) to each query among the Q, and at least `min_cosine` from it (OpenMask3D-
    style thresholding; -1: any), largest piece kept."""
    scores = features @ np.asarray(text, np.float32).T  # [N,Q]
    nearest = scores.argmax(axis=1)
    felt = np.linalg.norm(features, axis=1) > 0
    return [
        largest_component(
            xyz, felt & (nearest == q) & (scores[:, q] >= min_cosine), component_radius, scores[:, q]
        )
        for q in range(len(text))
    ]


def lifted_scores(features: np.ndarray, masks: list[np.ndarray], text: np.ndarray) -> list[float]:
    """Per query [Q,F], the mean cosine of its mask's points (features [N,F]) to its text; 0 when empty."""
    return [
        float((features[m] @ np.asarray(t, np.float32)).mean()) if m.any() else 0.0
        for m, t in zip(masks, text, strict=True)
    ]


def lifted_answers(
    features: np.ndarray,
    xyz: np.ndarray,
    text: np.ndarray,
    background: np.ndarray,
    min_cosine: float = -1.0,
    component_radius: float = COMPONENT_RADIUS,
) -> tuple[list[np.ndarray], list[float]]:
    """Per query [Q,F]: its lifted mask [N] bool (lifted_masks) and lifted_scores, the queries competing
    with the `background` texts [B,F] for the points (ConceptFusion-style: what the room is made of
    besides the objects, e.g. "wall", "floor", "ceiling", so that a query is not handed every point of
    the room; the stub CLIP's image tower sees no surface category, hence also `min_cosine`)."""
    both = np.concatenate([np.asarray(text, np.float32), np.asarray(background, np.float32)])
    masks = lifted_masks(features, xyz, both, component_radius, min_cosine)[: len(text)]
    return masks, lifted_scores(features, masks, text)


def lifting_method(
    features: np.ndarray,
    xyz: np.ndarray,
    encode: Callable[[list[str]], np.ndarray],
    threshold: float,
    min_cosine: float = -1.0,
    background: tuple[str, ...] = ROOM_SURFACES,
    component_radius: float = COMPONENT_RADIUS,
) -> Callable[[list[str]], tuple[list[np.ndarray], list[float], list[bool]]]:
    """Lifting as an evaluation.skills method on one room: texts -> (lifted_answers' masks against the
    `background` texts, text sensitivities (1 - IoU with the mask each text gets when the texts are
    rotated by one), "no match" where the mask is empty or its score < threshold). encode: texts ->
    [Q,F] unit text embeddings."""
    behind = encode(list(background))

    def answer(texts: list[str]) -> tuple[list[np.ndarray], list[float], list[bool]]:
        text = encode(texts)
        masks, scores = lifted_answers(features, xyz, text, behind, min_cosine, component_radius)
        rolled_text = np.roll(text, -1, axis=0)
        rolled, _ = lifted_answers(features, xyz, rolled_text, behind, min_cosine, component_radius)
        sensitivities = [
            1.0 - mask_iou(m, r, empty=1.0) if len(texts) > 1 else 0.0
            for m, r in zip(masks, rolled, strict=True)
        ]
        said = [not m.any() or sc < threshold for m, sc in zip(masks, scores, strict=True)]
        return masks, sensitivities, said

    return answer


def no_match_threshold(scores: list[float], absent: list[bool]) -> float:
    """The threshold t for "no match when score < t" with the best no-match F1 on these queries
    (positives: `absent`); candidates midway between sorted scores; the lowest best one on ties."""
    s, a = np.asarray(scores, np.float64), np.asarray(absent, bool)
    order = np.unique(s)
    candidates = [order[0] - 1e-6, *((order[1:] + order[:-1]) / 2), order[-1] + 1e-6]
    best, best_f1 = candidates[0], -1.0
    for t in candidates:
        said = s < t
        hits = (said & a).sum()
        f1 = 2 * hits / (said.sum() + a.sum()) if said.sum() + a.sum() else 0.0
        if f1 > best_f1 + 1e-12:
            best, best_f1 = float(t), f1
    return best
