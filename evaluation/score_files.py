"""Scoring prediction files of any method: instance masks against the ScanNet benchmark's ground-truth
files, as its evaluate_semantic_instance.py does (`liftgs-eval --task instseg --pred DIR --gt DIR`), and
ScanRefer-format boxes against the annotated objects (`liftgs-eval --task refer --pred FILE --refer
SCANREFER.json --gt scans/`).

GT: `GT_DIR/<scene>.txt`, one integer per mesh vertex, label id * 1000 + instance id (0: unannotated), as
the benchmark's export writes it; or GT_DIR is ScanNet's scans/ folder and each scene's GT is computed
from its annotation files (evaluation.scannet_gt, needs the label table). Predictions:
`PRED_DIR/<scene>.txt` in the benchmark's text format (evaluation.scannet_format.read_predictions), masks
over the same vertices. As in the official script, the scenes are those with a prediction file, and each
needs its ground truth.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from liftgs.evaluation.grounding import GroundingResult, box_iou, grounding_accuracy, points_box
from liftgs.evaluation.instance_ap import average_precision, summarize
from liftgs.evaluation.run import Expression, load_expressions, scanrefer_class_of_nyu40, scanrefer_multiple
from liftgs.evaluation.scannet_format import (
    PredictionFileError,
    find_mesh,
    read_mesh_vertices,
    read_predictions,
)
from liftgs.evaluation.scannet_gt import (
    AGGREGATION_SUFFIX,
    ScanNetGtError,
    axis_alignment,
    scene_gt,
    scene_objects,
)
from liftgs.schemas.scannet_labels import LabelMap


def read_gt_file(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(gt_instance [V] int64, 0 = none; gt_label [V] int64) from a benchmark GT file."""
    try:
        values = np.loadtxt(path, dtype=np.int64, ndmin=1)
    except (OSError, ValueError) as exc:
        raise PredictionFileError(
            f"{path}: expected one integer (label * 1000 + instance) per line: {exc}"
        ) from None
    return split_gt(values)


def split_gt(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """[V] label * 1000 + instance -> (gt_instance [V], the value itself as the instance key, 0 = none;
    gt_label [V])."""
    return np.where(values > 0, values, 0), values // 1000


def _scene_gt(gt_dir: Path, scene: str, label_map: LabelMap | None) -> tuple[np.ndarray, np.ndarray]:
    if (gt_dir / f"{scene}.txt").is_file():
        return read_gt_file(gt_dir / f"{scene}.txt")
    if (gt_dir / scene / f"{scene}{AGGREGATION_SUFFIX}").is_file():
        if label_map is None:
            raise PredictionFileError(
                f"{gt_dir / scene}: ground truth from ScanNet's annotation files needs the label table "
                "(--label-map scannetv2-labels.combined.tsv)"
            )
        return split_gt(scene_gt(gt_dir / scene, label_map))
    raise PredictionFileError(
        f"{gt_dir}: no ground truth for {scene} (expected {scene}.txt, or "
        f"{scene}/{scene}{AGGREGATION_SUFFIX} with its segs.json in a ScanNet scans/ folder)"
    )


def score_instseg_files(
    pred_dir: Path, gt_dir: Path, classes: dict[int, str], label_map: LabelMap | None = None
) -> dict:
    """AP per class of `classes` ({label id: name}; every other label is void) over the scenes with a
    prediction file in `pred_dir`."""
    pred_files = sorted(Path(pred_dir).glob("*.txt"))
    if not pred_files:
        raise PredictionFileError(f"{pred_dir}: no prediction files <scene>.txt")
    per_scene = []
    for pred_path in pred_files:
        gt_instance, gt_label = _scene_gt(Path(gt_dir), pred_path.stem, label_map)
        predictions = read_predictions(pred_path, num_points=len(gt_instance))
        per_scene.append((gt_instance, gt_label, predictions))
    ids = sorted(classes)
    result = summarize(average_precision(per_scene, ids), [classes[i] for i in ids])
    return {"scenes": [p.stem for p in pred_files], **result}


def _predicted_box(row: dict, where: str) -> np.ndarray:
    """[2,3] (min, max) from a prediction's "bbox": ScanRefer's 8 corners [[x,y,z] x 8], or [min, max]."""
    try:
        corners = np.asarray(row["bbox"], np.float64).reshape(-1, 3)
    except (KeyError, TypeError, ValueError):
        raise PredictionFileError(f"{where}: expected a 'bbox' of 8 corners [[x, y, z], ...]") from None
    if len(corners) not in (2, 8):
        raise PredictionFileError(f"{where}: 'bbox' has {len(corners)} points, expected 8 corners")
    return np.stack([corners.min(0), corners.max(0)])


def score_refer_files(
    pred_path: Path, refer_path: Path, scans_dir: Path, label_map: LabelMap | None = None
) -> dict:
    """ScanRefer's Acc@0.25 / Acc@0.5, overall / unique / multiple, of predicted boxes (a JSON list of
    {scene_id, object_id, ann_id, bbox}) for the expressions of `refer_path`. The target box is its
    object's mesh vertices (aggregation.json) in the scene's axis-aligned frame (<scene>.txt), as
    ScanRefer's; an expression without a prediction scores IoU 0 and is counted in "missing"."""
    try:
        rows = json.loads(Path(pred_path).read_text())
        predicted = {(str(r["scene_id"]), int(r["object_id"]), str(r.get("ann_id", ""))): r for r in rows}
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise PredictionFileError(
            f"{pred_path}: expected a JSON list of {{scene_id, object_id, ann_id, bbox}} (ScanRefer's): {exc}"
        ) from None
    by_scene: dict[str, list[Expression]] = defaultdict(list)
    for e in load_expressions(Path(refer_path)):
        by_scene[e.scene].append(e)
    results, missing = [], 0
    for scene, expressions in sorted(by_scene.items()):
        scan = Path(scans_dir) / scene
        instance, _ = scene_objects(scan)
        vertices = read_mesh_vertices(find_mesh(Path(scans_dir), scene))
        if len(vertices) != len(instance):
            raise ScanNetGtError(f"{scan}: {len(vertices)} mesh vertices but {len(instance)} in segs.json")
        alignment = axis_alignment(scan)
        if alignment is not None:
            vertices = vertices @ alignment[:3, :3].T + alignment[:3, 3]
        multiple = scanrefer_multiple(expressions, _class_by_name(label_map))
        for e in expressions:
            target = instance == e.object_id + 1
            if not target.any():
                raise ScanNetGtError(f"{scan}: object_id {e.object_id} has no vertices (aggregation.json)")
            row = predicted.get((e.scene, e.object_id, e.ann_id))
            if row is None:
                missing += 1
                iou = 0.0
            else:
                box = _predicted_box(row, f"{pred_path} ({e.scene}, {e.object_id}, {e.ann_id})")
                iou = box_iou(box, points_box(vertices[target]))
            results.append(GroundingResult(iou, multiple[e.object_id]))
    return {"scenes": sorted(by_scene), "missing": missing, **grounding_accuracy(results)}


def _class_by_name(label_map: LabelMap | None):
    """ScanRefer's class of an expression from its object_name (through the label table when given)."""

    def class_of(e: Expression) -> str:
        if label_map is None:
            return e.object_name.replace("_", " ")
        return scanrefer_class_of_nyu40(label_map.by_name.get(e.object_name.replace("_", " "), 0))

    return class_of
