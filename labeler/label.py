"""Label one scan into the store's `labels` part: frames, Semantics and Index2Semantics.

Frames are decoded by a background thread pool while the models run in the calling thread; the part is
committed atomically at the end, so a killed job leaves nothing visible and a rerun labels the scene again.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from liftgs.labeler.amg import MaskGenerator
from liftgs.labeler.bundles import ClipImageTower, SamBundle
from liftgs.labeler.captioner import (
    CaptionCache,
    CaptionerError,
    FrameCaptions,
    SegmentCaptions,
    ServerOptions,
)
from liftgs.labeler.config import LabelConfig
from liftgs.labeler.driver import FrameProgress, SceneGaveUpError
from liftgs.labeler.scans import FrameError, FrameRecord, OnError, ScanReader, prefetch_frames
from liftgs.labeler.segments import FrameSegments, frame_segments
from liftgs.schemas.captions import CaptionCounts
from liftgs.schemas.frame import Frame, scale_intrinsics
from liftgs.schemas.layout import LABELS, PER_FRAME_ARRAYS, empty_row_shape
from liftgs.schemas.part_writer import PartWriter
from liftgs.schemas.provenance import LabelsProvenance
from liftgs.schemas.store import SceneLock, Store

SEGMENT_FIELDS = ("features", "area", "box", "pred_iou", "stability")  # FrameSegments -> segments/<name>


@dataclass
class SceneLabelStats:
    scene: str
    labeled: int = 0
    failed: list[tuple[str, str]] = field(default_factory=list)
    invalid_poses: int = 0
    segments: int = 0
    model_s: float = 0.0
    total_s: float = 0.0
    captions: CaptionCounts = field(default_factory=CaptionCounts)
    caption_s: float = 0.0
    captions_cached: int = 0
    caption_failures: int = 0


def label_resolution(frame: Frame, max_side: int) -> tuple[np.ndarray, np.ndarray]:
    """Colour at the labeling resolution and its intrinsics: (rgb [h,w,3] uint8, K [3,3])."""
    w, h = frame.color_size
    if max_side <= 0 or max(w, h) <= max_side:
        return frame.color, frame.K_color
    scale = max_side / max(w, h)
    size = (round(w * scale), round(h * scale))
    return cv2.resize(frame.color, size, interpolation=cv2.INTER_AREA), scale_intrinsics(
        frame.K_color, (w, h), size
    )


@dataclass(frozen=True)
class LabelOptions:
    """How a labeling run reads its scans and writes their labels: liftgs-label's run options, relayed
    as one value (labeler.jobs.label_scenes -> LabelStage -> label_scan)."""

    frame_stride: int = 1  # label every n-th frame of a scan
    on_error: OnError = "skip"  # an unreadable frame: "skip" it (recorded in the frame table) or "fail"
    overwrite: bool = False  # label scenes whose labels are committed again
    layout: str | None = None  # the scan layout (labeler.scans); None: detected per folder
    providers: str = "cpu"  # onnxruntime execution providers (labeler.bundles)
    threads: int = 0  # intra-op threads per session; 0: the cores this process may use (schemas.cpu)
    captioner: str | None = None  # a captioner bundle folder or server URL (labeler.captioner)
    server: ServerOptions | None = None  # a captioner server's model, concurrency, retries, timeout


class _FrameFailedError(Exception):
    """A frame that cannot be labeled: `reason` goes to the frame table; `error` is raised under
    --on-error fail; `captioner` when the captioner (not the scan) failed."""

    def __init__(self, reason: str, error: Exception, captioner: bool = False) -> None:
        super().__init__(reason)
        self.reason, self.error, self.captioner = reason, error, captioner


@dataclass
class _LabeledFrame:
    """One frame's labels: colour at the labeling resolution [h,w,3] uint8 and its K [3,3], the
    segments, and with a captioner their captions and text embeddings [S,F] float16."""

    frame: Frame
    rgb: np.ndarray
    K: np.ndarray
    segments: FrameSegments
    captions: FrameCaptions | None = None
    caption_features: np.ndarray | None = None


@dataclass
class _FrameLabeler:
    """The models' steps on one decoded frame: resize, SAM masks, CLIP features, then captions."""

    generator: MaskGenerator
    clip: ClipImageTower
    config: LabelConfig
    captions: SegmentCaptions | None
    cache: CaptionCache | None

    def label(self, record: FrameRecord, item: Frame | FrameError, stats: SceneLabelStats) -> _LabeledFrame:
        if isinstance(item, FrameError):
            raise _FrameFailedError(str(item), item)
        labeled = self.segment(item, stats)
        if self.captions is not None:
            self.caption(record, labeled, stats)
        return labeled

    def segment(self, frame: Frame, stats: SceneLabelStats) -> _LabeledFrame:
        timings = self.generator.timings
        before = timings.encoder_s + timings.decoder_s
        rgb, K = label_resolution(frame, self.config.max_side)
        masks = self.generator.generate(rgb)
        segs, clip_s = frame_segments(
            rgb,
            masks,
            self.clip,
            min_pixels=self.config.min_segment_pixels,
            margin=self.config.crop_margin,
            batch=self.config.clip_batch,
        )
        stats.model_s += timings.encoder_s + timings.decoder_s - before + clip_s
        return _LabeledFrame(frame, rgb, K, segs)

    def caption(self, record: FrameRecord, labeled: _LabeledFrame, stats: SceneLabelStats) -> None:
        assert self.captions is not None
        try:
            said, embedded = self.captions.frame(
                labeled.rgb, labeled.segments.semantics, labeled.segments.box, self.cache
            )
        except CaptionerError as exc:
            reason = f"captioner: {exc}"
            raise _FrameFailedError(reason, FrameError(record.frame_id, reason), captioner=True) from None
        stats.captions.add(said.counts)
        stats.caption_s += said.model_s
        stats.model_s += said.model_s
        stats.captions_cached += said.cached
        labeled.captions, labeled.caption_features = said, embedded


