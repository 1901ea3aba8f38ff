"""Scoring prediction files of any method: instance masks against the ScanNet benchmark's ground-truth
files, as its evaluate_semantic_instance.py does (`liftgs-eval --task instseg --pred DIR --gt DIR`), and
ScanRefer-format boxes against the annotated objects (`liftgs-eval --task refer --pred FILE --refer
SCANREFER.json --gt scans/`); the evaluators that use these are evaluation.evaluators' Files* classes.

GT: `GT_DIR/<scene>.txt`, one integer per mesh vertex, label id * 1000 + instance id (0: unannotated), as
the benchmark's export writes it; or GT_DIR is ScanNet's scans/ folder and each scene's GT is computed
from its annotation files (evaluation.scannet_gt, needs the label table). Predictions:
`PRED_DIR/<scene>.txt` in the benchmark's text format (evaluation.scannet_format.read_predictions), masks
over the same vertices. As in the official script, the scenes are those with a prediction file, and each
needs its ground truth.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from liftgs.evaluation.run import Expression, scanrefer_class_of_nyu40
from liftgs.evaluation.scannet_format import (
    PredictionFileError,
)
from liftgs.evaluation.scannet_gt import (
    AGGREGATION_SUFFIX,
    scene_gt,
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


def scene_gt_values(gt_dir: Path, scene: str, label_map: LabelMap | None) -> tuple[np.ndarray, np.ndarray]:
    """(gt_instance, gt_label) [V] of a scene: GT_DIR/<scene>.txt, or its ScanNet annotation files."""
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


def predicted_box(row: dict, where: str) -> np.ndarray:
    """[2,3] (min, max) from a prediction's "bbox": ScanRefer's 8 corners [[x,y,z] x 8], or [min, max]."""
    try:
        corners = np.asarray(row["bbox"], np.float64).reshape(-1, 3)
    except (KeyError, TypeError, ValueError):
        raise PredictionFileError(f"{where}: expected a 'bbox' of 8 corners [[x, y, z], ...]") from None
    if len(corners) not in (2, 8):
        raise PredictionFileError(f"{where}: 'bbox' has {len(corners)} points, expected 8 corners")
    return np.stack([corners.min(0), corners.max(0)])


def read_box_predictions(pred_path: Path) -> dict[tuple[str, int, str], dict]:
    """A method's ScanRefer-format boxes (a JSON list of {scene_id, object_id, ann_id, bbox}) by
    (scene, object id, annotation id)."""
    try:
        rows = json.loads(Path(pred_path).read_text())
        return {(str(r["scene_id"]), int(r["object_id"]), str(r.get("ann_id", ""))): r for r in rows}
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise PredictionFileError(
            f"{pred_path}: expected a JSON list of {{scene_id, object_id, ann_id, bbox}} (ScanRefer's): {exc}"
        ) from None


def class_by_name(label_map: LabelMap | None):
    """ScanRefer's class of an expression from its object_name (through the label table when given)."""

    def class_of(e: Expression) -> str:
        if label_map is None:
            return e.object_name.replace("_", " ")
        return scanrefer_class_of_nyu40(label_map.by_name.get(e.object_name.replace("_", " "), 0))

    return class_of
