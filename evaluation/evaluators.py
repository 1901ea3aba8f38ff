"""The evaluator interface (docs/DESIGN.md, "Inference and evaluation"): a benchmark is one class with
`prepare` (check the inputs, find everything the scenes need, before the first scene runs), `predict`
(one scene: the model's predictions, or a method's prediction files, kept for scoring) and `score` (the
typed report), as detectron2's DatasetEvaluator; `run_evaluator` drives one and writes its report.
`EVALUATORS` is the one table `liftgs-eval` picks from: by task, one class scoring a model on a store and
one scoring any method's files. A new benchmark is a class here (or beside it) and a row of the table."""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar, Protocol

import numpy as np
from tqdm import tqdm

from liftgs.evaluation.class_sets import (
    benchmark_categories,
    check_label_column,
    class_ids,
    class_set_label,
    split_means,
)
from liftgs.evaluation.grounding import GroundingResult, box_iou, grounding_accuracy, points_box
from liftgs.evaluation.instance_ap import InstancePrediction, average_precision, summarize
from liftgs.evaluation.reports import (
    REFER_SPLITS,
    Accuracy,
    ClassAP,
    EvalReport,
    InstanceReport,
    ReferReport,
    Source,
)
from liftgs.evaluation.run import (
    EvalDataError,
    Expression,
    ground_expressions,
    load_expressions,
    predict_instances,
    scanrefer_class,
    scanrefer_multiple,
    scene_cloud,
)
from liftgs.evaluation.scannet_format import (
    PredictionFileError,
    find_mesh,
    point_for_vertex,
    read_mesh_vertices,
    read_predictions,
    write_predictions,
)
from liftgs.evaluation.scannet_gt import ScanNetGtError, axis_alignment, scene_objects
from liftgs.evaluation.score_files import class_by_name, predicted_box, read_box_predictions, scene_gt_values
from liftgs.inference.cleanup import COMPONENT_RADIUS
from liftgs.inference.query import check_store_voxels, load_model
from liftgs.schemas.categories import (
    SCANNET20,
    class_set_name,
    find_categories,
    label_column_for,
    load_categories,
)
from liftgs.schemas.scannet_labels import DEFAULT_COLUMN, LabelMap, read_label_map
from liftgs.schemas.store import Store
from liftgs.schemas.text_tower import ClipTextTower
from liftgs.trainer.checkpoint import CheckpointMeta
from liftgs.trainer.devices import resolve_device
from liftgs.trainer.model.lift_gs import LiftGS


@dataclass(frozen=True)
class EvalOptions:
    """What an evaluator is asked with (liftgs-eval's options): out, the output folder; categories, a
    {label id: name} file; classes, a subset by name; refer, a ScanRefer-style expressions file; meshes,
    ScanNet's scans/ folder; label_map, ScanNet's label table; pred / gt, a method's prediction files and
    the ground truth they are scored against."""

    out: Path
    categories: str | None = None
    classes: list[str] | None = None
    refer: Path | None = None
    meshes: Path | None = None
    label_map: Path | None = None
    pred: Path | None = None
    gt: Path | None = None

    def needs(self, name: str, hint: str) -> Path:
        value = getattr(self, name)
        if value is None:
            raise EvalDataError(f"{hint} needs --{name.replace('_', '-')}")
        return Path(value)


class Evaluator(Protocol):
    """prepare() -> the scenes to run, in order; predict(scene) for each; score() -> the report."""

    task: ClassVar[str]

    def prepare(self) -> list[str]: ...

    def predict(self, scene: str) -> None: ...

    def score(self) -> EvalReport: ...


def run_evaluator(evaluator: Evaluator, out_dir: str | Path, progress: bool = False) -> EvalReport:
    """Prepare, predict every scene (a progress bar with `progress`), score, write OUT/<task>.json."""
    scenes = evaluator.prepare()
    for scene in tqdm(scenes, desc=evaluator.task, unit="scene", disable=not progress):
        evaluator.predict(scene)
    report = evaluator.score()
    report.write(Path(out_dir))
    return report


