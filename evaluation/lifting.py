"""Training-free lifting: the baseline a learned model must beat on the same pseudo-labels (the learning
benchmark's baseline (b); ConceptFusion / OpenMask3D-style feature lifting).

Each fused point takes the mean of the (unit) CLIP features of the segments it projects into, over the
labeled frames that see it: fusion's visibility rule (`schemas.frame.points_agreeing_with_depth`: in front
of the camera, inside the depth map, its depth within `DEPTH_TOLERANCE` of the measured one), then the
nearest pixel of the frame's Semantics map. A text query takes the points whose feature is closer to its
text than to any other query of the scene (each point goes to its nearest query), cleaned as the model's
answers are (the largest piece within `COMPONENT_RADIUS`). No training; the same labels, text tower and
cleanup as the model, so the difference is what 3D learning adds.
"""

from __future__ import annotations

import numpy as np

from evaluation.zero_shot import ZeroShotResult, mask_iou, one_mask_results
from inference.cleanup import COMPONENT_RADIUS, largest_component
from schemas.frame import points_agreeing_with_depth
from schemas.reader import SceneReader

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
    features: np.ndarray, xyz: np.ndarray, text: np.ndarray, component_radius: float = COMPONENT_RADIUS
) -> list[np.ndarray]:
    """features [N,F] (lift_features), xyz [N,3], text [Q,F] unit query embeddings -> Q masks [N] bool:
    the points nearest (cosine) to each query among the Q, largest piece kept."""
    scores = features @ np.asarray(text, np.float32).T  # [N,Q]
    nearest = scores.argmax(axis=1)
    felt = np.linalg.norm(features, axis=1) > 0
    return [
        largest_component(xyz, felt & (nearest == q), component_radius, scores[:, q])
        for q in range(len(text))
    ]


def lifting_queries(
    features: np.ndarray,
    xyz: np.ndarray,
    text: np.ndarray,
    gt_instance: np.ndarray,
    instance_ids: list[int],
    component_radius: float = COMPONENT_RADIUS,
) -> list[ZeroShotResult]:
    """Each query [Q,F] against its object (instance id in gt_instance [N]), scored as
    evaluation.zero_shot scores the model: mask IoU, best-slot IoU (the one mask: the same), text
    sensitivity (1 - IoU with the mask the same query gets when the scene's queries are rotated by one),
    box IoU."""
    masks = lifted_masks(features, xyz, text, component_radius)
    rolled = lifted_masks(features, xyz, np.roll(text, -1, axis=0), component_radius)
    sensitivities = [
        1.0 - mask_iou(m, r, empty=1.0) if len(text) > 1 else 0.0 for m, r in zip(masks, rolled, strict=True)
    ]
    return one_mask_results(xyz, masks, gt_instance, instance_ids, sensitivities)
