"""Writes scenes with random but well-formed labels and points parts; also a script for the kill test:
`python store_fixtures.py STORE SCENE SLEEP` writes one scene, sleeping SLEEP s per frame."""

from __future__ import annotations

import sys
import time

import numpy as np

from liftgs.schemas.layout import PER_FRAME_ARRAYS
from liftgs.schemas.part_writer import PartWriter
from liftgs.schemas.store import Store

T, H, W, h, w, F = 5, 12, 16, 6, 8, 8


def write_labels(store: Store, scene: str, seed: int = 0, sleep: float = 0.0) -> dict[str, np.ndarray]:
    """A labels part with T frames; returns the arrays written (for round-trip checks)."""
    rng = np.random.default_rng(seed)
    counts = rng.integers(0, 4, T)
    data = {
        "frames/frame_index": np.arange(T, dtype=np.int64) * 2,
        "frames/cam_to_world": np.tile(np.eye(4), (T, 1, 1)) + rng.normal(0, 1e-3, (T, 4, 4)),
        "frames/K_color": np.tile(np.eye(3), (T, 1, 1)) * rng.uniform(1, 2),
        "frames/K_depth": np.tile(np.eye(3), (T, 1, 1)),
        "frames/color": rng.integers(0, 255, (T, H, W, 3), dtype=np.uint8),
        "frames/depth": rng.uniform(0, 4, (T, h, w)).astype(np.float32),
        "semantics": rng.integers(-1, 3, (T, H, W)).astype(np.int32),
        "segments/features": rng.normal(size=(int(counts.sum()), F)).astype(np.float16),
        "segments/frame_offset": np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        "segments/area": rng.integers(1, 100, int(counts.sum())).astype(np.int64),
        "segments/box": rng.uniform(0, 10, (int(counts.sum()), 4)).astype(np.float32),
        "segments/pred_iou": rng.uniform(0.8, 1, int(counts.sum())).astype(np.float32),
        "segments/stability": rng.uniform(0.9, 1, int(counts.sum())).astype(np.float32),
    }
    ids = [f"frame-{2 * t:06d}" for t in range(T)]
    with store.write_part(scene, "labels", source_layout="scannet", source_path=f"/scans/{scene}") as writer:
        apps = {
            k: writer.appender(k, str(data[k].dtype), data[k].shape[1:], chunk_rows=1, shard_rows=2)
            for k in PER_FRAME_ARRAYS
        }
        for t in range(T):
            for k in PER_FRAME_ARRAYS:
                apps[k].append(data[k][t : t + 1])
            writer.record_frame(2 * t, ids[t], "ok", seconds=0.1)
            time.sleep(sleep)
        writer.record_frame(99, "frame-000099", "skipped", "bad pose")
        for k in (
            "frames/frame_index",
            "segments/features",
            "segments/frame_offset",
            "segments/area",
            "segments/box",
            "segments/pred_iou",
            "segments/stability",
        ):
            writer.write(k, data[k])
        writer.write("frames/frame_id", np.array(ids), dtype="str")
        writer.commit({"stage": "test", "seed": seed})
    data["frames/frame_id"] = np.array(ids)
    return data


def fill_points(writer: PartWriter, seed: int = 0) -> dict[str, np.ndarray]:
    """Write a small points part's arrays (3 chunks) into `writer`; returns them."""
    rng = np.random.default_rng(seed)
    sizes = np.array([50, 20, 30])
    frames = [np.array([0, 2, 4, 6, 8]), np.array([0, 2]), np.array([4, 6, 8])]
    data = {
        "xyz": rng.normal(size=(int(sizes.sum()), 3)).astype(np.float32),
        "rgb": rng.integers(0, 255, (int(sizes.sum()), 3), dtype=np.uint8),
        "chunk_offset": np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64),
        "chunk_kind": np.array([0, 1, 1], np.int8),
        "chunk_frames_offset": np.concatenate([[0], np.cumsum([len(f) for f in frames])]).astype(np.int64),
        "chunk_frames": np.concatenate(frames).astype(np.int64),
        "gt_instance": rng.integers(0, 5, int(sizes.sum())).astype(np.int32),
    }
    for k, v in data.items():
        writer.write(k, v)
    return data


def write_points(store: Store, scene: str, seed: int = 0) -> dict[str, np.ndarray]:
    with store.write_part(scene, "points", source_layout="scannet") as writer:
        data = fill_points(writer, seed)
        writer.commit({"voxel": 0.05})
    return data


if __name__ == "__main__":
    write_labels(Store.create(sys.argv[1]), sys.argv[2], sleep=float(sys.argv[3]))
