"""`liftgs-label SCANS... --sam BUNDLE --clip BUNDLE --out STORE`: SAM + CLIP pseudo-labels into the store."""

from __future__ import annotations

import sys
import time

import click
from tqdm import tqdm

from labeler.bundles import BundleError, ClipBundle, SamBundle, write_inferred_bundle_json
from labeler.config import load_label_config
from labeler.label import SceneLabelStats, label_scan
from labeler.scans import LAYOUTS, FrameError, ScanError, open_scan
from pipelines.sharding import parse_shard, scans_in_shard
from schemas.store import SceneLockedError, Store, StoreError


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("scans", nargs=-1, required=True, type=click.Path(exists=True, file_okay=False))
@click.option("--sam", "sam_dir", required=True, type=click.Path(file_okay=False), help="SAM bundle folder.")
@click.option(
    "--clip", "clip_dir", required=True, type=click.Path(file_okay=False), help="CLIP bundle folder."
)
@click.option("--out", "out", required=True, type=click.Path(file_okay=False), help="Store to write into.")
@click.option("--frame-stride", default=1, show_default=True, help="Label every k-th frame.")
@click.option("--shard", default=None, help="I/N: label only this deterministic share of the scenes.")
@click.option("--providers", type=click.Choice(["cpu", "cuda"]), default="cpu", show_default=True)
@click.option("--threads", default=0, show_default=True, help="onnxruntime intra-op threads (0: all cores).")
@click.option("--on-error", type=click.Choice(["skip", "fail"]), default="skip", show_default=True)
@click.option(
    "--config",
    "config_path",
    default=None,
    type=click.Path(dir_okay=False, exists=True),
    help="JSON file overriding pipelines/configs/label.json.",
)
@click.option(
    "--set",
    "overrides",
    multiple=True,
    metavar="KEY=VALUE",
    help="Override one setting, e.g. --set amg.points_per_side=16 (repeatable).",
)
@click.option("--layout", type=click.Choice(sorted(LAYOUTS)), default=None, help="Override layout detection.")
@click.option("--overwrite", is_flag=True, help="Label scenes again even when their labels are committed.")
def main(
    scans: tuple[str, ...],
    sam_dir: str,
    clip_dir: str,
    out: str,
    frame_stride: int,
    shard: str | None,
    providers: str,
    threads: int,
    on_error: str,
    config_path: str | None,
    overrides: tuple[str, ...],
    layout: str | None,
    overwrite: bool,
) -> None:
    """Label SCANS (scan folders, or folders of them) with the SAM and CLIP bundles into STORE.

    Resumable: scenes whose labels are committed are skipped; a killed run leaves no partial scene."""
    start = time.perf_counter()
    try:
        config = load_label_config(config_path, overrides)
        parse_shard(shard)  # a malformed --shard fails before the bundles load
        sam = SamBundle(sam_dir, providers, threads)  # bundles are validated before any frame is read
        clip = ClipBundle(clip_dir, providers, threads)
        for bundle in (sam, clip):
            if bundle.inferred:
                click.echo(
                    f"no bundle.json in {bundle.folder}: wrote the inferred one to "
                    f"{write_inferred_bundle_json(bundle)}; check it",
                    err=True,
                )
        folders = scans_in_shard(list(scans), layout, shard)
        store = Store.create(out)
    except (ValueError, BundleError, ScanError, StoreError) as exc:
        click.echo(f"liftgs-label: {exc}", err=True)
        sys.exit(2)
    provenance = {"models": {"sam": sam.hashes(), "clip": clip.hashes()}, "providers": providers}
    done: list[SceneLabelStats] = []
    already = locked = 0
    for folder in tqdm(folders, desc="scenes", unit="scene", disable=len(folders) < 2):
        if store.has_part(folder.name, "labels") and not overwrite:
            already += 1
            continue
        try:
            reader = open_scan(folder, layout)
            done.append(
                label_scan(
                    reader,
                    store,
                    sam,
                    clip,
                    config,
                    frame_stride=frame_stride,
                    on_error=on_error,
                    provenance=provenance,
                    progress=True,  # type: ignore[arg-type]
                    overwrite=overwrite,
                )
            )
        except SceneLockedError as exc:
            click.echo(f"  {folder.name}: skipped, {exc}", err=True)
            locked += 1
        except (ScanError, FrameError) as exc:
            click.echo(f"liftgs-label: {exc} (--on-error fail); committed scenes are intact", err=True)
            sys.exit(1)
        except OSError as exc:
            click.echo(
                f"liftgs-label: writing {folder.name} into {out} failed: {exc}. Committed scenes are intact; "
                "free space or fix permissions and rerun to resume.",
                err=True,
            )
            sys.exit(1)
    labeled = sum(s.labeled for s in done)
    model_s = sum(s.model_s for s in done)
    busy_s = sum(s.total_s for s in done)
    elapsed = time.perf_counter() - start
    click.echo(
        f"labeled {len(done)} scene(s) ({already} already done, {locked} locked elsewhere) in "
        f"{elapsed:.1f} s: {labeled} frames labeled, {sum(len(s.failed) for s in done)} failed, "
        f"{sum(s.invalid_poses for s in done)} skipped for invalid poses; "
        f"{sum(s.segments for s in done) / max(labeled, 1):.1f} segments/frame; "
        f"{labeled / busy_s if busy_s else 0:.2f} frames/s; "
        f"{100 * model_s / busy_s if busy_s else 0:.0f}% of the time in model calls"
    )


if __name__ == "__main__":
    main()
