"""Depth fusion (paper appendix A.1): unproject frames, voxelise at 5 cm, cut chunks tied to their frames.

Chunk 0 is the whole-scene cloud (evaluation and queries); chunks 1.. are windows of consecutive used
frames (training). A frame sees a chunk when at least `min_visible` of the chunk's points (a fraction)
project inside the frame's depth image in front of the camera and agree with its depth within
`depth_tolerance` metres.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from labeler.fusion.voxel import VoxelAccumulator, VoxelCloud
from labeler.scans import OnError, ScanReader, ScanReport, iter_frames
from schemas.frame import Frame, unproject_depth

LABEL_BASE = 1 << 16  # instance and label ids vote jointly as instance * LABEL_BASE + label


@dataclass(frozen=True)
class FuseOptions:
    voxel: float = 0.05
    frame_stride: int = 1
    depth_min: float = 0.1
    depth_max: float = 6.0
    window: int = 0  # frames per training window; 0 = no windows
    window_stride: int = 0  # 0 = window // 2
    min_visible: float = 0.1
    depth_tolerance: float = 0.1


@dataclass
class FusedChunk:
    """xyz [P,3] float32, rgb [P,3] uint8, frames [k] int64 frame indices that see it, kind 0/1,
    gt_instance / gt_label [P] int32 or None."""

    xyz: np.ndarray
    rgb: np.ndarray
    frames: np.ndarray
    kind: int
    gt_instance: np.ndarray | None = None
    gt_label: np.ndarray | None = None


@dataclass
class FusedScene:
    chunks: list[FusedChunk]
    report: ScanReport
    frames_used: list[int] = field(default_factory=list)
    points_in: int = 0
    seconds: float = 0.0


@dataclass(frozen=True)
class _ViewGeometry:
    """What the visibility test needs of a frame: depth [h,w], K_depth [3,3], world_to_cam [4,4]."""

    index: int
    depth: np.ndarray
    K: np.ndarray
    world_to_cam: np.ndarray


def frame_points(frame: Frame, opts: FuseOptions) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """World points of a frame's valid depth, colours sampled from the colour image where each point
    projects, and the joint instance/label vote of its depth pixel (None without 2D ground truth).

    Returns (xyz [N,3] float64, rgb [N,3] float64 0-255, votes [N] int64 or None)."""
    depth = np.where((frame.depth >= opts.depth_min) & (frame.depth <= opts.depth_max), frame.depth, 0.0)
    xyz, idx = unproject_depth(depth.astype(np.float32), frame.K_depth, frame.cam_to_world)
    if len(xyz) == 0:
        return xyz, np.zeros((0, 3)), None
    world_to_cam = np.linalg.inv(frame.cam_to_world)
    cam = xyz @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
    uv = cam @ frame.K_color.T
    u = np.rint(uv[:, 0] / uv[:, 2]).astype(np.int64)
    v = np.rint(uv[:, 1] / uv[:, 2]).astype(np.int64)
    h, w = frame.color.shape[:2]
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    xyz, idx, u, v = xyz[inside], idx[inside], u[inside], v[inside]
    rgb = frame.color[v, u].astype(np.float64)
    votes = None
    if frame.instance is not None:
        inst = frame.instance.reshape(-1)[idx].astype(np.int64)
        label = frame.label.reshape(-1)[idx].astype(np.int64) if frame.label is not None else 0
        votes = inst * LABEL_BASE + label
    return xyz, rgb, votes


def visible_frames(xyz: np.ndarray, views: list[_ViewGeometry], opts: FuseOptions) -> np.ndarray:
    """[k] int64 indices of the views that see at least `min_visible` of the points xyz [P,3]."""
    if len(xyz) == 0:
        return np.zeros(0, np.int64)
    seen = []
    for view in views:
        cam = xyz @ view.world_to_cam[:3, :3].T + view.world_to_cam[:3, 3]
        z = cam[:, 2]
        front = z > 1e-6
        uv = cam[front] @ view.K.T
        u = np.rint(uv[:, 0] / uv[:, 2]).astype(np.int64)
        v = np.rint(uv[:, 1] / uv[:, 2]).astype(np.int64)
        h, w = view.depth.shape
        inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        measured = view.depth[v[inside], u[inside]]
        agree = (measured > 0) & (np.abs(measured - z[front][inside]) <= opts.depth_tolerance)
        if agree.sum() >= opts.min_visible * len(xyz):
            seen.append(view.index)
    return np.asarray(seen, np.int64)


def _chunk(cloud: VoxelCloud, frames: np.ndarray, kind: int) -> FusedChunk:
    inst = label = None
    if cloud.instance is not None:
        inst = (cloud.instance // LABEL_BASE).astype(np.int32)
        label = (cloud.instance % LABEL_BASE).astype(np.int32)
    return FusedChunk(
        cloud.xyz.astype(np.float32),
        np.clip(np.rint(cloud.rgb), 0, 255).astype(np.uint8),
        frames,
        kind,
        inst,
        label,
    )


def _fuse(
    reader: ScanReader,
    records: list,
    opts: FuseOptions,
    on_error: OnError,
    report: ScanReport,
    views: list[_ViewGeometry] | None = None,
) -> tuple[VoxelCloud, int]:
    acc = VoxelAccumulator(opts.voxel)
    for frame in iter_frames(reader, on_error=on_error, report=report, records=records):
        xyz, rgb, votes = frame_points(frame, opts)
        acc.add(xyz, rgb, votes)
        if views is not None:
            views.append(
                _ViewGeometry(frame.index, frame.depth, frame.K_depth, np.linalg.inv(frame.cam_to_world))
            )
    return acc.result(), acc.points_added


def window_starts(n: int, window: int, stride: int) -> list[int]:
    """Start positions of windows of `window` frames every `stride` frames over n frames; the last window
    ends at the last frame so every frame is in some window."""
    if n <= window:
        return [0]
    starts = list(range(0, n - window + 1, stride))
    if starts[-1] + window < n:
        starts.append(n - window)
    return starts


def fuse_scan(reader: ScanReader, opts: FuseOptions, on_error: OnError = "skip") -> FusedScene:
    """Fuse every `frame_stride`-th frame of a scan into a scene chunk plus optional window chunks.

    Frames are streamed: memory holds the voxel totals and one depth map per used frame (for the
    visibility test); windows read their frames a second time rather than keeping points around.
    """
    start = time.perf_counter()
    report = ScanReport()
    records = reader.records[:: max(1, opts.frame_stride)]
    views: list[_ViewGeometry] = []
    scene_cloud, points_in = _fuse(reader, records, opts, on_error, report, views)
    chunks = [_chunk(scene_cloud, np.asarray([v.index for v in views], np.int64), 0)]
    if opts.window > 0 and views:
        used = {v.index for v in views}
        usable = [r for r in records if r.index in used]
        stride = opts.window_stride or max(1, opts.window // 2)
        for s in window_starts(len(usable), opts.window, stride):
            cloud, _ = _fuse(reader, usable[s : s + opts.window], opts, "skip", ScanReport())
            chunks.append(_chunk(cloud, visible_frames(cloud.xyz, views, opts), 1))
    return FusedScene(chunks, report, [v.index for v in views], points_in, time.perf_counter() - start)
