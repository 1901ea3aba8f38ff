"""liftgs-view: serve a store's scenes, labels and a run's answers on a local web page (viser)."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from liftgs.inference.query import RunError, check_store_voxels
from liftgs.schemas.bundles import BundleError
from liftgs.schemas.categories import CategoryError
from liftgs.schemas.cpu import keep_freed_memory
from liftgs.schemas.store import Store, StoreError
from liftgs.schemas.text_tower import ClipTextTower
from liftgs.schemas.voxel import REBIN_HELP
from liftgs.viewer.app import Viewer, ViewerOptions, serve_forever
from liftgs.viewer.queries import QueryEngine
from liftgs.viewer.runs import RunFolderError
from liftgs.viewer.scene import MAX_POINTS
from liftgs.viewer.vocabulary import build_vocabulary, category_words


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("store", type=click.Path(file_okay=False, exists=True))
@click.option("--scene", default=None, help="Scene shown first (default: the first).")
@click.option("--ckpt", default=None, type=click.Path(exists=True), help="Run folder: answer text queries.")
@click.option(
    "--clip",
    default=None,
    type=click.Path(file_okay=False, exists=True),
    help="CLIP bundle: text queries (with --ckpt) and each segment's nearest words.",
)
@click.option(
    "--categories",
    default=None,
    type=click.Path(dir_okay=False, exists=True),
    help="Category table for the vocabulary (default: the scan's, else ScanNet20's).",
)
@click.option(
    "--run",
    "run",
    default=None,
    type=click.Path(file_okay=False, exists=True),
    help="Run folder: loss curves and previews.",
)
@click.option(
    "--host", default="127.0.0.1", show_default=True, help="Address to bind (loopback: this machine only)."
)
@click.option("--port", default=8080, show_default=True, type=click.IntRange(0, 65535))
@click.option(
    "--max-points",
    default=MAX_POINTS,
    show_default=True,
    type=click.IntRange(1000),
    help="Points displayed per scene (a uniform sample beyond that).",
)
@click.option("--device", default="auto", help="Device for the model (auto, cpu, cuda).")
@click.option(
    "--gaussians",
    default=None,
    type=click.Path(dir_okay=False, exists=True),
    help="A 3D Gaussian Splatting PLY (liftgs-query --gaussians, or any tool's) to draw as splats.",
)
@click.option("--rebin", is_flag=True, help=REBIN_HELP)
def main(store, scene, ckpt, clip, categories, run, host, port, max_points, device, gaussians, rebin) -> None:
    """Show STORE's scenes in a browser: fused clouds, cameras, frames with their segments, and (with
    --ckpt and --clip) the answers to text queries. Never writes to STORE."""
    keep_freed_memory()  # schemas.cpu: freed tensors' pages are reused, not faulted in again
    if ckpt and not clip:
        raise click.UsageError("--ckpt needs --clip (the CLIP bundle whose text tower embeds the queries)")
    try:
        opened = Store.open(store, read_only=True)
        tower = ClipTextTower(clip) if clip else None
        vocabulary = (
            build_vocabulary(tower, category_words(opened, opened.scenes(), categories)) if tower else None
        )
        engine = QueryEngine(ckpt, tower, device) if ckpt and tower else None
        voxel = engine.meta.voxel if engine else None  # every scene asked at the model's voxel size
        notes = check_store_voxels(opened, opened.scenes(), voxel, ckpt, rebin=rebin) if voxel else []
        viewer = Viewer(
            opened,
            scene,
            engine,
            vocabulary,
            Path(run) if run else None,
            ViewerOptions(host=host, port=port, max_points=max_points),
            Path(gaussians) if gaussians else None,
        )
    except (StoreError, BundleError, RunError, CategoryError, RunFolderError, ValueError) as exc:
        click.echo(f"liftgs-view: {exc}", err=True)
        sys.exit(2)
    where = (
        "this machine only" if host in ("127.0.0.1", "localhost", "::1") else "every host that can reach it"
    )
    for note in notes:
        click.echo(f"liftgs-view: {note}")
    click.echo(f"liftgs-view: serving {store} at {viewer.url} ({where}); Ctrl-C stops")
    serve_forever(viewer)