@dataclass
class _LabelRows:
    """What a scene's labels part gathers frame by frame: the per-frame arrays appended as they come,
    the segment table and frame ids kept until `write` (the part is committed after)."""

    with_captions: bool
    appenders: dict[str, Any] = field(default_factory=dict)
    offsets: list[int] = field(default_factory=lambda: [0])
    segments: dict[str, list[Any]] = field(default_factory=dict)
    frame_index: list[int] = field(default_factory=list)
    frame_ids: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        keys = [*SEGMENT_FIELDS, *(("caption", "caption_features") if self.with_captions else ())]
        self.segments = {k: [] for k in keys}

    def add(self, writer: PartWriter, record: FrameRecord, labeled: _LabeledFrame) -> None:
        frame, segs = labeled.frame, labeled.segments
        rows = {
            "frames/cam_to_world": frame.cam_to_world,
            "frames/K_color": labeled.K,
            "frames/K_depth": frame.K_depth,
            "frames/color": labeled.rgb,
            "frames/depth": frame.depth,
            "semantics": segs.semantics,
        }
        for name in PER_FRAME_ARRAYS:
            if name not in self.appenders:
                value = rows[name]
                self.appenders[name] = writer.appender(
                    name, str(value.dtype), value.shape, chunk_rows=1, shard_rows=16
                )
            self.appenders[name].append(rows[name][None])
        for key in SEGMENT_FIELDS:
            self.segments[key].append(getattr(segs, key))
        if self.with_captions:
            assert labeled.captions is not None
            self.segments["caption"].append(labeled.captions.captions)
            self.segments["caption_features"].append(labeled.caption_features)
        self.offsets.append(self.offsets[-1] + len(segs.features))
        self.frame_index.append(record.index)
        self.frame_ids.append(record.frame_id)

    def write(self, writer: PartWriter, embed_dim: int) -> None:
        if not self.appenders:  # no frame could be read: keep the layout's ranks with empty arrays
            for name in PER_FRAME_ARRAYS:
                spec = LABELS[name]
                writer.appender(name, spec.dtype, empty_row_shape(spec))
        writer.write("frames/frame_index", np.asarray(self.frame_index, LABELS["frames/frame_index"].dtype))
        writer.write("frames/frame_id", np.asarray(self.frame_ids), dtype="str")
        writer.write("segments/frame_offset", np.asarray(self.offsets, LABELS["segments/frame_offset"].dtype))
        for key, parts in self.segments.items():
            spec = LABELS[f"segments/{key}"]
            if key == "caption":
                writer.write("segments/caption", [c for p in parts for c in p], dtype="str")
                continue
            wide = key in ("features", "caption_features")
            empty = (0, embed_dim) if wide else (0, *empty_row_shape(spec))
            writer.write(f"segments/{key}", _cat(parts, empty, spec.dtype))


