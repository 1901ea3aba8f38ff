"""Which classes an instance-segmentation report scores and what it calls them: the benchmark's ScanNet20
when the store's labels were mapped to nyu40 ids, a categories file (ScanNet200's constants, or any
{label id: name} table), a --classes subset; and whether the store's labels fit the file's ids."""

from __future__ import annotations

from liftgs.evaluation.instance_ap import summarize_splits
from liftgs.evaluation.run import EvalDataError
from liftgs.schemas.categories import (
    ROOM_SURFACES,
    SCANNET20,
    class_set_name,
    label_column_for,
    load_class_splits,
)
from liftgs.schemas.store import Store


def benchmark_categories(store: Store, scenes: list[str]) -> dict[int, str] | None:
    """ScanNet20's classes when the scenes' labels were mapped to nyu40 ids (liftgs-fuse --label-map),
    as the benchmark scores them; None otherwise."""
    return SCANNET20 if {fused_label_column(store, name) for name in scenes} == {"nyu40id"} else None


def fused_label_column(store: Store, scene: str) -> str | None:
    """The label-table column fusion mapped the scene's gt_label to (liftgs-fuse --label-column), None
    when its labels were not mapped."""
    label_map = store.scene(scene).points_provenance().label_map
    return None if label_map is None else label_map.column


def check_label_column(store: Store, scenes: list[str], categories: str | None) -> None:
    """A class file whose ids live in one label-table column (ScanNet200's: raw ids) needs points whose
    gt_label fusion mapped to that column (liftgs-fuse --label-map ... --label-column id)."""
    wanted = label_column_for(categories)
    if wanted is None:
        return
    wrong = [name for name in scenes if fused_label_column(store, name) != wanted]
    if wrong:
        raise EvalDataError(
            f"{categories}: its class ids are the label table's {wanted!r} column, but the points of "
            f"{', '.join(wrong[:5])} were not fused with it; fuse again with --label-map "
            f"scannetv2-labels.combined.tsv --label-column {wanted} --overwrite"
        )


def class_ids(table: dict[int, str], classes: list[str] | None) -> list[int]:
    """The label ids to score: the named classes, or every category but the room surfaces."""
    if not classes:
        return sorted(k for k, v in table.items() if v not in ROOM_SURFACES)
    by_name = {v: k for k, v in table.items()}
    unknown = [c for c in classes if c not in by_name]
    if unknown:
        raise EvalDataError(f"unknown classes {unknown}; known: {sorted(by_name)}")
    return [by_name[c] for c in classes]


def class_set_label(table: dict[int, str], categories: str | None, classes: list[str] | None) -> str:
    """The name of the class set a model is scored on: "ScanNet20" (the benchmark's table, as labels
    mapped to nyu40 give it) or "ScanNet200" (the benchmark's constants file), unless `classes` picks a
    subset; any other set is the scored class names, comma-separated (not a benchmark's)."""
    if not classes:
        benchmark = class_set_name(categories) or ("ScanNet20" if table == SCANNET20 else None)
        if benchmark:
            return benchmark
    return ",".join(table[i] for i in class_ids(table, classes))


def split_means(summary: dict, categories: str | None, classes: list[str] | None) -> dict[str, dict]:
    """The means per split of the categories file (ScanNet200's head / common / tail), when it has splits
    and the whole class set was scored (not a --classes subset); {} otherwise."""
    splits = load_class_splits(categories) if categories and not classes else {}
    return summarize_splits(summary, splits) if splits else {}
