"""The ScanNet benchmark's own ground truth, from a scan's annotation files, as its export for evaluation
computes it (export_train_mesh_for_evaluation): every vertex of `<scene>_vh_clean_2.ply` takes the object
whose segments (`<scene>_vh_clean_2.0.010000.segs.json`) the aggregation (`<scene>.aggregation.json`)
groups, instance id = objectId + 1, label = its raw category name through ScanNet's label table (nyu40
ids by default); vertices in no object, or whose name the table does not map, are 0.

Also ScanRefer's frame: `<scene>.txt`'s `axisAlignment` (a row-major 4x4), in which ScanRefer's boxes live.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from liftgs.schemas.scannet_labels import LabelMap

SEGS_SUFFIX = "_vh_clean_2.0.010000.segs.json"
AGGREGATION_SUFFIX = ".aggregation.json"


class ScanNetGtError(ValueError):
    """Annotation files that are missing or malformed; the message names the file."""


def _json(path: Path, keys: tuple[str, ...]) -> dict:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ScanNetGtError(f"{path}: cannot read: {exc}") from None
    if not isinstance(data, dict) or any(k not in data for k in keys):
        raise ScanNetGtError(f"{path}: expected a JSON object with {list(keys)}")
    return data


def scene_objects(scan_dir: Path) -> tuple[np.ndarray, dict[int, str]]:
    """(instance [V] int64 per mesh vertex: objectId + 1, 0 = in no object; {instance: raw category name})
    from the scan folder `scan_dir` (<scene>/)'s segs.json and aggregation.json."""
    scene = scan_dir.name
    segs = _json(scan_dir / f"{scene}{SEGS_SUFFIX}", ("segIndices",))
    aggregation = _json(scan_dir / f"{scene}{AGGREGATION_SUFFIX}", ("segGroups",))
    seg_of_vertex = np.asarray(segs["segIndices"], np.int64)
    instance = np.zeros(len(seg_of_vertex), np.int64)
    names = {}
    for group in aggregation["segGroups"]:
        try:
            key, name, segments = int(group["objectId"]) + 1, str(group["label"]), group["segments"]
        except (KeyError, TypeError, ValueError):
            raise ScanNetGtError(
                f"{scan_dir / (scene + AGGREGATION_SUFFIX)}: a segGroup without objectId/label/segments"
            ) from None
        instance[np.isin(seg_of_vertex, np.asarray(segments, np.int64))] = key
        names[key] = name
    return instance, names


def scene_gt(scan_dir: Path, label_map: LabelMap) -> np.ndarray:
    """[V] int64 label * 1000 + instance per mesh vertex of the scan folder `scan_dir` (<scene>/); 0 for
    vertices in no object or in one whose category the table does not map."""
    instance, names = scene_objects(scan_dir)
    labels = np.array(
        [0, *(label_map.by_name.get(names.get(k, ""), 0) for k in range(1, instance.max() + 1))]
    )
    label = labels[instance]
    return np.where(label > 0, label * 1000 + instance, 0)


def axis_alignment(scan_dir: Path) -> np.ndarray | None:
    """[4,4] float64 from `<scene>.txt`'s "axisAlignment = m00 m01 ... m33" line, None without the file."""
    path = scan_dir / f"{scan_dir.name}.txt"
    if not path.is_file():
        return None
    for line in path.read_text().splitlines():
        key, _, value = line.partition("=")
        if key.strip() == "axisAlignment":
            try:
                matrix = np.array([float(v) for v in value.split()], np.float64)
            except ValueError:
                matrix = np.zeros(0)
            if matrix.size != 16:
                raise ScanNetGtError(f"{path}: axisAlignment must be 16 numbers (a row-major 4x4)")
            return matrix.reshape(4, 4)
    return None