def label_scan(
    reader: ScanReader,
    store: Store,
    sam: SamBundle,
    clip: ClipImageTower,
    config: LabelConfig,
    options: LabelOptions = LabelOptions(),
    *,
    provenance: LabelsProvenance | None = None,
    progress: bool = False,
    lock: SceneLock | None = None,
    captions: SegmentCaptions | None = None,
    frames: FrameProgress | None = None,
) -> SceneLabelStats:
    """Label every `options.frame_stride`-th frame of `reader` and commit the scene's labels part
    (`lock`: the scene's lock when the caller holds it, see Store.write_part). With `captions`, every
    segment also gets a caption and its CLIP text embedding; a frame the captioner cannot answer fails
    (its reason in the frame table) like an unreadable one, and a scene where it answered no frame at all
    is not committed (SceneGaveUpError: a dead server must not replace good labels with empty ones)."""
    start = time.perf_counter()
    stats = SceneLabelStats(reader.name, invalid_poses=len(reader.invalid_poses))
    cache = None
    if captions is not None and captions.uses_cache:
        cache = CaptionCache(store.cache_file("captions", reader.name))
    labeler = _FrameLabeler(MaskGenerator(sam, config.amg), clip, config, captions, cache)
    records = reader.records[:: max(1, options.frame_stride)]
    source = reader.source()
    with store.write_part(reader.name, "labels", **source, overwrite=options.overwrite, lock=lock) as writer:
        rows = _LabelRows(with_captions=captions is not None)
        desc = f"label {reader.name}"
        with tqdm(total=len(records), desc=desc, unit="frame", leave=False, disable=not progress) as bar:
            for record, item in prefetch_frames(reader, records, workers=2, ahead=config.prefetch):
                bar.update(1)
                if frames is not None:
                    frames.update(1)
                t0 = time.perf_counter()
                try:
                    labeled = labeler.label(record, item, stats)
                except _FrameFailedError as failed:
                    if options.on_error == "fail":
                        raise failed.error from None
                    stats.failed.append((record.frame_id, failed.reason))
                    stats.caption_failures += failed.captioner
                    writer.record_frame(record.index, record.frame_id, "failed", failed.reason)
                    continue
                rows.add(writer, record, labeled)
                stats.labeled += 1
                stats.segments += len(labeled.segments.features)
                writer.record_frame(record.index, record.frame_id, "ok", seconds=time.perf_counter() - t0)
        if stats.caption_failures and not stats.labeled:
            raise SceneGaveUpError(
                f"the captioner answered none of its frames ({stats.failed[-1][1]}); nothing was "
                "committed, answers so far are cached"
            )
        for frame_id, reason in reader.invalid_poses:
            writer.record_frame(-1, frame_id, "skipped", reason)
        rows.write(writer, clip.spec.embed_dim)
        if captions is not None:
            store.raise_schema(2)  # readers of version 1 would ignore the captions
        writer.commit(_label_provenance(config, options, provenance, captions, stats).to_json())
    stats.total_s = time.perf_counter() - start
    return stats


def _label_provenance(
    config: LabelConfig,
    options: LabelOptions,
    provenance: LabelsProvenance | None,
    captions: SegmentCaptions | None,
    stats: SceneLabelStats,
) -> LabelsProvenance:
    """The labels part's provenance: the run's (`provenance`: models, providers, bundles) with this
    scene's label config and frame stride, and with captions the captioner and its counts."""
    captioner = None
    if captions is not None:
        captioner = {
            **captions.identity(),
            "captions": stats.captions.captions,
            "empty": stats.captions.empty,
            "truncated": stats.captions.truncated,
            "cached": stats.captions_cached,
        }
    return replace(
        provenance or LabelsProvenance(),
        config=config.to_dict(),
        frame_stride=options.frame_stride,
        captioner=captioner,
    )


def _cat(parts: list[np.ndarray], empty_shape: tuple[int, ...], dtype: str) -> np.ndarray:
    return np.concatenate(parts).astype(dtype) if parts else np.zeros(empty_shape, dtype)
