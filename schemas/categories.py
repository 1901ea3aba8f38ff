"""Category tables ({label id: name}) for the ground-truth label ids the points part carries: from a JSON
file, or discovered in a synthetic scan's liftgs_gt.json next to the scene's source path."""

from __future__ import annotations

import json
from pathlib import Path

from schemas.store import Store

GT_TABLE = "liftgs_gt.json"  # written by liftgs-synth
ROOM_SURFACES = ("wall", "floor", "ceiling")  # not object instances: no instance queries or AP by default
# The ScanNet benchmark's instance classes (ScanNet20: its 18 instance classes, by nyu40 id); every other
# label is void in its evaluate_semantic_instance.py.
SCANNET20: dict[int, str] = {
    3: "cabinet",
    4: "bed",
    5: "chair",
    6: "sofa",
    7: "table",
    8: "door",
    9: "window",
    10: "bookshelf",
    11: "picture",
    12: "counter",
    14: "desk",
    16: "curtain",
    24: "refrigerator",
    28: "shower curtain",
    33: "toilet",
    34: "sink",
    36: "bathtub",
    39: "otherfurniture",
}


class CategoryError(ValueError):
    """No usable category table."""


def load_categories(path: str | Path) -> dict[int, str]:
    """{label id: name} from {"3": "cabinet", ...} or a table with a "categories" object (liftgs_gt.json)."""
    try:
        data = json.loads(Path(path).read_text())
        table = data.get("categories", data)
        return {int(k): str(v) for k, v in table.items()}
    except (OSError, ValueError, AttributeError) as exc:
        raise CategoryError(f"{path}: expected a JSON object {{label id: category name}}: {exc}") from None


def load_class_splits(path: str | Path) -> dict[str, list[str]]:
    """A categories file's optional "splits" ({"head": [names], "common": [...], ...}), {} without."""
    try:
        splits = json.loads(Path(path).read_text()).get("splits", {})
        return {str(k): [str(n) for n in v] for k, v in splits.items()}
    except (OSError, ValueError, AttributeError, TypeError) as exc:
        raise CategoryError(
            f'{path}: expected "splits" to map split names to lists of class names: {exc}'
        ) from None


def find_categories(store: Store, scenes: list[str], path: str | Path | None = None) -> dict[int, str]:
    """The table at `path`, else the first scene's scan liftgs_gt.json; a clear error when neither exists."""
    if path:
        return load_categories(path)
    for name in scenes:
        gt = Path(store.scene(name).attrs.get("source_path", "")) / GT_TABLE
        if gt.is_file():
            return load_categories(gt)
    raise CategoryError("no categories file given and no scene's scan has a liftgs_gt.json to read them from")
