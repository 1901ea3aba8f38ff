"""Category tables ({label id: name}) for the ground-truth label ids the points part carries: from a JSON
file, from the ScanNet benchmark's own `scannet200_constants.py` (read, never run), or discovered in a
synthetic scan's liftgs_gt.json next to the scene's source path."""

from __future__ import annotations

import ast
import json
from pathlib import Path

from liftgs.schemas.store import Store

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


# The ScanNet200 benchmark's files (ScanNet's BenchmarkScripts/ScanNet200/, which users have with the
# dataset's code): the class ids and names, the non-object ids its instance task leaves out, and beside
# it the head / common / tail split of the names (the paper's Table 2).
SCANNET200_IDS, SCANNET200_NAMES, SCANNET200_NON_OBJECTS = (
    "VALID_CLASS_IDS_200",
    "CLASS_LABELS_200",
    "VALID_PANOPTIC_IDS",
)
SCANNET200_SPLITS_FILE = "scannet200_splits.py"
SCANNET200_SPLITS = {"head": "HEAD_CATS_SCANNET_200", "common": "COMMON_CATS_SCANNET_200",
                     "tail": "TAIL_CATS_SCANNET_200"}  # fmt: skip
SCANNET200_LABEL_COLUMN = "id"  # its ids are the label table's raw category ids


def is_benchmark_constants(path: str | Path) -> bool:
    """Whether a --categories file is one of the benchmark's Python constant files."""
    return Path(path).suffix == ".py"


def _python_literals(
    path: Path, names: tuple[str, ...], expected: str, optional: tuple[str, ...] = ()
) -> dict[str, object]:
    """The literal values assigned to `names` (and `optional`, when there) at the top level of a Python
    file, parsed with `ast` and `ast.literal_eval` (the file is never imported or executed: it is as
    untrusted as any other input). `expected` says which file it should be, for the error."""
    try:
        tree = ast.parse(path.read_text(), filename=str(path))
    except (OSError, SyntaxError, ValueError) as exc:
        raise CategoryError(f"{path}: cannot read it as {expected}: {exc}") from None
    found: dict[str, object] = {}
    for node in tree.body:
        if isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
            name = node.targets[0].id
            if name in names or name in optional:
                try:
                    found[name] = ast.literal_eval(node.value)
                except ValueError:
                    raise CategoryError(f"{path}: {name} is not a literal (a tuple or list)") from None
    missing = [n for n in names if n not in found]
    if missing:
        raise CategoryError(
            f"{path}: expected {expected} with {', '.join(names)}; missing {', '.join(missing)}"
        )
    return found


def _scannet200_categories(path: Path) -> dict[int, str]:
    """{raw category id: name} of the ScanNet200 instance classes: VALID_CLASS_IDS_200 with
    CLASS_LABELS_200, less the non-object ids (VALID_PANOPTIC_IDS: wall, floor) the instance task skips."""
    values = _python_literals(
        path,
        (SCANNET200_IDS, SCANNET200_NAMES),
        "the ScanNet200 benchmark's constants (BenchmarkScripts/ScanNet200/scannet200_constants.py)",
        optional=(SCANNET200_NON_OBJECTS,),
    )
    ids, names = values[SCANNET200_IDS], values[SCANNET200_NAMES]
    skip = values.get(SCANNET200_NON_OBJECTS, ())
    if not all(isinstance(v, tuple | list) for v in (ids, names, skip)) or len(ids) != len(names):  # type: ignore[arg-type]
        raise CategoryError(
            f"{path}: {SCANNET200_IDS} and {SCANNET200_NAMES} must be sequences of one length, "
            f"{SCANNET200_NON_OBJECTS} a sequence"
        )
    try:
        non_objects = {int(i) for i in skip}  # type: ignore[attr-defined]
        return {int(i): str(n) for i, n in zip(ids, names, strict=True) if int(i) not in non_objects}  # type: ignore[call-overload]
    except (TypeError, ValueError):
        raise CategoryError(f"{path}: {SCANNET200_IDS} must hold integers") from None


def load_categories(path: str | Path) -> dict[int, str]:
    """{label id: name} from {"3": "cabinet", ...}, a table with a "categories" object (liftgs_gt.json), or
    the ScanNet200 benchmark's scannet200_constants.py (its ids are raw category ids: see
    `label_column_for`)."""
    if is_benchmark_constants(path):
        return _scannet200_categories(Path(path))
    try:
        data = json.loads(Path(path).read_text())
        table = data.get("categories", data)
        return {int(k): str(v) for k, v in table.items()}
    except (OSError, ValueError, AttributeError) as exc:
        raise CategoryError(f"{path}: expected a JSON object {{label id: category name}}: {exc}") from None


def load_class_splits(path: str | Path) -> dict[str, list[str]]:
    """A categories file's optional "splits" ({"head": [names], "common": [...], ...}), {} without; for the
    benchmark's scannet200_constants.py, the head / common / tail lists of scannet200_splits.py beside it."""
    if is_benchmark_constants(path):
        splits_file = Path(path).with_name(SCANNET200_SPLITS_FILE)
        if not splits_file.is_file():
            return {}
        found = _python_literals(
            splits_file,
            tuple(SCANNET200_SPLITS.values()),
            "the ScanNet200 benchmark's split (BenchmarkScripts/ScanNet200/scannet200_splits.py)",
        )
        return {split: [str(n) for n in found[name]] for split, name in SCANNET200_SPLITS.items()}  # type: ignore[attr-defined]
    try:
        splits = json.loads(Path(path).read_text()).get("splits", {})
        return {str(k): [str(n) for n in v] for k, v in splits.items()}
    except (OSError, ValueError, AttributeError, TypeError) as exc:
        raise CategoryError(
            f'{path}: expected "splits" to map split names to lists of class names: {exc}'
        ) from None


def label_column_for(path: str | Path | None) -> str | None:
    """The label table column a categories file's ids are in: "id" (raw ids) for the ScanNet200 constants,
    None (the caller's default, nyu40id) otherwise."""
    return SCANNET200_LABEL_COLUMN if path and is_benchmark_constants(path) else None


def class_set_name(path: str | Path | None) -> str | None:
    """The benchmark a categories file is ("ScanNet200" for its constants file), None for any other."""
    return "ScanNet200" if path and is_benchmark_constants(path) else None


def find_categories(store: Store, scenes: list[str], path: str | Path | None = None) -> dict[int, str]:
    """The table at `path`, else the first scene's scan liftgs_gt.json; a clear error when neither exists."""
    if path:
        return load_categories(path)
    for name in scenes:
        gt = Path(store.scene(name).attrs.get("source_path", "")) / GT_TABLE
        if gt.is_file():
            return load_categories(gt)
    raise CategoryError("no categories file given and no scene's scan has a liftgs_gt.json to read them from")