@dataclass
class ModelRun:
    """A trained model asked on a store's scenes (default: every scene with points): the network, its
    checkpoint's metadata, the CLIP text tower, the cleanup radius, and the notes of scenes fused at
    another voxel size that were re-binned (refused without `rebin`, before any work)."""

    model: LiftGS
    meta: CheckpointMeta
    clip: ClipTextTower
    store: Store
    scenes: list[str]
    component_radius: float = COMPONENT_RADIUS
    voxel_notes: list[str] = field(default_factory=list)

    @classmethod
    def open(
        cls,
        ckpt: str | Path,
        clip_dir: str | Path,
        store: str | Path,
        scenes: list[str] | None = None,
        *,
        device: str = "auto",
        component_radius: float = COMPONENT_RADIUS,
        rebin: bool = False,
    ) -> ModelRun:
        model, meta = load_model(Path(ckpt), resolve_device(device))
        clip = ClipTextTower(clip_dir)
        opened = Store.open(store, read_only=True)
        names = list(scenes or []) or [s for s in opened.scenes() if opened.has_part(s, "points")]
        notes = check_store_voxels(opened, names, meta.voxel, ckpt, rebin=rebin)
        return cls(model, meta, clip, opened, names, component_radius, notes)

    @property
    def source(self) -> Source:
        return Source(self.meta.step, self.component_radius, self.voxel_notes)


@dataclass(frozen=True)
class ClassSet:
    """The classes an instance report scores: table {label id: name}, ids scored, the set's name, and the
    categories file and --classes subset it came from (for the file's splits)."""

    table: dict[int, str]
    ids: list[int]
    name: str
    categories: str | None
    classes: list[str] | None


def _instance_report(
    per_scene: list, scenes: list[str], classes: ClassSet, source: Source, scannet_pred: dict | None = None
) -> InstanceReport:
    """AP over (gt_instance, gt_label, predictions) per scene for the class set."""
    summary = summarize(average_precision(per_scene, classes.ids), [classes.table[i] for i in classes.ids])
    splits = split_means(summary, classes.categories, classes.classes)
    return InstanceReport(
        scenes,
        classes.name,
        summary["mAP"],
        summary["AP50"],
        summary["AP25"],
        {name: ClassAP(**ap) for name, ap in summary["classes"].items()},
        source,
        {name: ClassAP(s["mAP"], s["AP50"], s["AP25"]) for name, s in splits.items()},
        scannet_pred,
    )


def _refer_report(
    results: list[GroundingResult],
    scenes: list[str],
    source: Source,
    axis_aligned: list[str] | None = None,
    missing: int | None = None,
) -> ReferReport:
    accuracy = grounding_accuracy(results)
    splits = {name: Accuracy.from_json(accuracy[name]) for name in REFER_SPLITS}
    return ReferReport(scenes, splits, source, axis_aligned, missing)


class ModelInstanceSegmentation:
    """Open-vocabulary instance AP of a model over the fused points' ground truth; the class names are the
    text queries. Writes the ScanNet benchmark's prediction files (OUT/scannet_pred/), over each scene's
    mesh vertices when `meshes` (ScanNet's scans/ folder) holds them, all found in prepare."""

    task = "instseg"

    def __init__(self, run: ModelRun, options: EvalOptions):
        self.run, self.out_dir = run, options.out
        self.categories, self.classes, self.meshes = options.categories, options.classes, options.meshes
        self.per_scene: list[tuple[np.ndarray, np.ndarray, list[InstancePrediction]]] = []

    def prepare(self) -> list[str]:
        store, scenes = self.run.store, self.run.scenes
        table = benchmark_categories(store, scenes) if self.categories is None else None
        self.table = table or find_categories(store, scenes, self.categories)
        check_label_column(store, scenes, self.categories)
        self.ids = class_ids(self.table, self.classes)
        self.mesh_paths = {name: find_mesh(self.meshes, name) for name in scenes} if self.meshes else {}
        return scenes

    def predict(self, scene: str) -> None:
        cloud = scene_cloud(self.run.store.scene(scene))
        vertex_points = None
        if scene in self.mesh_paths:
            vertices = read_mesh_vertices(self.mesh_paths[scene])
            vertex_points = point_for_vertex(cloud.xyz, vertices, source=str(self.mesh_paths[scene]))
        names = {c: self.table[c] for c in self.ids}
        predictions = predict_instances(
            self.run.model, self.run.clip, cloud, self.ids, names, self.run.component_radius
        )
        write_predictions(self.out_dir / "scannet_pred", scene, predictions, vertex_points)
        self.per_scene.append((cloud.gt_instance, cloud.gt_label, predictions))

    def score(self) -> InstanceReport:
        scannet_pred = {
            "indexes": "mesh vertices" if self.meshes else "fused points",
            "meshes": {name: str(path) for name, path in self.mesh_paths.items()},
        }
        name = class_set_label(self.table, self.categories, self.classes)
        classes = ClassSet(self.table, self.ids, name, self.categories, self.classes)
        return _instance_report(self.per_scene, self.run.scenes, classes, self.run.source, scannet_pred)


