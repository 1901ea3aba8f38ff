"""Scoring prediction files of any method against the ScanNet benchmark's ground-truth files, as its
evaluate_semantic_instance.py does (`liftgs-eval --task instseg --pred DIR --gt DIR`).

GT: `GT_DIR/<scene>.txt`, one integer per mesh vertex, label id * 1000 + instance id (0: unannotated), as
the benchmark's export writes it; or GT_DIR is ScanNet's scans/ folder and each scene's GT is computed
from its annotation files (evaluation.scannet_gt, needs the label table). Predictions:
`PRED_DIR/<scene>.txt` in the benchmark's text format (evaluation.scannet_format.read_predictions), masks
over the same vertices. As in the official script, the scenes are those with a prediction file, and each
needs its ground truth.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from evaluation.instance_ap import average_precision, summarize
from evaluation.scannet_format import PredictionFileError, read_predictions
from evaluation.scannet_gt import AGGREGATION_SUFFIX, scene_gt
from schemas.scannet_labels import LabelMap


def read_gt_file(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(gt_instance [V] int64, 0 = none; gt_label [V] int64) from a benchmark GT file."""
    try:
        values = np.loadtxt(path, dtype=np.int64, ndmin=1)
    except (OSError, ValueError) as exc:
        raise PredictionFileError(
            f"{path}: expected one integer (label * 1000 + instance) per line: {exc}"
        ) from None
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
        values = scene_gt(gt_dir / scene, label_map)
        return np.where(values > 0, values, 0), values // 1000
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
