"""`liftgs-eval --ckpt RUN --clip BUNDLE --store STORE --task instseg|refer [--scene S ...] [--out DIR]`

instseg: `--categories FILE` ({label id: name}; defaults to each synthetic scan's liftgs_gt.json),
`--classes a,b,...` (default: every category but wall/floor/ceiling). Writes DIR/instseg.json and the
ScanNet benchmark's prediction files in DIR/scannet_pred/: over the fused points, or with `--meshes DIR`
(ScanNet's scans/ folder) over each scene's <scene>_vh_clean_2.ply vertices, as the benchmark scores.
refer: `--refer FILE` (ScanRefer-style JSON). Writes DIR/refer.json. Both print a table.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import click

from liftgs.evaluation.evaluate import evaluate, score_predictions
from liftgs.evaluation.evaluators import EVALUATORS
from liftgs.evaluation.reports import EvalReport, InstanceReport, ReferReport
from liftgs.evaluation.run import EvalDataError
from liftgs.evaluation.scannet_format import MeshError, PredictionFileError
from liftgs.evaluation.scannet_gt import ScanNetGtError
from liftgs.inference.cli_options import model_run_options
from liftgs.inference.query import RunError
from liftgs.schemas.bundles import BundleError
from liftgs.schemas.categories import CategoryError
from liftgs.schemas.cpu import keep_freed_memory
from liftgs.schemas.scannet_labels import LabelMapError
from liftgs.schemas.store import StoreError
from liftgs.schemas.voxel import VoxelMismatchError
from liftgs.trainer.devices import DeviceError


def _table(rows: list[list[str]]) -> str:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    return "\n".join([lines[0], "-" * len(lines[0]), *lines[1:]])


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.3f}"


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--ckpt", type=click.Path(exists=True), help="liftgs-train run folder.")
@click.option("--clip", "clip_dir", type=click.Path(file_okay=False, exists=True))
@click.option("--store", type=click.Path(file_okay=False, exists=True))
@click.option(
    "--pred",
    "pred_dir",
    type=click.Path(exists=True),
    help="Score any method's predictions instead of a model (with --gt; --ckpt, --clip and --store are "
    "then not needed): instseg, a folder in the benchmark's text format; refer, ScanRefer's JSON of boxes "
    "(with --refer).",
)
@click.option(
    "--gt",
    "gt_dir",
    type=click.Path(file_okay=False, exists=True),
    help="For --pred: the benchmark's ground-truth files <scene>.txt (label * 1000 + instance per vertex), "
    "or ScanNet's scans/ folder (GT from each scene's segs.json + aggregation.json, with --label-map).",
)
@click.option(
    "--label-map",
    "label_map",
    type=click.Path(dir_okay=False, exists=True),
    help="ScanNet's scannetv2-labels.combined.tsv: raw category names to nyu40 ids (GT from annotation "
    "files; ScanRefer's unique/multiple classes).",
)
@click.option("--task", required=True, type=click.Choice(sorted(EVALUATORS)))
@click.option("--scene", "scenes", multiple=True, help="Scenes to evaluate (default: all with points).")
@click.option("--categories", default=None, type=click.Path(dir_okay=False, exists=True))
@click.option("--classes", default=None, help="Comma-separated category names to evaluate (instseg).")
@click.option("--refer", "refer_path", default=None, type=click.Path(dir_okay=False, exists=True))
@click.option(
    "--meshes",
    default=None,
    type=click.Path(file_okay=False, exists=True),
    help="ScanNet's scans/ folder: instseg predictions over its meshes' vertices; refer boxes in each "
    "scene's axis-aligned frame (axisAlignment in <scene>.txt), as ScanRefer scores them.",
)
@click.option("--out", default="eval-out", type=click.Path(file_okay=False), show_default=True)
@model_run_options
def main(
    ckpt: str | None,
    clip_dir: str | None,
    store: str | None,
    pred_dir: str | None,
    gt_dir: str | None,
    label_map: str | None,
    task: str,
    scenes: tuple[str, ...],
    categories: str | None,
    classes: str | None,
    refer_path: str | None,
    meshes: str | None,
    out: str,
    device: str,
    component_radius: float,
    rebin: bool,
) -> None:
    """Evaluate a trained model: open-vocabulary instance AP or referential-grounding accuracy; or score
    any method's prediction files (--pred, --gt) by the ScanNet benchmark's rules."""
    keep_freed_memory()  # schemas.cpu: freed tensors' pages are reused, not faulted in again
    start = time.perf_counter()
    if pred_dir or gt_dir:
        if not (pred_dir and gt_dir) or (task == "refer" and not refer_path):
            raise click.UsageError("--pred and --gt go together (and with --refer for --task refer)")
        try:
            report = score_predictions(
                task,
                pred_dir,
                gt_dir,
                out,
                categories=categories,
                classes=classes.split(",") if classes else None,
                refer=refer_path,
                label_map=label_map,
            )
        except (EvalDataError, CategoryError, PredictionFileError, ScanNetGtError, LabelMapError) as exc:
            click.echo(f"liftgs-eval: {exc}", err=True)
            sys.exit(2)
        _print(report, start, out)
        return
    if not (ckpt and clip_dir and store):
        raise click.UsageError("--ckpt, --clip and --store are required (unless --pred and --gt)")
    try:
        report = evaluate(
            ckpt,
            clip_dir,
            store,
            task,
            out,
            scenes=list(scenes),
            categories=categories,
            classes=classes.split(",") if classes else None,
            refer=refer_path,
            meshes=meshes,
            device=device,
            component_radius=component_radius,
            label_map=label_map,
            rebin=rebin,
            progress=True,
        )
    except (
        RunError,
        BundleError,
        StoreError,
        EvalDataError,
        CategoryError,
        DeviceError,
        MeshError,
        ScanNetGtError,
        LabelMapError,
        VoxelMismatchError,
    ) as exc:
        click.echo(f"liftgs-eval: {exc}", err=True)
        sys.exit(2)
    _print(report, start, out)


def _notes(report: EvalReport) -> list[str]:
    """What a reader of the numbers must know: scenes re-binned to the model's voxel size; a class set
    that is not a benchmark's; referring boxes scored in the scan's own frame (ScanRefer scores them in
    ScanNet's axis-aligned one)."""
    notes = [f"note: {n}" for n in report.source.voxel_notes]
    if isinstance(report, InstanceReport) and not report.benchmark_classes:
        notes.append(f"note: classes {report.class_set}, not a benchmark's class set (ScanNet20/200)")
    if isinstance(report, ReferReport) and report.axis_aligned is not None:
        unaligned = [s for s in report.scenes if s not in report.axis_aligned]
        if unaligned:
            notes.append(
                f"note: boxes of {len(unaligned)} scene(s) ({', '.join(unaligned[:3])}"
                f"{', ...' if len(unaligned) > 3 else ''}) scored in the scan's own frame, not ScanRefer's "
                f"axis-aligned one (pass --meshes SCANS, ScanNet's scans/ folder with <scene>.txt)"
            )
    return notes


def _print(report: EvalReport, start: float, out: str) -> None:
    if isinstance(report, InstanceReport):
        rows = [["class", "AP", "AP50", "AP25"]]
        rows += [[n, _fmt(v.AP), _fmt(v.AP50), _fmt(v.AP25)] for n, v in report.classes.items()]
        rows.append(["mean", _fmt(report.mAP), _fmt(report.AP50), _fmt(report.AP25)])
        rows += [[f"mean {n}", _fmt(v.AP), _fmt(v.AP50), _fmt(v.AP25)] for n, v in report.splits.items()]
    else:
        rows = [["split", "Acc@0.25", "Acc@0.5", "count"]]
        rows += [[n, _fmt(v.acc25), _fmt(v.acc50), str(v.count)] for n, v in report.splits.items()]
    click.echo(_table(rows))
    click.echo(
        f"{len(report.scenes)} scene(s) in {time.perf_counter() - start:.1f} s; "
        f"wrote {Path(out) / f'{report.task}.json'}"
    )
    for note in _notes(report):
        click.echo(note)


if __name__ == "__main__":
    main()