class ModelReferringExpressions:
    """ScanRefer-style referential grounding of a model: each expression takes the mask of highest
    correspondence, scored by box IoU with its target object, in ScanRefer's axis-aligned frame when
    `meshes` (ScanNet's scans/ folder with <scene>.txt) has the scene's alignment, else the scan's own."""

    task = "refer"

    def __init__(self, run: ModelRun, options: EvalOptions):
        self.run, self.refer = run, options.needs("refer", "--task refer (a ScanRefer-style JSON)")
        self.meshes, self.label_map = options.meshes, options.label_map
        self.results: list[GroundingResult] = []
        self.aligned: list[str] = []

    def prepare(self) -> list[str]:
        self.by_scene: dict[str, list[Expression]] = defaultdict(list)
        for e in load_expressions(self.refer):
            if e.scene in self.run.scenes:
                self.by_scene[e.scene].append(e)
        if not self.by_scene:
            raise EvalDataError(f"{self.refer}: no expressions for the scenes {self.run.scenes}")
        self.labels = read_label_map(self.label_map) if self.label_map else None
        return sorted(self.by_scene)

    def predict(self, scene: str) -> None:
        cloud = scene_cloud(self.run.store.scene(scene))
        alignment = axis_alignment(Path(self.meshes) / scene) if self.meshes else None
        self.aligned += [scene] if alignment is not None else []
        nyu40 = benchmark_categories(self.run.store, [scene]) is not None
        expressions = self.by_scene[scene]
        multiple = scanrefer_multiple(expressions, scanrefer_class(cloud, self.labels, nyu40=nyu40))
        self.results += ground_expressions(
            self.run.model,
            self.run.clip,
            cloud,
            expressions,
            multiple,
            component_radius=self.run.component_radius,
            alignment=alignment,
        )

    def score(self) -> ReferReport:
        return _refer_report(self.results, self.run.scenes, self.run.source, axis_aligned=self.aligned)


