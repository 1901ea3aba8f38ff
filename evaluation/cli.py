"""`liftgs-eval --ckpt RUN --clip BUNDLE --store STORE --task instseg|refer [--scene S ...] [--out DIR]`

instseg: `--categories FILE` ({label id: name}; defaults to each synthetic scan's liftgs_gt.json),
`--classes a,b,...` (default: every category but wall/floor/ceiling). Writes DIR/instseg.json and the
ScanNet benchmark's prediction files in DIR/scannet_pred/: over the fused points, or with `--meshes DIR`
(ScanNet's scans/ folder) over each scene's <scene>_vh_clean_2.ply vertices, as the benchmark scores.
refer: `--refer FILE` (ScanRefer-style JSON). Writes DIR/refer.json. Both print a table.
"""

from __future__ import annotations

import json
import sys
import time
from collections import defaultdict
from pathlib import Path

import click

from evaluation.grounding import grounding_accuracy
from evaluation.instance_ap import average_precision, summarize
from evaluation.run import (
    EvalDataError,
    ground_expressions,
    load_expressions,
    predict_instances,
    scene_cloud,
)
from evaluation.scannet_format import (
    MeshError,
    find_mesh,
    point_for_vertex,
    read_mesh_vertices,
    write_predictions,
)
from inference.query import RunError, load_model
from labeler.bundles import BundleError, ClipBundle
from schemas.categories import ROOM_SURFACES, CategoryError, find_categories
from schemas.store import Store, StoreError
from trainer.devices import DeviceError, resolve_device


def evaluate_instseg(
    model, clip, store, scenes, categories, classes, out_dir: Path, meshes: Path | None = None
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
        predictions = predict_instances(model, clip, cloud, classes, names)
        write_predictions(out_dir / "scannet_pred", name, predictions, vertex_points)
        per_scene.append((cloud.gt_instance, cloud.gt_label, predictions))
    result = summarize(average_precision(per_scene, classes), [names[c] for c in classes])
    result["scannet_pred"] = {
        "indexes": "mesh vertices" if meshes else "fused points",
        "meshes": {name: str(path) for name, path in mesh_paths.items()},
    }
    return result


def _table(rows: list[list[str]]) -> str:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    return "\n".join([lines[0], "-" * len(lines[0]), *lines[1:]])


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.3f}"


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--ckpt", required=True, type=click.Path(exists=True), help="liftgs-train run folder.")
@click.option("--clip", "clip_dir", required=True, type=click.Path(file_okay=False, exists=True))
@click.option("--store", required=True, type=click.Path(file_okay=False, exists=True))
@click.option("--task", required=True, type=click.Choice(["instseg", "refer"]))
@click.option("--scene", "scenes", multiple=True, help="Scenes to evaluate (default: all with points).")
@click.option("--categories", default=None, type=click.Path(dir_okay=False, exists=True))
@click.option("--classes", default=None, help="Comma-separated category names to evaluate (instseg).")
@click.option("--refer", "refer_path", default=None, type=click.Path(dir_okay=False, exists=True))
@click.option(
    "--meshes",
    default=None,
    type=click.Path(file_okay=False, exists=True),
    help="Folder of the scenes' meshes (ScanNet's scans/): instseg predictions over their vertices.",
)
@click.option("--out", default="eval-out", type=click.Path(file_okay=False), show_default=True)
@click.option("--device", default="auto", show_default=True, help="auto (CUDA if available), cpu, cuda[:N].")
def main(
    ckpt: str,
    clip_dir: str,
    store: str,
    task: str,
    scenes: tuple[str, ...],
    categories: str | None,
    classes: str | None,
    refer_path: str | None,
    meshes: str | None,
    out: str,
    device: str,
) -> None:
    """Evaluate a trained model: open-vocabulary instance AP or referential-grounding accuracy."""
    start = time.perf_counter()
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    try:
        model, meta = load_model(Path(ckpt), resolve_device(device))
        clip = ClipBundle(clip_dir)
        opened = Store.open(store)
        names = list(scenes) or [s for s in opened.scenes() if opened.has_part(s, "points")]
        if task == "instseg":
            table = find_categories(opened, names, categories)
            if classes:
                by_name = {v: k for k, v in table.items()}
                unknown = [c for c in classes.split(",") if c not in by_name]
                if unknown:
                    raise EvalDataError(f"unknown classes {unknown}; known: {sorted(by_name)}")
                ids = [by_name[c] for c in classes.split(",")]
            else:
                ids = sorted(k for k, v in table.items() if v not in ROOM_SURFACES)
            mesh_dir = Path(meshes) if meshes else None
            result = evaluate_instseg(model, clip, opened, names, table, ids, out_dir, mesh_dir)
            rows = [["class", "AP", "AP50", "AP25"]]
            rows += [
                [n, _fmt(v["AP"]), _fmt(v["AP50"]), _fmt(v["AP25"])] for n, v in result["classes"].items()
            ]
            rows.append(["mean", _fmt(result["mAP"]), _fmt(result["AP50"]), _fmt(result["AP25"])])
        else:
            if refer_path is None:
                raise EvalDataError("--task refer needs --refer FILE (ScanRefer-style JSON)")
            by_scene = defaultdict(list)
            for e in load_expressions(Path(refer_path)):
                if e.scene in names:
                    by_scene[e.scene].append(e)
            if not by_scene:
                raise EvalDataError(f"{refer_path}: no expressions for the scenes {names}")
            results = []
            for name, expressions in sorted(by_scene.items()):
                results += ground_expressions(model, clip, scene_cloud(opened.scene(name)), expressions)
            result = grounding_accuracy(results)
            rows = [["split", "Acc@0.25", "Acc@0.5", "count"]]
            rows += [[k, _fmt(v["Acc@0.25"]), _fmt(v["Acc@0.5"]), str(v["count"])] for k, v in result.items()]
    except (RunError, BundleError, StoreError, EvalDataError, CategoryError, DeviceError, MeshError) as exc:
        click.echo(f"liftgs-eval: {exc}", err=True)
        sys.exit(2)
    result = {"task": task, "checkpoint_step": meta["step"], "scenes": names, **result}
    (out_dir / f"{task}.json").write_text(json.dumps(result, indent=2))
    click.echo(_table(rows))
    click.echo(
        f"{len(names)} scene(s) in {time.perf_counter() - start:.1f} s; wrote {out_dir / f'{task}.json'}"
    )


if __name__ == "__main__":
    main()
