"""`liftgs-fuse SCANS... --out STORE`: depth fusion into the store's `points` part (paper appendix A.1)."""

from __future__ import annotations

import functools

import click

from liftgs.labeler.cli_options import ray_options, ray_options_from, run_stage
from liftgs.labeler.fusion.fuse import FuseOptions
from liftgs.labeler.jobs import FuseSummary, fuse_scenes
from liftgs.labeler.scans import LAYOUTS, ScanError
from liftgs.schemas.cpu import keep_freed_memory
from liftgs.schemas.scannet_labels import DEFAULT_COLUMN, read_label_map
from liftgs.schemas.store import StoreError
from liftgs.schemas.voxel import FUSION_VOXEL


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("scans", nargs=-1, required=True, type=click.Path(exists=True, file_okay=False))
@click.option("--out", "out", required=True, type=click.Path(file_okay=False), help="Store to write into.")
@click.option(
    "--voxel",
    type=click.FloatRange(min=0, min_open=True),
    default=FUSION_VOXEL,
    show_default=True,
    help="Metres.",
)
@click.option(
    "--frame-stride", type=click.IntRange(min=1), default=1, show_default=True, help="Every k-th frame."
)
@click.option(
    "--depth-range",
    nargs=2,
    type=click.FloatRange(min=0),
    default=(0.1, 6.0),
    show_default=True,
    help="MIN MAX metres (MIN < MAX).",
)
@click.option(
    "--window", type=click.IntRange(min=0), default=0, show_default=True, help="Frames per window (0: none)."
)
@click.option(
    "--window-stride",
    type=click.IntRange(min=0),
    default=0,
    show_default=True,
    help="Frames between windows (0: window/2).",
)
@click.option(
    "--min-visible",
    type=click.FloatRange(min=0, max=1),
    default=0.1,
    show_default=True,
    help="Share of a chunk a frame must see.",
)
@click.option(
    "--min-coverage",
    type=click.FloatRange(min=0, max=1),
    default=0.8,
    show_default=True,
    help="Share of a frame's depth pixels a window chunk must explain for the frame to be its target view.",
)
@click.option("--shard", default=None, help="I/N: fuse only this deterministic share of the scenes.")
@click.option(
    "--ply", "ply_dir", default=None, type=click.Path(file_okay=False), help="Write scene PLYs here."
)
@click.option("--layout", type=click.Choice(sorted(LAYOUTS)), default=None, help="Override layout detection.")
@click.option("--on-error", type=click.Choice(["skip", "fail"]), default="skip", show_default=True)
@click.option("--overwrite", is_flag=True, help="Fuse scenes again even when their points are committed.")
@click.option(
    "--label-map",
    "label_map_path",
    default=None,
    type=click.Path(dir_okay=False, exists=True),
    help="ScanNet's scannetv2-labels.combined.tsv: map label-filt/'s raw ids to --label-column's ids.",
)
@click.option(
    "--label-column",
    default=DEFAULT_COLUMN,
    show_default=True,
    help="The --label-map column gt_label takes (nyu40id: the ScanNet20 benchmark's ids).",
)
@ray_options(gpus=False)
def main(
    scans: tuple[str, ...],
    out: str,
    voxel: float,
    frame_stride: int,
    depth_range: tuple[float, float],
    window: int,
    window_stride: int,
    min_visible: float,
    min_coverage: float,
    shard: str | None,
    ply_dir: str | None,
    layout: str | None,
    on_error: str,
    overwrite: bool,
    label_map_path: str | None,
    label_column: str,
    ray_address: str | None,
    ray_actors: int,
    ray_cpus: float,
    ray_retries: int,
    ray_scene_timeout: float,
) -> None:
    """Fuse the depth of SCANS (scan folders, or folders of them) into 5 cm point chunks in STORE.

    Resumable: scenes whose points are already committed are skipped; a killed run leaves no partial scene.

    \b
    Exit status:
      0  every scene asked for was fused, already done or being fused by another process,
         or some were and the rest failed (the summary names each failed scene and why)
      1  every scene that needed fusing failed (unreadable scans, a lock lost to another writer,
         given up on Ray); a write failed (disk full, permissions); or a scan could not be read
         under --on-error fail
      2  bad arguments, label map or store: nothing was fused
    """
    keep_freed_memory()  # schemas.cpu: freed tensors' pages are reused, not faulted in again
    if depth_range[0] >= depth_range[1]:
        raise click.BadParameter(
            f"{depth_range[0]} {depth_range[1]}: MIN must be below MAX (metres)", param_hint="--depth-range"
        )
    opts = FuseOptions(
        voxel=voxel,
        frame_stride=frame_stride,
        depth_min=depth_range[0],
        depth_max=depth_range[1],
        window=window,
        window_stride=window_stride,
        min_visible=min_visible,
        min_coverage=min_coverage,
    )

    def job() -> FuseSummary:
        label_map = read_label_map(label_map_path, label_column) if label_map_path else None
        ray = ray_options_from(ray_address, ray_actors, ray_cpus, ray_retries, ray_scene_timeout)
        return fuse_scenes(
            list(scans),
            out,
            opts,
            shard=shard,
            ply_dir=ply_dir,
            layout=layout,
            on_error=on_error,  # type: ignore[arg-type]
            overwrite=overwrite,
            label_map=label_map,
            ray=ray,
            log=functools.partial(click.echo, err=True),
        )

    run_stage("liftgs-fuse", job, (ValueError, ScanError, StoreError))  # LabelMapError is a ValueError


if __name__ == "__main__":
    main()