class FilesInstanceSegmentation:
    """Any method's instance prediction files (PRED_DIR/<scene>.txt, the benchmark's text format) against
    the benchmark's GT files (GT_DIR/<scene>.txt) or ScanNet's annotation (GT_DIR = scans/, with the label
    table), by default over ScanNet20's classes, as evaluate_semantic_instance.py scores them; the scenes
    are those with a prediction file."""

    task = "instseg"

    def __init__(self, options: EvalOptions):
        self.pred_dir, self.gt_dir = options.needs("pred", "scoring files"), options.needs("gt", "--pred")
        self.categories, self.classes, self.label_map = options.categories, options.classes, options.label_map
        self.per_scene: list[tuple[np.ndarray, np.ndarray, list[InstancePrediction]]] = []

    def prepare(self) -> list[str]:
        table = load_categories(self.categories) if self.categories else SCANNET20
        if self.classes:
            table = {i: table[i] for i in class_ids(table, self.classes)}
        self.table = table
        benchmark = None if self.classes else class_set_name(self.categories)
        self.class_set = benchmark or (
            "ScanNet20" if table == SCANNET20 else ",".join(table[i] for i in sorted(table))
        )
        column = label_column_for(self.categories) or DEFAULT_COLUMN  # ScanNet200's ids: the raw ids
        self.labels: LabelMap | None = read_label_map(self.label_map, column) if self.label_map else None
        scenes = sorted(p.stem for p in self.pred_dir.glob("*.txt"))
        if not scenes:
            raise PredictionFileError(f"{self.pred_dir}: no prediction files <scene>.txt")
        self.scenes = scenes
        return scenes

    def predict(self, scene: str) -> None:
        gt_instance, gt_label = scene_gt_values(self.gt_dir, scene, self.labels)
        predictions = read_predictions(self.pred_dir / f"{scene}.txt", num_points=len(gt_instance))
        self.per_scene.append((gt_instance, gt_label, predictions))

    def score(self) -> InstanceReport:
        ids = sorted(self.table)
        source = Source(pred=str(self.pred_dir), gt=str(self.gt_dir))
        classes = ClassSet(self.table, ids, self.class_set, self.categories, self.classes)
        return _instance_report(self.per_scene, self.scenes, classes, source)


class FilesReferringExpressions:
    """Any method's ScanRefer-format boxes (a JSON list of {scene_id, object_id, ann_id, bbox}) for the
    expressions of `refer`, against each object's mesh vertices (aggregation.json) in the scene's
    axis-aligned frame (<scene>.txt of ScanNet's scans/ folder), as ScanRefer's; an expression without a
    prediction scores IoU 0 and is counted in "missing"."""

    task = "refer"

    def __init__(self, options: EvalOptions):
        self.pred, self.scans = options.needs("pred", "scoring files"), options.needs("gt", "--pred")
        self.refer, self.label_map = options.needs("refer", "--task refer --pred"), options.label_map
        self.results: list[GroundingResult] = []
        self.missing = 0

    def prepare(self) -> list[str]:
        self.predicted = read_box_predictions(self.pred)
        self.by_scene: dict[str, list[Expression]] = defaultdict(list)
        for e in load_expressions(self.refer):
            self.by_scene[e.scene].append(e)
        self.labels = read_label_map(self.label_map) if self.label_map else None
        return sorted(self.by_scene)

    def predict(self, scene: str) -> None:
        scan = self.scans / scene
        instance, _ = scene_objects(scan)
        vertices = read_mesh_vertices(find_mesh(self.scans, scene))
        if len(vertices) != len(instance):
            raise ScanNetGtError(f"{scan}: {len(vertices)} mesh vertices but {len(instance)} in segs.json")
        alignment = axis_alignment(scan)
        if alignment is not None:
            vertices = vertices @ alignment[:3, :3].T + alignment[:3, 3]
        expressions = self.by_scene[scene]
        multiple = scanrefer_multiple(expressions, class_by_name(self.labels))
        for e in expressions:
            target = instance == e.object_id + 1
            if not target.any():
                raise ScanNetGtError(f"{scan}: object_id {e.object_id} has no vertices (aggregation.json)")
            row = self.predicted.get((e.scene, e.object_id, e.ann_id))
            if row is None:
                self.missing += 1
                iou = 0.0
            else:
                box = predicted_box(row, f"{self.pred} ({e.scene}, {e.object_id}, {e.ann_id})")
                iou = box_iou(box, points_box(vertices[target]))
            self.results.append(GroundingResult(iou, multiple[e.object_id]))

    def score(self) -> ReferReport:
        source = Source(pred=str(self.pred), gt=str(self.scans))
        return _refer_report(self.results, sorted(self.by_scene), source, missing=self.missing)


# liftgs-eval's table: task -> (the evaluator of a model on a store: cls(ModelRun, EvalOptions); the
# evaluator of a method's files: cls(EvalOptions))
EVALUATORS: dict[str, tuple[type, type]] = {
    "instseg": (ModelInstanceSegmentation, FilesInstanceSegmentation),
    "refer": (ModelReferringExpressions, FilesReferringExpressions),
}
