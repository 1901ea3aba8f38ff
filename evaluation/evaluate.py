"""What `liftgs-eval` computes, as functions: open-vocabulary instance AP over a store's scenes (with the
ScanNet benchmark's prediction files) and referential-grounding accuracy, from a run folder and a CLIP
bundle. Errors are ordinary exceptions (RunError, BundleError, StoreError, EvalDataError, CategoryError,
DeviceError, MeshError)."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Any

from liftgs.evaluation.grounding import grounding_accuracy
from liftgs.evaluation.instance_ap import average_precision, summarize, summarize_splits
from liftgs.evaluation.run import (
    EvalDataError,
    ground_expressions,
    load_expressions,
    predict_instances,
    scanrefer_class,
    scanrefer_multiple,
    scene_cloud,
)
from liftgs.evaluation.scannet_format import (
    find_mesh,
    point_for_vertex,
    read_mesh_vertices,
    write_predictions,
)
from liftgs.evaluation.scannet_gt import axis_alignment
from liftgs.evaluation.score_files import score_instseg_files, score_refer_files
from liftgs.inference.cleanup import COMPONENT_RADIUS
from liftgs.inference.query import check_store_voxels, load_model
from liftgs.schemas.categories import (
    ROOM_SURFACES,
    SCANNET20,
    class_set_name,
    find_categories,
    label_column_for,
    load_categories,
    load_class_splits,
)
from liftgs.schemas.scannet_labels import DEFAULT_COLUMN, read_label_map
from liftgs.schemas.store import Store
from liftgs.schemas.text_tower import ClipTextTower
from liftgs.trainer.devices import resolve_device


def evaluate_instseg(
    model,
    clip,
    store,
    scenes,
    categories,
    classes,
    out_dir: Path,
    meshes: Path | None = None,
    component_radius: float = COMPONENT_RADIUS,
) -> dict:
    """AP over the fused points' ground truth; predictions also written in the ScanNet benchmark's format,
    over mesh vertices when `meshes` holds the scenes' meshes (all found before the first scene runs)."""
    names = {c: categories[c] for c in classes}
    mesh_paths = {name: find_mesh(meshes, name) for name in scenes} if meshes else {}
    per_scene = []
    for name in scenes:
        cloud = scene_cloud(store.scene(name))
        vertex_points = None
        if name in mesh_paths:
            vertices = read_mesh_vertices(mesh_paths[name])
            vertex_points = point_for_vertex(cloud.xyz, vertices, source=str(mesh_paths[name]))
        predictions = predict_instances(model, clip, cloud, classes, names, component_radius)
        write_predictions(out_dir / "scannet_pred", name, predictions, vertex_points)
        per_scene.append((cloud.gt_instance, cloud.gt_label, predictions))
    result = summarize(average_precision(per_scene, classes), [names[c] for c in classes])
    result["scannet_pred"] = {
        "indexes": "mesh vertices" if meshes else "fused points",
        "meshes": {name: str(path) for name, path in mesh_paths.items()},
    }
    return result


def benchmark_categories(store: Store, scenes: list[str]) -> dict[int, str] | None:
    """ScanNet20's classes when the scenes' labels were mapped to nyu40 ids (liftgs-fuse --label-map),
    as the benchmark scores them; None otherwise."""
    return SCANNET20 if {_fused_label_column(store, name) for name in scenes} == {"nyu40id"} else None


def _fused_label_column(store: Store, scene: str) -> str | None:
    """The label-table column fusion mapped the scene's gt_label to (liftgs-fuse --label-column), None
    when its labels were not mapped."""
    return store.scene(scene).part_attrs("points").get("provenance", {}).get("label_map", {}).get("column")


def _check_label_column(store: Store, scenes: list[str], categories: str | None) -> None:
    """A class file whose ids live in one label-table column (ScanNet200's: raw ids) needs points whose
    gt_label fusion mapped to that column (liftgs-fuse --label-map ... --label-column id)."""
    wanted = label_column_for(categories)
    if wanted is None:
        return
    wrong = [name for name in scenes if _fused_label_column(store, name) != wanted]
    if wrong:
        raise EvalDataError(
            f"{categories}: its class ids are the label table's {wanted!r} column, but the points of "
            f"{', '.join(wrong[:5])} were not fused with it; fuse again with --label-map "
            f"scannetv2-labels.combined.tsv --label-column {wanted} --overwrite"
        )


def _with_splits(result: dict[str, Any], categories: str | None, classes: list[str] | None) -> dict[str, Any]:
    """`result` with the means per split of the categories file (ScanNet200's head / common / tail), when
    it has splits and the whole class set was scored (not a --classes subset)."""
    splits = load_class_splits(categories) if categories and not classes else {}
    if splits:
        result["splits"] = summarize_splits(result, splits)
    return result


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


def _written(result: dict[str, Any], out: str | Path) -> dict[str, Any]:
    """`result` written to OUT/<result["task"]>.json; returned."""
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / f"{result['task']}.json").write_text(json.dumps(result, indent=2))
    return result


