"""The labeler's two stages over a dataset (what `liftgs-label` and `liftgs-fuse` run): scan folders in,
committed parts in the store out, with the per-scene driver (`labeler.driver`) and a summary at the end.

Everything is checked before the first scene runs: the config, `--shard`, the bundles (validated when
opened) and the scan folders: those raise ValueError, BundleError, ScanError or StoreError. A scene that
fails later raises SceneFailedError or SceneWriteError (labeler.driver); the CLIs turn them into messages.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from liftgs.labeler.bundles import ClipImageTower, SamBundle
from liftgs.labeler.captioner import Captioner, SegmentCaptions, ServerOptions
from liftgs.labeler.config import LabelConfig, load_label_config
from liftgs.labeler.driver import DriverSummary, FrameProgress, run_scenes
from liftgs.labeler.fusion.fuse import FusedScene, FuseOptions, fuse_scan
from liftgs.labeler.fusion.write import write_points_part
from liftgs.labeler.label import LabelOptions, SceneLabelStats, label_scan
from liftgs.labeler.ray_runner import RayOptions, require_ray, run_scenes_on_ray
from liftgs.labeler.scans import OnError, open_scan
from liftgs.labeler.sharding import parse_shard, scans_in_shard
from liftgs.schemas.ply import write_ply
from liftgs.schemas.provenance import LabelsProvenance
from liftgs.schemas.scannet_labels import LabelMap
from liftgs.schemas.store import SceneLock, Store
from liftgs.schemas.text_tower import ClipTextTower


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
            + self.captions_text()
        )

    def captions_text(self) -> str:
        done = self.scenes.done
        captions = sum(s.captions.captions for s in done)
        if not captions:
            return ""
        caption_s = sum(s.caption_s for s in done)
        text = (
            f"; {captions} captions ({captions / caption_s if caption_s else 0:.1f}/s in the captioner, "
            f"{sum(s.captions_cached for s in done)} from the cache, "
            f"{sum(s.captions.empty for s in done)} empty, {sum(s.captions.truncated for s in done)} cut)"
        )
        failures = sum(s.caption_failures for s in done)
        if failures:
            text += (
                f"; {failures} frames failed in the captioner: label again with --overwrite to retry them "
                "(answers so far are cached)"
            )
        return text


@dataclass
class LabelStage:
    """Labels one scene per call (`stage(folder, lock)`, see labeler.driver.run_scene). Picklable: a Ray
    actor gets its own copy and opens the bundles' ONNX sessions on its first scene, once per actor."""

    store_root: Path
    sam_dir: Path
    clip_dir: Path
    config: LabelConfig
    provenance: LabelsProvenance  # the run's models, providers and bundles (label_scan adds the rest)
    options: LabelOptions = field(default_factory=LabelOptions)
    progress: bool = True
    frames: FrameProgress | None = None  # told of each frame (a Ray actor's counter)

    def __post_init__(self) -> None:
        self._models: tuple[SamBundle, ClipImageTower, SegmentCaptions | None] | None = None

    def __getstate__(self) -> dict[str, object]:
        return {**self.__dict__, "_models": None}  # sessions do not travel; each process opens its own

    def use_models(
        self, sam: SamBundle, clip: ClipImageTower, captions: SegmentCaptions | None = None
    ) -> None:
        """Label with sessions this process opened already (a plain run validated the bundles with them)."""
        self._models = (sam, clip, captions)

    def models(self) -> tuple[SamBundle, ClipImageTower, SegmentCaptions | None]:
        if self._models is None:
            o = self.options
            self._models = (
                SamBundle(self.sam_dir, o.providers, o.threads),
                ClipImageTower(self.clip_dir, o.providers, o.threads),
                open_captions(o.captioner, self.clip_dir, self.config, o.server, o.providers, o.threads),
            )
        return self._models

    def __call__(self, folder: Path, lock: SceneLock) -> SceneLabelStats:
        sam, clip, captions = self.models()
        return label_scan(
            open_scan(folder, self.options.layout),
            Store.open(self.store_root),
            sam,
            clip,
            self.config,
            self.options,
            provenance=self.provenance,
            progress=self.progress,
            lock=lock,
            captions=captions,
            frames=self.frames,
        )


def open_captions(
    spec: str | None,
    clip_dir: Path,
    config: LabelConfig,
    server: ServerOptions | None,
    providers: str = "cpu",
    threads: int = 0,
) -> SegmentCaptions | None:
    """The captioner `spec` names (None: no captions) with the CLIP bundle's text tower."""
    if spec is None:
        return None
    return SegmentCaptions(
        Captioner(spec, config.caption, server, providers, threads), ClipTextTower(clip_dir, threads)
    )


