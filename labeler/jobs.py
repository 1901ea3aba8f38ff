"""The labeler's two stages over a dataset (what `liftgs-label` and `liftgs-fuse` run): scan folders in,
committed parts in the store out, with the per-scene driver (`labeler.driver`) and a summary at the end.

Everything is checked before the first scene runs: the config, `--shard`, the bundles (validated when
opened) and the scan folders: those raise ValueError, BundleError, ScanError or StoreError. A scene that
fails later raises SceneFailedError or SceneWriteError (labeler.driver); the CLIs turn them into messages.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

from labeler.bundles import ClipImageTower, SamBundle
from labeler.config import load_label_config
from labeler.driver import DriverSummary, run_scenes
from labeler.fusion.fuse import FusedScene, FuseOptions, fuse_scan
from labeler.fusion.write import write_points_part
from labeler.label import SceneLabelStats, label_scan
from labeler.scans import OnError, open_scan
from labeler.sharding import parse_shard, scans_in_shard
from schemas import TOOL_VERSION
from schemas.ply import write_ply
from schemas.scannet_labels import LabelMap
from schemas.store import SceneLock, Store


def _quiet(_: str) -> None:
    return None


@dataclass
class LabelSummary:
    scenes: DriverSummary[SceneLabelStats]
    seconds: float

    def text(self) -> str:
        done = self.scenes.done
        labeled = sum(s.labeled for s in done)
        model_s = sum(s.model_s for s in done)
        busy_s = sum(s.total_s for s in done)
        return (
            f"labeled {len(done)} scene(s) ({self.scenes.skipped_text()}) in {self.seconds:.1f} s: "
            f"{labeled} frames labeled, "
            f"{sum(len(s.failed) for s in done)} failed, "
            f"{sum(s.invalid_poses for s in done)} skipped for invalid poses; "
            f"{sum(s.segments for s in done) / max(labeled, 1):.1f} segments/frame; "
            f"{labeled / busy_s if busy_s else 0:.2f} frames/s; "
            f"{100 * model_s / busy_s if busy_s else 0:.0f}% of the time in model calls"
        )


def label_scenes(
    scans: list[str],
    out: str | Path,
    sam_dir: str | Path,
    clip_dir: str | Path,
    *,
    frame_stride: int = 1,
    shard: str | None = None,
    providers: str = "cpu",
    threads: int = 0,
    on_error: OnError = "skip",
    config_path: str | None = None,
    overrides: tuple[str, ...] = (),
    layout: str | None = None,
    overwrite: bool = False,
    log: Callable[[str], None] = _quiet,
) -> LabelSummary:
    """Label the scans (scan folders, or folders of them) with the SAM and CLIP bundles into the store at
    `out` (created when missing). Resumable: scenes whose labels are committed are skipped."""
    start = time.perf_counter()
    config = load_label_config(config_path, overrides)
    parse_shard(shard)  # a malformed --shard fails before the bundles load
    sam = SamBundle(sam_dir, providers, threads)  # bundles are validated before any frame is read
    clip = ClipImageTower(clip_dir, providers, threads)
    for bundle in (sam, clip):
        if bundle.inferred:
            log(
                f"no bundle.json in {bundle.folder}: using the settings inferred from the ONNX signatures "
                f"(recorded in the store's provenance): {asdict(bundle.spec)}"
            )
    folders = scans_in_shard(list(scans), layout, shard)
    store = Store.create(out)
    provenance = {
        "models": {"sam": sam.hashes(), "clip": clip.hashes()},
        "providers": providers,
        "bundles": {"sam": asdict(sam.spec), "clip": asdict(clip.spec)},
    }

    def label_one(folder: Path, lock: SceneLock) -> SceneLabelStats:
        return label_scan(
            open_scan(folder, layout),
            store,
            sam,
            clip,
            config,
            frame_stride=frame_stride,
            on_error=on_error,
            provenance=provenance,
            progress=True,
            overwrite=overwrite,
            lock=lock,
        )

    scenes = run_scenes(folders, store, "labels", label_one, overwrite=overwrite, on_error=on_error, log=log)
    return LabelSummary(scenes, time.perf_counter() - start)


def bundle_settings(
    sam_dir: str | Path, clip_dir: str | Path, providers: str = "cpu", threads: int = 0
) -> dict[str, dict[str, object]]:
    """{"sam": ..., "clip": ...}: each bundle's settings as the labeler uses them (names and convention
    found from the ONNX signatures where a folder has no bundle.json), ready to save as its bundle.json."""
    sam = SamBundle(sam_dir, providers, threads)
    clip = ClipImageTower(clip_dir, providers, threads)
    return {"sam": asdict(sam.spec), "clip": clip.bundle_settings()}


@dataclass
class FuseSummary:
    scenes: DriverSummary[FusedScene]
    seconds: float

    def text(self) -> str:
        done = self.scenes.done
        points_in = sum(f.points_in for f in done)
        fuse_s = sum(f.seconds for f in done)
        rate = points_in / fuse_s if fuse_s else 0.0
        return (
            f"fused {len(done)} scene(s) ({self.scenes.skipped_text()}) in {self.seconds:.1f} s: "
            f"{sum(f.report.frames_read for f in done)} frames used, "
            f"{sum(len(f.report.invalid_poses) for f in done)} skipped for invalid poses, "
            f"{sum(len(f.report.failed) for f in done)} failed to read; {points_in:,} points -> "
            f"{sum(len(f.chunks[0].xyz) for f in done):,} voxels in scene clouds, "
            f"{sum(len(f.chunks) for f in done)} chunks, {rate:,.0f} points/s"
        )


def fuse_scenes(
    scans: list[str],
    out: str | Path,
    options: FuseOptions,
    *,
    shard: str | None = None,
    ply_dir: str | Path | None = None,
    layout: str | None = None,
    on_error: OnError = "skip",
    overwrite: bool = False,
    label_map: LabelMap | None = None,
    log: Callable[[str], None] = _quiet,
) -> FuseSummary:
    """Fuse the depth of the scans into the store's `points` part (and a PLY per scene into `ply_dir`);
    `label_map` maps the scans' raw label ids (ScanNet's label table) before they reach `gt_label`.
    Resumable: scenes whose points are committed are skipped."""
    start = time.perf_counter()
    folders = scans_in_shard(list(scans), layout, shard)
    store = Store.create(out)
    provenance: dict[str, object] = {"stage": "fuse", "tool_version": TOOL_VERSION}
    if label_map is not None:
        provenance["label_map"] = label_map.provenance()

    def fuse_one(folder: Path, lock: SceneLock) -> FusedScene:
        reader = open_scan(folder, layout)
        reader.label_map = label_map
        fused = fuse_scan(reader, options, on_error=on_error, progress=True)
        write_points_part(store, reader, fused, provenance, overwrite=overwrite, lock=lock)
        if ply_dir:
            write_ply(Path(ply_dir) / f"{folder.name}.ply", fused.chunks[0].xyz, fused.chunks[0].rgb)
        return fused

    scenes = run_scenes(folders, store, "points", fuse_one, overwrite=overwrite, on_error=on_error, log=log)
    return FuseSummary(scenes, time.perf_counter() - start)
