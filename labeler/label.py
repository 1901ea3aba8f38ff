"""Label one scan into the store's `labels` part: frames, Semantics and Index2Semantics.

Frames are decoded by a background thread pool while the models run in the calling thread; the part is
committed atomically at the end, so a killed job leaves nothing visible and a rerun labels the scene again.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from liftgs.labeler.amg import MaskGenerator
from liftgs.labeler.bundles import ClipImageTower, SamBundle
from liftgs.labeler.captioner import CaptionCache, CaptionerError, SegmentCaptions
from liftgs.labeler.config import LabelConfig
from liftgs.labeler.driver import FrameProgress, SceneGaveUpError
from liftgs.labeler.scans import FrameError, FrameRecord, OnError, ScanReader
from liftgs.labeler.segments import frame_segments
from liftgs.schemas import TOOL_VERSION
from liftgs.schemas.captions import CaptionCounts
from liftgs.schemas.frame import Frame, scale_intrinsics
from liftgs.schemas.layout import LABELS, PER_FRAME_ARRAYS, empty_row_shape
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


def _prefetch(
    reader: ScanReader, records: list[FrameRecord], workers: int, ahead: int
) -> Iterator[tuple[FrameRecord, Frame | FrameError]]:
    """Decoded frames in order, `ahead` of the consumer, decoded by `workers` threads."""
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        pending: list[tuple[FrameRecord, Future[Frame]]] = []
        it = iter(records)
        for record in it:
            pending.append((record, pool.submit(reader.load, record)))
            if len(pending) >= ahead:
                break
        while pending:
            record, future = pending.pop(0)
            nxt = next(it, None)
            if nxt is not None:
                pending.append((nxt, pool.submit(reader.load, nxt)))
            try:
                yield record, future.result()
            except FrameError as exc:
                yield record, exc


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


def label_scan(
    reader: ScanReader,
    store: Store,
    sam: SamBundle,
    clip: ClipImageTower,
    config: LabelConfig,
    *,
    frame_stride: int = 1,
    on_error: OnError = "skip",
    provenance: dict[str, Any] | None = None,
    progress: bool = False,
    overwrite: bool = False,
    lock: SceneLock | None = None,
    captions: SegmentCaptions | None = None,
    frames: FrameProgress | None = None,
) -> SceneLabelStats:
    """Label every `frame_stride`-th frame of `reader` and commit the scene's labels part (`lock`: the
    scene's lock when the caller holds it, see Store.write_part). With `captions`, every segment also
    gets a caption and its CLIP text embedding; a frame the captioner cannot answer fails (its reason in
    the frame table) like an unreadable one, and a scene where it answered no frame at all is not
    committed (SceneGaveUpError: a dead server must not replace good labels with empty ones)."""
    start = time.perf_counter()
    stats = SceneLabelStats(reader.name, invalid_poses=len(reader.invalid_poses))
    generator = MaskGenerator(sam, config.amg)
    records = reader.records[:: max(1, frame_stride)]
    cache = None
    if captions is not None and captions.uses_cache:
        cache = CaptionCache(store.cache_file("captions", reader.name))
    with store.write_part(reader.name, "labels", **reader.source(), overwrite=overwrite, lock=lock) as writer:
        appenders: dict[str, Any] = {}
        offsets = [0]
        keys = [*SEGMENT_FIELDS, *(("caption", "caption_features") if captions is not None else ())]
        seg_rows: dict[str, list[Any]] = {k: [] for k in keys}
        frame_index, frame_ids = [], []
        bar = tqdm(
            total=len(records), desc=f"label {reader.name}", unit="frame", leave=False, disable=not progress
        )
        for record, item in _prefetch(reader, records, workers=2, ahead=config.prefetch):
            bar.update(1)
            if frames is not None:
                frames.update(1)
            if isinstance(item, FrameError):
                if on_error == "fail":
                    raise item
                stats.failed.append((record.frame_id, str(item)))
                writer.record_frame(record.index, record.frame_id, "failed", str(item))
                continue
            t0 = time.perf_counter()
            before = generator.timings.encoder_s + generator.timings.decoder_s
            rgb, K = label_resolution(item, config.max_side)
            masks = generator.generate(rgb)
            segs, clip_s = frame_segments(
                rgb,
                masks,
                clip,
                min_pixels=config.min_segment_pixels,
                margin=config.crop_margin,
                batch=config.clip_batch,
            )
            stats.model_s += generator.timings.encoder_s + generator.timings.decoder_s - before + clip_s
            if captions is not None:
                try:
                    said, embedded = captions.frame(rgb, segs.semantics, segs.box, cache)
                except CaptionerError as exc:
                    if on_error == "fail":
                        raise FrameError(record.frame_id, f"captioner: {exc}") from None
                    stats.failed.append((record.frame_id, f"captioner: {exc}"))
                    stats.caption_failures += 1
                    writer.record_frame(record.index, record.frame_id, "failed", f"captioner: {exc}")
                    continue
                stats.captions.add(said.counts)
                stats.caption_s += said.model_s
                stats.model_s += said.model_s
                stats.captions_cached += said.cached
                seg_rows["caption"].append(said.captions)
                seg_rows["caption_features"].append(embedded)
            rows = {
                "frames/cam_to_world": item.cam_to_world,
                "frames/K_color": K,
                "frames/K_depth": item.K_depth,
                "frames/color": rgb,
                "frames/depth": item.depth,
                "semantics": segs.semantics,
            }
            for name in PER_FRAME_ARRAYS:
                if name not in appenders:
                    value = rows[name]
                    appenders[name] = writer.appender(
                        name, str(value.dtype), value.shape, chunk_rows=1, shard_rows=16
                    )
                appenders[name].append(rows[name][None])
            for key in SEGMENT_FIELDS:
                seg_rows[key].append(getattr(segs, key))
            offsets.append(offsets[-1] + len(segs.features))
            frame_index.append(record.index)
            frame_ids.append(record.frame_id)
            stats.labeled += 1
            stats.segments += len(segs.features)
            writer.record_frame(record.index, record.frame_id, "ok", seconds=time.perf_counter() - t0)
        bar.close()
        if stats.caption_failures and not stats.labeled:
            raise SceneGaveUpError(
                f"the captioner answered none of its frames ({stats.failed[-1][1]}); nothing was "
                "committed, answers so far are cached"
            )
        for frame_id, reason in reader.invalid_poses:
            writer.record_frame(-1, frame_id, "skipped", reason)
        if not appenders:  # no frame could be read: keep the layout's ranks with empty arrays
            for name in PER_FRAME_ARRAYS:
                spec = LABELS[name]
                writer.appender(name, spec.dtype, empty_row_shape(spec))
        writer.write("frames/frame_index", np.asarray(frame_index, LABELS["frames/frame_index"].dtype))
        writer.write("frames/frame_id", np.asarray(frame_ids), dtype="str")
        writer.write("segments/frame_offset", np.asarray(offsets, LABELS["segments/frame_offset"].dtype))
        for key, parts in seg_rows.items():
            spec = LABELS[f"segments/{key}"]
            if key == "caption":
                writer.write("segments/caption", [c for p in parts for c in p], dtype="str")
                continue
            wide = key in ("features", "caption_features")
            empty = (0, clip.spec.embed_dim) if wide else (0, *empty_row_shape(spec))
            writer.write(f"segments/{key}", _cat(parts, empty, spec.dtype))
        if captions is not None:
            store.raise_schema(2)  # readers of version 1 would ignore the captions
            provenance = {
                **(provenance or {}),
                "captioner": {
                    **captions.identity(),
                    "captions": stats.captions.captions,
                    "empty": stats.captions.empty,
                    "truncated": stats.captions.truncated,
                    "cached": stats.captions_cached,
                },
            }
        writer.commit(
            {
                "stage": "label",
                "tool_version": TOOL_VERSION,
                "frame_stride": frame_stride,
                "config": config.to_dict(),
                **(provenance or {}),
            }
        )
    stats.total_s = time.perf_counter() - start
    return stats


def _cat(parts: list[np.ndarray], empty_shape: tuple[int, ...], dtype: str) -> np.ndarray:
    return np.concatenate(parts).astype(dtype) if parts else np.zeros(empty_shape, dtype)
