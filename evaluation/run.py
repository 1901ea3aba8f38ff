"""Evaluating a trained model on a store's scenes with ground truth (the points part's gt_instance /
gt_label, from the scans' instance and label images).

- Open-vocabulary instance segmentation: the class names are the text queries (pooled CLIP embeddings,
  one forward per scene with every class as a token); each of the model's masks takes the class its
  correspondence prefers, scored by that probability times the mask's mean point probability.
- Referential grounding: ScanRefer-style expressions, up to `group` per forward as separate tokens; each
  takes the mask with the highest correspondence and is scored by box IoU against its target object.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from evaluation.grounding import GroundingResult, box_iou, points_box
from evaluation.instance_ap import InstancePrediction
from inference.cleanup import COMPONENT_RADIUS, largest_component
from inference.query import (
    clean_answers,
    decode_queries,
    embed_queries,
    encode_cloud,
    run_model,
    select_masks,
)
from schemas.reader import Chunk, SceneReader
from trainer.model.decoder import Prediction
from trainer.model.lift_gs import LiftGS
from trainer.text_tower import ClipTextTower


class EvalDataError(ValueError):
    """Missing or malformed ground truth / label files."""


def scene_cloud(scene: SceneReader) -> Chunk:
    """The whole-scene chunk with its ground truth; a clear error when there is none."""
    if not scene.has("points"):
        raise EvalDataError(f"scene {scene.name}: no points part (run liftgs-fuse)")
    cloud = scene.chunk(0)
    if cloud.gt_instance is None or cloud.gt_label is None:
        raise EvalDataError(
            f"scene {scene.name}: the points part has no gt_instance/gt_label (the scan had no instance and "
            "label images)"
        )
    return cloud


def instance_predictions(
    prediction: Prediction, classes: list[int], threshold: float = 0.5
) -> list[InstancePrediction]:
    """masks [m,N] logits and correspondence [m, Q+1] over the Q class tokens -> one prediction per mask
    with at least one point: class = the best class token, score = its probability x mean mask
    probability over the mask's points."""
    probs = prediction.correspondence.float().softmax(-1)[:, : len(classes)]
    point_probs = prediction.masks.float().sigmoid()
    out = []
    for m in range(len(probs)):
        mask = point_probs[m] > threshold
        if not mask.any():
            continue
        c = int(probs[m].argmax())
        score = float(probs[m, c] * point_probs[m][mask].mean())
        out.append(InstancePrediction(mask.cpu().numpy(), classes[c], score))
    return out


def predict_instances(
    model: LiftGS,
    clip: ClipTextTower,
    cloud: Chunk,
    classes: list[int],
    names: dict[int, str],
    component_radius: float = COMPONENT_RADIUS,
) -> list[InstancePrediction]:
    """Instance predictions over the cloud's points, each mask cut to its largest connected piece."""
    text = embed_queries(clip, [names[c] for c in classes])
    output = run_model(model, cloud.xyz, cloud.rgb, text)
    return [
        replace(p, mask=largest_component(cloud.xyz, p.mask, component_radius))
        for p in instance_predictions(output.predictions[-1], classes)
    ]


@dataclass(frozen=True)
class Expression:
    scene: str
    object_id: int
    description: str


def load_expressions(path: Path) -> list[Expression]:
    """ScanRefer-style JSON: a list of {"scene_id", "object_id", "description", ...}."""
    try:
        rows = json.loads(Path(path).read_text())
        return [Expression(str(r["scene_id"]), int(r["object_id"]), str(r["description"])) for r in rows]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise EvalDataError(
            f"{path}: expected a JSON list of {{scene_id, object_id, description}} (ScanRefer style): {exc}"
        ) from None


def ground_expressions(
    model: LiftGS,
    clip: ClipTextTower,
    cloud: Chunk,
    expressions: list[Expression],
    group: int = 8,
    component_radius: float = COMPONENT_RADIUS,
) -> list[GroundingResult]:
    """Box IoU of each expression's chosen mask with its target, and whether the target's category repeats
    in the scene."""
    results = []
    instances = [i for i in np.unique(cloud.gt_instance) if i > 0]
    label_of = {int(i): int(np.bincount(cloud.gt_label[cloud.gt_instance == i]).argmax()) for i in instances}
    encoded = encode_cloud(model, cloud.xyz, cloud.rgb)  # once per scene; each group only decodes
    for start in range(0, len(expressions), group):
        batch = expressions[start : start + group]
        text = embed_queries(clip, [e.description for e in batch])
        answers = select_masks(decode_queries(model, encoded, text).predictions[-1], text.spans)
        answers = clean_answers(answers, cloud.xyz, component_radius)
        for e, answer in zip(batch, answers, strict=True):
            target = cloud.gt_instance == e.object_id
            if not target.any():
                raise EvalDataError(f"scene {e.scene}: object_id {e.object_id} has no points in the store")
            iou = (
                box_iou(points_box(cloud.xyz[answer.mask]), points_box(cloud.xyz[target]))
                if answer.mask.any()
                else 0.0
            )
            same = sum(1 for lab in label_of.values() if lab == label_of[e.object_id])
            results.append(GroundingResult(iou, same > 1))
    return results