def label_scenes(
    scans: list[str],
    out: str | Path,
    sam_dir: str | Path,
    clip_dir: str | Path,
    options: LabelOptions | None = None,
    *,
    shard: str | None = None,
    config_path: str | None = None,
    overrides: tuple[str, ...] = (),
    ray: RayOptions | None = None,
    log: Callable[[str], None] = _quiet,
) -> LabelSummary:
    """Label the scans (scan folders, or folders of them) with the SAM and CLIP bundles into the store at
    `out` (created when missing), in this process or, with `ray`, on Ray actors (labeler.ray_runner).
    With `options.captioner` (a bundle folder or server URL) every segment also gets a caption and its
    CLIP text embedding. Resumable: scenes whose labels are committed are skipped."""
    start = time.perf_counter()
    options = options or LabelOptions()
    config = load_label_config(config_path, overrides)
    parse_shard(shard)  # a malformed --shard fails before the bundles load
    if ray is not None:
        require_ray()  # before anything loads
        options = replace(options, providers=ray.providers(options.providers))
    # bundles are validated here, before any frame is read (a Ray run's actors open their own sessions)
    here = replace(options, providers="cpu", threads=1) if ray else options  # this process's sessions
    sam = SamBundle(sam_dir, here.providers, here.threads)
    clip = ClipImageTower(clip_dir, here.providers, here.threads)
    captions = open_captions(
        options.captioner, Path(clip_dir), config, options.server, here.providers, here.threads
    )
    settings = {"sam": asdict(sam.spec), "clip": clip.bundle_settings()}  # as the sessions run them
    for bundle, name in ((sam, "sam"), (clip, "clip")):
        if bundle.inferred:
            log(
                f"no bundle.json in {bundle.folder}: using the settings inferred from the ONNX signatures "
                f"(recorded in the store's provenance): {settings[name]}"
            )
    folders = scans_in_shard(list(scans), options.layout, shard)
    store = Store.create(out)
    provenance = LabelsProvenance(
        models={"sam": sam.hashes(), "clip": clip.hashes()}, providers=options.providers, bundles=settings
    )
    if ray is None:
        stage = LabelStage(store.root, Path(sam_dir), Path(clip_dir), config, provenance, options)
        stage.use_models(sam, clip, captions)
        scenes = run_scenes(
            folders, store, "labels", stage, overwrite=options.overwrite, on_error=options.on_error, log=log
        )
    else:
        del sam, clip, captions
        actor = replace(options, threads=options.threads or ray.threads_per_actor())
        stage = LabelStage(
            store.root, Path(sam_dir), Path(clip_dir), config, provenance, actor, progress=False
        )
        scenes = run_scenes_on_ray(
            folders,
            store,
            "labels",
            stage,
            ray,
            overwrite=options.overwrite,
            on_error=options.on_error,
            layout=options.layout,
            frame_stride=options.frame_stride,
            log=log,
        )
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


@dataclass
class FuseStage:
    """Fuses one scene per call (`stage(folder, lock)`, see labeler.driver.run_scene); picklable."""

    store_root: Path
    options: FuseOptions
    ply_dir: Path | None = None
    layout: str | None = None
    on_error: OnError = "skip"
    overwrite: bool = False
    label_map: LabelMap | None = None
    progress: bool = True
    frames: FrameProgress | None = None  # told of each frame (a Ray actor's counter)

    def __call__(self, folder: Path, lock: SceneLock) -> FusedScene:
        reader = open_scan(folder, self.layout)
        reader.label_map = self.label_map
        fused = fuse_scan(
            reader, self.options, on_error=self.on_error, progress=self.progress, frames=self.frames
        )
        store = Store.open(self.store_root)
        label_map = None if self.label_map is None else self.label_map.record()
        write_points_part(store, reader, fused, "fuse", label_map, overwrite=self.overwrite, lock=lock)
        if self.ply_dir:
            write_ply(self.ply_dir / f"{folder.name}.ply", fused.chunks[0].xyz, fused.chunks[0].rgb)
        return fused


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
    ray: RayOptions | None = None,
    log: Callable[[str], None] = _quiet,
) -> FuseSummary:
    """Fuse the depth of the scans into the store's `points` part (and a PLY per scene into `ply_dir`), in
    this process or, with `ray`, on Ray actors; `label_map` maps the scans' raw label ids (ScanNet's label
    table) before they reach `gt_label`. Resumable: scenes whose points are committed are skipped."""
    start = time.perf_counter()
    if ray is not None:
        require_ray()
    folders = scans_in_shard(list(scans), layout, shard)
    store = Store.create(out)
    stage = FuseStage(
        store.root,
        options,
        ply_dir=Path(ply_dir) if ply_dir else None,
        layout=layout,
        on_error=on_error,
        overwrite=overwrite,
        label_map=label_map,
        progress=ray is None,
    )
    if ray is None:
        scenes = run_scenes(folders, store, "points", stage, overwrite=overwrite, on_error=on_error, log=log)
    else:
        scenes = run_scenes_on_ray(
            folders,
            store,
            "points",
            stage,
            ray,
            overwrite=overwrite,
            on_error=on_error,
            layout=layout,
            frame_stride=options.frame_stride,
            log=log,
        )
    return FuseSummary(scenes, time.perf_counter() - start)
