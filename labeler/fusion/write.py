"""Fused chunks into the store's `points` part."""

from __future__ import annotations

import numpy as np

from liftgs.labeler.fusion.fuse import FusedScene
from liftgs.labeler.scans import ScanReader
from liftgs.schemas.provenance import LabelMapRecord, PointsProvenance
from liftgs.schemas.store import SceneLock, Store


def write_points_part(
    store: Store,
    reader: ScanReader,
    fused: FusedScene,
    stage: str = "fuse",
    label_map: LabelMapRecord | None = None,
    overwrite: bool = False,
    lock: SceneLock | None = None,
) -> None:
    """Commit `fused` as the scene's `points` part (atomic), with one frame-table row per frame, and its
    provenance (schemas.provenance.PointsProvenance: the options `fused` was fused with, which the trainer,
    query and evaluation read the voxel size from; the stage that fused it; the label table that mapped
    its ground-truth labels)."""
    chunks = fused.chunks
    sizes = [len(c.xyz) for c in chunks]
    frame_counts = [len(c.frames) for c in chunks]
    with store.write_part(reader.name, "points", **reader.source(), overwrite=overwrite, lock=lock) as writer:
        writer.write("xyz", np.concatenate([c.xyz for c in chunks]).astype(np.float32).reshape(-1, 3))
        writer.write("rgb", np.concatenate([c.rgb for c in chunks]).astype(np.uint8).reshape(-1, 3))
        writer.write("chunk_offset", np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64))
        writer.write("chunk_kind", np.array([c.kind for c in chunks], np.int8))
        writer.write("chunk_frames_offset", np.concatenate([[0], np.cumsum(frame_counts)]).astype(np.int64))
        writer.write("chunk_frames", np.concatenate([c.frames for c in chunks]).astype(np.int64))
        if chunks[0].gt_instance is not None:
            writer.write("gt_instance", np.concatenate([c.gt_instance for c in chunks]).astype(np.int32))
            writer.write("gt_label", np.concatenate([c.gt_label for c in chunks]).astype(np.int32))
        used = set(fused.frames_used)
        failed = dict(fused.report.failed)
        invalid = dict(fused.report.invalid_poses)
        for record in reader.records:
            if record.index in used:
                writer.record_frame(record.index, record.frame_id, "ok")
            elif record.frame_id in failed:
                writer.record_frame(record.index, record.frame_id, "failed", failed[record.frame_id])
            else:
                writer.record_frame(record.index, record.frame_id, "skipped", "frame stride")
        for k, (frame_id, reason) in enumerate(invalid.items()):
            writer.record_frame(-1 - k, frame_id, "skipped", reason)
        writer.commit(PointsProvenance(fused.options, stage, label_map=label_map).to_json())