def score_files(
    pred_dir: str | Path,
    gt_dir: str | Path,
    out: str | Path,
    categories: str | None = None,
    classes: list[str] | None = None,
    label_map: str | Path | None = None,
) -> dict[str, Any]:
    """Any method's prediction files against the benchmark's GT files (evaluation.score_files), by default
    over the benchmark's ScanNet20 classes; `categories` (a {label id: name} JSON) and `classes` (names)
    choose another class set, which the result names as not the benchmark's; `label_map` (ScanNet's
    label table) when `gt_dir` is a ScanNet scans/ folder whose annotation files give the GT. Writes
    OUT/instseg.json."""
    table = load_categories(categories) if categories else SCANNET20
    if classes:
        ids = class_ids(table, classes)
        table = {i: table[i] for i in ids}
    benchmark = None if classes else class_set_name(categories)
    class_set = benchmark or (
        "ScanNet20" if table == SCANNET20 else ",".join(table[i] for i in sorted(table))
    )
    result = {"task": "instseg", "pred": str(pred_dir), "gt": str(gt_dir), "class_set": class_set}
    column = label_column_for(categories) or DEFAULT_COLUMN  # ScanNet200's ids are the raw category ids
    labels = read_label_map(label_map, column) if label_map else None
    result |= score_instseg_files(Path(pred_dir), Path(gt_dir), table, labels)
    return _written(_with_splits(result, categories, classes), out)


def score_refer(
    pred: str | Path,
    refer: str | Path,
    scans: str | Path,
    out: str | Path,
    label_map: str | Path | None = None,
) -> dict[str, Any]:
    """Any method's ScanRefer-format boxes for the expressions of `refer`, against the annotated objects of
    ScanNet's scans/ folder (evaluation.score_files.score_refer_files). Writes OUT/refer.json."""
    labels = read_label_map(label_map) if label_map else None
    result = {"task": "refer", "pred": str(pred), "gt": str(scans)}
    result |= score_refer_files(Path(pred), Path(refer), Path(scans), labels)
    return _written(result, out)


def evaluate(
    ckpt: str | Path,
    clip_dir: str | Path,
    store: str | Path,
    task: str,
    out: str | Path,
    *,
    scenes: list[str] | None = None,
    categories: str | None = None,
    classes: list[str] | None = None,
    refer: str | Path | None = None,
    meshes: str | Path | None = None,
    device: str = "auto",
    component_radius: float = COMPONENT_RADIUS,
    label_map: str | Path | None = None,
    rebin: bool = False,
) -> dict[str, Any]:
    """Evaluate the run on the store's scenes (default: all with points) for task "instseg" or "refer";
    writes OUT/<task>.json (and OUT/scannet_pred/ for instseg) and returns its contents. Predicted masks
    keep their largest piece of points linked within `component_radius` metres (0: every fragment).
    `meshes`: ScanNet's scans/ folder (instseg files over mesh vertices; refer boxes in each scene's
    axis-aligned frame from <scene>.txt, as ScanRefer scores them). `label_map`: ScanNet's label table,
    for ScanRefer's classes of the unique/multiple split. Scenes fused at another voxel size than the
    model's are refused before any work (VoxelMismatchError) unless `rebin` (inference.query.
    check_store_voxels); the result's "voxel_notes" say which were re-binned."""
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    model, meta = load_model(Path(ckpt), resolve_device(device))
    clip = ClipTextTower(clip_dir)
    opened = Store.open(store, read_only=True)
    names = list(scenes or []) or [s for s in opened.scenes() if opened.has_part(s, "points")]
    voxel_notes = check_store_voxels(opened, names, meta.voxel, ckpt, rebin=rebin)
    if task == "instseg":
        table = benchmark_categories(opened, names) if categories is None else None
        table = table or find_categories(opened, names, categories)
        _check_label_column(opened, names, categories)
        ids = class_ids(table, classes)
        mesh_dir = Path(meshes) if meshes else None
        result = evaluate_instseg(model, clip, opened, names, table, ids, out_dir, mesh_dir, component_radius)
        result = _with_splits(result, categories, classes) | {
            "class_set": class_set_label(table, categories, classes)
        }
    elif task == "refer":
        if refer is None:
            raise EvalDataError("--task refer needs --refer FILE (ScanRefer-style JSON)")
        by_scene = defaultdict(list)
        for e in load_expressions(Path(refer)):
            if e.scene in names:
                by_scene[e.scene].append(e)
        if not by_scene:
            raise EvalDataError(f"{refer}: no expressions for the scenes {names}")
        labels = read_label_map(label_map) if label_map else None
        results, aligned = [], []
        for name, expressions in sorted(by_scene.items()):
            cloud = scene_cloud(opened.scene(name))
            alignment = axis_alignment(Path(meshes) / name) if meshes else None
            aligned += [name] if alignment is not None else []
            class_of = scanrefer_class(cloud, labels, nyu40=benchmark_categories(opened, [name]) is not None)
            multiple = scanrefer_multiple(expressions, class_of)
            results += ground_expressions(
                model,
                clip,
                cloud,
                expressions,
                multiple,
                component_radius=component_radius,
                alignment=alignment,
            )
        result = grounding_accuracy(results)
        result["axis_aligned"] = aligned
    else:
        raise ValueError(f"unknown task {task!r}; expected instseg or refer")
    result = {
        "task": task,
        "checkpoint_step": meta.step,
        "scenes": names,
        "component_radius": component_radius,
        **result,
        "voxel_notes": voxel_notes,
    }
    return _written(result, out_dir)
