"""Scoring prediction files of any method against the ScanNet benchmark's ground-truth files, as its
evaluate_semantic_instance.py does (`liftgs-eval --task instseg --pred DIR --gt DIR`).

GT: `GT_DIR/<scene>.txt`, one integer per mesh vertex, label id * 1000 + instance id (0: unannotated), as
the benchmark's export writes it. Predictions: `PRED_DIR/<scene>.txt` in the benchmark's text format
(evaluation.scannet_format.read_predictions), masks over the same vertices.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from evaluation.instance_ap import average_precision, summarize
from evaluation.scannet_format import PredictionFileError, read_predictions


def read_gt_file(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(gt_instance [V] int64, 0 = none; gt_label [V] int64) from a benchmark GT file."""
    try:
        values = np.loadtxt(path, dtype=np.int64, ndmin=1)
    except (OSError, ValueError) as exc:
        raise PredictionFileError(
            f"{path}: expected one integer (label * 1000 + instance) per line: {exc}"
        ) from None
    return np.where(values > 0, values, 0), values // 1000


def score_instseg_files(pred_dir: Path, gt_dir: Path, classes: dict[int, str]) -> dict:
    """AP per class of `classes` ({label id: name}; every other label is void) over every scene of
    `gt_dir`; each scene needs its prediction file (the benchmark refuses a missing one too)."""
    gt_files = sorted(Path(gt_dir).glob("*.txt"))
    if not gt_files:
        raise PredictionFileError(f"{gt_dir}: no ground-truth files <scene>.txt")
    missing = [p.stem for p in gt_files if not (Path(pred_dir) / p.name).is_file()]
    if missing:
        raise PredictionFileError(
            f"{pred_dir}: no prediction file for {len(missing)} scene(s): {missing[:5]}"
        )
    per_scene = []
    for gt_path in gt_files:
        gt_instance, gt_label = read_gt_file(gt_path)
        predictions = read_predictions(Path(pred_dir) / gt_path.name, num_points=len(gt_instance))
        per_scene.append((gt_instance, gt_label, predictions))
    ids = sorted(classes)
    result = summarize(average_precision(per_scene, ids), [classes[i] for i in ids])
    return {"scenes": [p.stem for p in gt_files], **result}
