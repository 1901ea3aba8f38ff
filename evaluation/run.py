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
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from liftgs.evaluation.grounding import GroundingResult, box_iou, points_box
from liftgs.evaluation.instance_ap import InstancePrediction
from liftgs.inference.cleanup import COMPONENT_RADIUS, largest_component
from liftgs.inference.query import (
    clean_answers,
    decode_queries,
    embed_queries,
    encode_cloud,
    run_model,
    select_masks,
)
from liftgs.schemas.categories import SCANNET20
from liftgs.schemas.reader import Chunk, SceneReader
from liftgs.schemas.scannet_labels import LabelMap
from liftgs.schemas.text_tower import ClipTextTower
from liftgs.trainer.model.decoder import Prediction
from liftgs.trainer.model.lift_gs import LiftGS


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
    prediction: Prediction,
    classes: list[int],
    threshold: float = 0.5,
    xyz: np.ndarray | None = None,
    component_radius: float = COMPONENT_RADIUS,
) -> list[InstancePrediction]:
    """masks [m,N] logits and correspondence [m, Q+1] over the Q class tokens -> one prediction per mask
    with at least one point: class = the best class token, score = its probability x mean mask
    probability over the mask's points. Given the cloud's points xyz [N,3], each mask is first cut to its
    largest connected piece by probability mass (inference.cleanup)."""
    probs = prediction.correspondence.float().softmax(-1)[:, : len(classes)]
    point_probs = prediction.masks.float().sigmoid().cpu().numpy()
    out = []
    for m in range(len(probs)):
        mask = point_probs[m] > threshold
        if xyz is not None:
            mask = largest_component(xyz, mask, component_radius, point_probs[m])
        if not mask.any():
            continue
        c = int(probs[m].argmax())
        score = float(probs[m, c] * point_probs[m][mask].mean())
        out.append(InstancePrediction(mask, classes[c], score))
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
    return instance_predictions(
        output.predictions[-1], classes, xyz=cloud.xyz, component_radius=component_radius
    )


@dataclass(frozen=True)
class Expression:
    scene: str
    object_id: int
    description: str
    object_name: str = ""  # ScanRefer's raw category name ("office_chair"), when the file has it
    ann_id: str = ""  # ScanRefer's annotation id of the description, when the file has it


def load_expressions(path: Path) -> list[Expression]:
    """ScanRefer-style JSON: a list of {"scene_id", "object_id", "description", "object_name"?, ...}."""
    try:
        rows = json.loads(Path(path).read_text())
        return [
            Expression(
                str(r["scene_id"]),
                int(r["object_id"]),
                str(r["description"]),
                str(r.get("object_name", "")),
                str(r.get("ann_id", "")),
            )
            for r in rows
        ]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise EvalDataError(
            f"{path}: expected a JSON list of {{scene_id, object_id, description}} (ScanRefer style): {exc}"
        ) from None


SCANREFER_OTHERS = "others"


def scanrefer_class_of_nyu40(nyu40_id: int) -> str:
    """ScanRefer's class of a nyu40 id: a ScanNet20 class name, "others" for otherfurniture and the rest."""
    name = SCANNET20.get(nyu40_id)
    return name if name and name != "otherfurniture" else SCANREFER_OTHERS


def scanrefer_class(cloud: Chunk, labels: LabelMap | None, nyu40: bool) -> Callable[[Expression], str]:
    """ScanRefer's class of an expression's object: its 17 ScanNet20 classes (otherfurniture counts as
    "others"), from the expression's object_name through ScanNet's label table when given, else from the
    object's label in the store (nyu40 ids when the store was fused with --label-map; other label ids are
    classes of their own)."""

    def class_of(e: Expression) -> str:
        if labels is not None and e.object_name:
            return scanrefer_class_of_nyu40(labels.by_name.get(e.object_name.replace("_", " "), 0))
        points = cloud.gt_label[cloud.gt_instance == e.object_id]
        label = int(np.bincount(points).argmax()) if len(points) else 0
        return scanrefer_class_of_nyu40(label) if nyu40 else str(label)

    return class_of


def scanrefer_multiple(
    expressions: list[Expression], class_of: Callable[[Expression], str]
) -> dict[int, bool]:
    """ScanRefer's unique/multiple split of one scene: an object is "multiple" when another object of its
    class (`class_of`) is described in the scene too; only described objects count."""
    objects: dict[str, set[int]] = defaultdict(set)
    for e in expressions:
        objects[class_of(e)].add(e.object_id)
    return {e.object_id: len(objects[class_of(e)]) > 1 for e in expressions}


def ground_expressions(
    model: LiftGS,
    clip: ClipTextTower,
    cloud: Chunk,
    expressions: list[Expression],
    multiple: dict[int, bool] | None = None,
    group: int = 8,
    component_radius: float = COMPONENT_RADIUS,
    alignment: np.ndarray | None = None,
) -> list[GroundingResult]:
    """Box IoU of each expression's chosen mask with its target, boxes taken in the frame `alignment`
    ([4,4], ScanRefer's axis-aligned frame; None: the scan's frame), and its unique/multiple split
    (`multiple`, by object id; default: scanrefer_multiple over the store's labels)."""
    if multiple is None:
        multiple = scanrefer_multiple(expressions, scanrefer_class(cloud, None, nyu40=False))
    results = []
    xyz = cloud.xyz if alignment is None else cloud.xyz @ alignment[:3, :3].T + alignment[:3, 3]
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
            iou = box_iou(points_box(xyz[answer.mask]), points_box(xyz[target])) if answer.mask.any() else 0.0
            results.append(GroundingResult(iou, multiple[e.object_id]))
    return results
