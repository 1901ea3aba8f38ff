"""What `liftgs-eval` computes, as functions over the evaluators of evaluation.evaluators: a model's
open-vocabulary instance AP (with the ScanNet benchmark's prediction files) or referential-grounding
accuracy on a store's scenes, and any method's prediction files scored by the benchmarks' rules. Each
returns its typed report (evaluation.reports) after writing OUT/<task>.json. Errors are ordinary
exceptions (RunError, BundleError, StoreError, EvalDataError, CategoryError, DeviceError, MeshError,
PredictionFileError, ScanNetGtError, LabelMapError, VoxelMismatchError)."""

from __future__ import annotations

from pathlib import Path

from liftgs.evaluation.evaluators import EVALUATORS, EvalOptions, ModelRun, run_evaluator
from liftgs.evaluation.reports import EvalReport
from liftgs.inference.cleanup import COMPONENT_RADIUS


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
    progress: bool = False,
) -> EvalReport:
    """Evaluate the run on the store's scenes (default: all with points) for a task of EVALUATORS
    ("instseg", "refer"); writes OUT/<task>.json (and OUT/scannet_pred/ for instseg) and returns the
    report. Predicted masks keep their largest piece of points linked within `component_radius` metres
    (0: every fragment). `meshes`: ScanNet's scans/ folder (instseg files over mesh vertices; refer boxes
    in each scene's axis-aligned frame from <scene>.txt, as ScanRefer scores them). `label_map`: ScanNet's
    label table, for ScanRefer's classes of the unique/multiple split. Scenes fused at another voxel size
    than the model's are refused before any work (VoxelMismatchError) unless `rebin`
    (inference.query.check_store_voxels); the report's source.voxel_notes say which were re-binned."""
    model_evaluator, _ = _evaluators(task)
    options = _options(out, categories, classes, refer, meshes, label_map)
    if task == "refer":
        options.needs("refer", "--task refer (a ScanRefer-style JSON)")  # before the model loads
    run = ModelRun.open(
        ckpt, clip_dir, store, scenes, device=device, component_radius=component_radius, rebin=rebin
    )
    return run_evaluator(model_evaluator(run, options), out, progress)


def score_predictions(
    task: str,
    pred: str | Path,
    gt: str | Path,
    out: str | Path,
    *,
    categories: str | None = None,
    classes: list[str] | None = None,
    refer: str | Path | None = None,
    label_map: str | Path | None = None,
) -> EvalReport:
    """Any method's prediction files scored by the benchmark's rules (EVALUATORS' file evaluators):
    instseg, PRED/<scene>.txt in the benchmark's text format against GT/<scene>.txt or ScanNet's
    annotation (GT = scans/, with `label_map`), by default over ScanNet20's classes (`categories` and
    `classes` choose another set, which the report names as not the benchmark's); refer, ScanRefer's JSON
    of boxes for the expressions of `refer`, against the objects of ScanNet's scans/ folder. Writes
    OUT/<task>.json."""
    _, files_evaluator = _evaluators(task)
    options = _options(out, categories, classes, refer, None, label_map, pred, gt)
    return run_evaluator(files_evaluator(options), out)


def _evaluators(task: str) -> tuple[type, type]:
    if task not in EVALUATORS:
        raise ValueError(f"unknown task {task!r}; expected one of {sorted(EVALUATORS)}")
    return EVALUATORS[task]


def _options(
    out: str | Path,
    categories: str | None,
    classes: list[str] | None,
    refer: str | Path | None,
    meshes: str | Path | None,
    label_map: str | Path | None,
    pred: str | Path | None = None,
    gt: str | Path | None = None,
) -> EvalOptions:
    def path(value: str | Path | None) -> Path | None:
        return None if value is None else Path(value)

    return EvalOptions(
        Path(out), categories, classes, path(refer), path(meshes), path(label_map), path(pred), path(gt)
    )
