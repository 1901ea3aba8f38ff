"""`liftgs-query --ckpt RUN --clip BUNDLE (--store STORE --scene SCENE | --cloud FILE) [--out DIR]
[--gaussians OUT.ply] "red chair" ...` (inference.answer does the work, on the Python API).

Writes DIR/answers.json (per query: score, mask row, point count, highest point probability, no-match
flag, axis-aligned box; an empty mask is printed as an empty answer), DIR/masks.npz ("masks": [queries,
points] bool over the cloud's points), DIR/<k>_<query>.ply (the points, the mask highlighted) and, for a
store scene, DIR/<k>_<query>.png (input points | 3D mask | rendered RGB | rendered mask, from a labeled
frame's pose); --gaussians writes the encoded cloud's predicted Gaussians as a 3DGS PLY. Prints the
latency split into load (checkpoint, bundle, cloud), the text tower, encode (sparse-conv encoder +
Gaussian head, once per cloud) and decode (grounding decoder)."""

from __future__ import annotations

import sys

import click

from liftgs.inference.answer import answer_lines, answer_queries
from liftgs.inference.api import CloudError, RunError
from liftgs.inference.cli_options import model_run_options
from liftgs.schemas.bundles import BundleError
from liftgs.schemas.cpu import keep_freed_memory
from liftgs.schemas.store import StoreError


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--ckpt", required=True, type=click.Path(exists=True), help="liftgs-train run folder.")
@click.option("--clip", "clip_dir", required=True, type=click.Path(file_okay=False, exists=True))
@click.option("--store", type=click.Path(file_okay=False, exists=True), help="A store (with --scene).")
@click.option("--scene", help="The store scene to ask.")
@click.option(
    "--cloud",
    "cloud_file",
    type=click.Path(dir_okay=False, exists=True),
    help="Instead of a store scene: any coloured point cloud open3d reads (.ply, .pcd, .xyzrgb, .pts), "
    "voxelised at the checkpoint's voxel size as fusion does.",
)
@click.option(
    "--cloud-scale",
    type=click.FloatRange(min=0, min_open=True),
    default=1.0,
    show_default=True,
    help="Multiply the --cloud's coordinates by this to get metres (0.001 for millimetres).",
)
@click.option(
    "--gaussians",
    type=click.Path(dir_okay=False),
    help="Write the encoded cloud's predicted Gaussians here as a 3D Gaussian Splatting PLY.",
)
@click.option("--out", default="query-out", type=click.Path(file_okay=False), show_default=True)
@click.option("--tokens", is_flag=True, help="Attend to per-token text embeddings (bundles that have them).")
@click.option("--frame", type=int, default=0, help="Labeled frame (row) whose pose the figures use.")
@click.option("--width", type=int, default=320, help="Figure panel width (height follows the frame).")
@model_run_options
@click.argument("queries", nargs=-1, required=True)
def main(
    ckpt: str,
    clip_dir: str,
    store: str | None,
    scene: str | None,
    cloud_file: str | None,
    cloud_scale: float,
    gaussians: str | None,
    out: str,
    tokens: bool,
    frame: int,
    width: int,
    device: str,
    component_radius: float,
    rebin: bool,
    queries: tuple[str, ...],
) -> None:
    """Answer text queries with 3D masks on a store scene's point cloud or on a point cloud file."""
    keep_freed_memory()  # schemas.cpu: freed tensors' pages are reused, not faulted in again
    try:
        report = answer_queries(
            ckpt,
            clip_dir,
            store,
            scene,
            list(queries),
            out,
            cloud_file=cloud_file,
            cloud_scale=cloud_scale,
            gaussians=gaussians,
            tokens=tokens,
            frame=frame,
            width=width,
            device=device,
            component_radius=component_radius,
            rebin=rebin,
        )
    except (RunError, BundleError, StoreError, CloudError, ValueError) as exc:
        click.echo(f"liftgs-query: {exc}", err=True)
        sys.exit(2)
    for line in answer_lines(report, out):
        click.echo(line)


if __name__ == "__main__":
    main()
