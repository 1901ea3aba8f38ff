"""`liftgs-fuse SCANS... --out STORE`: depth fusion into the store's `points` part (paper appendix A.1)."""

from __future__ import annotations

import sys
import time
from dataclasses import asdict
from pathlib import Path

import click
from tqdm import tqdm

from labeler.fusion.fuse import FuseOptions, fuse_scan
from labeler.fusion.write import write_ply, write_points_part
from labeler.scans import LAYOUTS, FrameError, ScanError, open_scan
from pipelines.sharding import scans_in_shard
from schemas import TOOL_VERSION
from schemas.store import SceneLockedError, Store, StoreError


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("scans", nargs=-1, required=True, type=click.Path(exists=True, file_okay=False))
@click.option("--out", "out", required=True, type=click.Path(file_okay=False), help="Store to write into.")
@click.option("--voxel", default=0.05, show_default=True, help="Voxel size in metres.")
@click.option("--frame-stride", default=1, show_default=True, help="Use every k-th frame.")
@click.option("--depth-range", nargs=2, type=float, default=(0.1, 6.0), show_default=True, help="Metres.")
@click.option("--window", default=0, show_default=True, help="Frames per training window (0: none).")
@click.option("--window-stride", default=0, show_default=True, help="Frames between windows (0: window/2).")
@click.option("--min-visible", default=0.1, show_default=True, help="Share of a chunk a frame must see.")
@click.option("--shard", default=None, help="I/N: fuse only this deterministic share of the scenes.")
@click.option(
    "--ply", "ply_dir", default=None, type=click.Path(file_okay=False), help="Write scene PLYs here."
)
@click.option("--layout", type=click.Choice(sorted(LAYOUTS)), default=None, help="Override layout detection.")
@click.option("--on-error", type=click.Choice(["skip", "fail"]), default="skip", show_default=True)
@click.option("--overwrite", is_flag=True, help="Fuse scenes again even when their points are committed.")
def main(
    scans: tuple[str, ...],
    out: str,
    voxel: float,
    frame_stride: int,
    depth_range: tuple[float, float],
    window: int,
    window_stride: int,
    min_visible: float,
    shard: str | None,
    ply_dir: str | None,
    layout: str | None,
    on_error: str,
    overwrite: bool,
) -> None:
    """Fuse the depth of SCANS (scan folders, or folders of them) into 5 cm point chunks in STORE.

    Resumable: scenes whose points are already committed are skipped; a killed run leaves no partial scene.
    """
    start = time.perf_counter()
    try:
        folders = scans_in_shard(list(scans), layout, shard)
        store = Store.create(out)
    except (ValueError, ScanError, StoreError) as exc:
        click.echo(f"liftgs-fuse: {exc}", err=True)
        sys.exit(2)
    opts = FuseOptions(
        voxel=voxel,
        frame_stride=frame_stride,
        depth_min=depth_range[0],
        depth_max=depth_range[1],
        window=window,
        window_stride=window_stride,
        min_visible=min_visible,
    )
    totals = {
        "fused": 0,
        "already": 0,
        "locked": 0,
        "frames": 0,
        "invalid_pose": 0,
        "failed": 0,
        "points_in": 0,
        "points_out": 0,
        "chunks": 0,
        "seconds": 0.0,
    }
    for folder in tqdm(folders, desc="scenes", unit="scene", disable=len(folders) < 2):
        if store.has_part(folder.name, "points") and not overwrite:
            totals["already"] += 1
            continue
        try:
            reader = open_scan(folder, layout)
            fused = fuse_scan(reader, opts, on_error=on_error, progress=True)  # type: ignore[arg-type]
            write_points_part(
                store,
                reader,
                fused,
                {"stage": "fuse", "tool_version": TOOL_VERSION, **asdict(opts)},
                overwrite=overwrite,
            )
            if ply_dir:
                write_ply(Path(ply_dir) / f"{folder.name}.ply", fused.chunks[0].xyz, fused.chunks[0].rgb)
        except SceneLockedError as exc:
            click.echo(f"  {folder.name}: skipped, {exc}", err=True)
            totals["locked"] += 1
            continue
        except (ScanError, FrameError) as exc:
            click.echo(f"liftgs-fuse: {exc}", err=True)
            sys.exit(1)
        except OSError as exc:
            click.echo(
                f"liftgs-fuse: writing {folder.name} into {out} failed: {exc}. Committed scenes are intact; "
                "rerun to resume.",
                err=True,
            )
            sys.exit(1)
        totals["fused"] += 1
        totals["frames"] += fused.report.frames_read
        totals["invalid_pose"] += len(fused.report.invalid_poses)
        totals["failed"] += len(fused.report.failed)
        totals["points_in"] += fused.points_in
        totals["points_out"] += len(fused.chunks[0].xyz)
        totals["chunks"] += len(fused.chunks)
        totals["seconds"] += fused.seconds
    elapsed = time.perf_counter() - start
    rate = totals["points_in"] / totals["seconds"] if totals["seconds"] else 0.0
    click.echo(
        f"fused {totals['fused']} scene(s) ({totals['already']} already done, {totals['locked']} locked "
        f"elsewhere) in {elapsed:.1f} s: {totals['frames']} frames used, {totals['invalid_pose']} skipped "
        f"for invalid poses, {totals['failed']} failed to read; {totals['points_in']:,} points -> "
        f"{totals['points_out']:,} voxels in scene clouds, {totals['chunks']} chunks, {rate:,.0f} points/s"
    )


if __name__ == "__main__":
    main()
