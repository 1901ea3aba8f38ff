"""Depth fusion (paper appendix A.1): unproject frames, voxelise at 5 cm, cut chunks tied to their frames.

Chunk 0 is the whole-scene cloud (evaluation and queries); chunks 1.. are windows of consecutive used
frames (training). A frame is paired with a window chunk (is one of its target views) when it sees the
chunk and the chunk explains the frame: at least `min_visible` of the chunk's points (a fraction) project
inside the frame's depth image in front of the camera and agree with its depth within `depth_tolerance`
metres, and at least `min_coverage` of the frame's usable depth pixels back-project into a voxel of the
chunk (or a face neighbour of one). The first alone pairs a window of a room with nearly every frame that
looks into the room, whose targets are then mostly pixels the chunk has no points for.
"""

from __future__ import annotations

import functools
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import torch
from tqdm import tqdm

from liftgs.labeler.driver import FrameProgress
from liftgs.labeler.scans import OnError, ScanReader, ScanReport, iter_frames
from liftgs.schemas.cpu import FairShare, torch_fair_share
from liftgs.schemas.frame import Frame, points_agreeing_with_depth, unproject_depth
from liftgs.schemas.provenance import FuseOptions
from liftgs.schemas.voxel import (
    VOXEL_NEIGHBOURS,
    ReducedBatch,
    VoxelAccumulator,
    VoxelCloud,
    cloud_points,
    reduce_batch,
    voxel_keys,
)

LABEL_BASE = 1 << 16  # instance and label ids vote jointly as instance * LABEL_BASE + label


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
    options: FuseOptions  # what it was fused with (the points part's provenance: voxel size, windows)
    frames_used: list[int] = field(default_factory=list)
    points_in: int = 0
    seconds: float = 0.0


@dataclass(frozen=True)
class _ViewGeometry:
    """What the visibility test needs of a frame: depth [h,w], K_depth [3,3], world_to_cam [4,4], and
    the voxels its usable depth pixels back-project into: keys [U] int64 sorted, pixels [U] int64 each."""

    index: int
    depth: np.ndarray
    K: np.ndarray
    world_to_cam: np.ndarray
    voxel_keys: np.ndarray
    voxel_pixels: np.ndarray


@functools.lru_cache(maxsize=8)
def _pixel_grid(
    K_depth: tuple[float, ...],
    depth_hw: tuple[int, int],
    K_color: tuple[float, ...],
    color_hw: tuple[int, int],
) -> tuple[torch.Tensor, torch.Tensor, bool]:
    """Per depth pixel: its camera ray (x/z, y/z, 1) [3,h*w] float64, and the flat index of the colour
    pixel it lands on, or -1 outside the colour image [h*w] int64; and whether that index is the pixel's
    own (colour and depth one grid: same size and intrinsics). Colour and depth share the pose (registered
    sensors), so the mapping does not depend on depth: u_c = fx_c (u - cx_d) / fx_d + cx_c."""
    Kd, Kc = np.array(K_depth).reshape(3, 3), np.array(K_color).reshape(3, 3)
    h, w = depth_hw
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    x, y = (u - Kd[0, 2]) / Kd[0, 0], (v - Kd[1, 2]) / Kd[1, 1]
    rays = np.stack([x.ravel(), y.ravel(), np.ones(h * w)], axis=0)  # channels first: [3, h*w]
    uc = np.rint(Kc[0, 0] * x + Kc[0, 1] * y + Kc[0, 2]).astype(np.int64).ravel()
    vc = np.rint(Kc[1, 1] * y + Kc[1, 2]).astype(np.int64).ravel()
    ch, cw = color_hw
    flat = np.where((uc >= 0) & (uc < cw) & (vc >= 0) & (vc < ch), vc * cw + uc, -1)
    same_grid = bool(np.array_equal(flat, np.arange(h * w)))
    return torch.from_numpy(rays), torch.from_numpy(flat), same_grid


def frame_points(
    frame: Frame, opts: FuseOptions
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor]:
    """Every depth pixel of a frame as a world point, its colour sampled where it lands in the colour
    image, the joint instance/label vote of the pixel, and which pixels to fuse: measured depth (> 0, within
    [depth_min, depth_max]; NaN never is) landing inside the colour image.

    Returns (xyz [h*w,3] float64, rgb [h*w,3] uint8, votes [h*w] int64 or None without 2D ground truth,
    keep [h*w] bool), in depth-pixel order; pixels not kept hold the camera centre. Nothing is gathered:
    `VoxelAccumulator.add(..., keep=keep)` skips the others as it reduces the image."""
    rays, color_index, same_grid = _pixel_grid(
        tuple(frame.K_depth.ravel()), frame.depth.shape, tuple(frame.K_color.ravel()), frame.color.shape[:2]
    )
    depth = torch.from_numpy(frame.depth).reshape(-1)
    # depth 0 is no measurement whatever depth_min says (--depth-range 0 6 is allowed)
    keep = (depth > 0) & (depth >= opts.depth_min) & (depth <= opts.depth_max) & (color_index >= 0)
    # channels-first [3, N] tensors, returned as [N, 3] views: the voxel reduction reads them by channel
    cam = rays * torch.where(keep, depth, 0.0)  # float64: the rays' precision
    pose = torch.from_numpy(np.asarray(frame.cam_to_world, np.float64))
    xyz = torch.addmm(pose[:3, 3:], pose[:3, :3], cam).T
    color = torch.from_numpy(frame.color).reshape(-1, 3)
    rgb = color if same_grid else color.index_select(0, color_index.clamp(min=0))
    votes = None
    if frame.instance is not None:
        inst = torch.from_numpy(frame.instance).reshape(-1).to(torch.int64)
        label = torch.from_numpy(frame.label).reshape(-1).to(torch.int64) if frame.label is not None else 0
        votes = inst * LABEL_BASE + label
    return xyz, rgb, votes, keep


def visible_frames(cloud: VoxelCloud, views: list[_ViewGeometry], opts: FuseOptions) -> np.ndarray:
    """[k] int64 indices of the views that see at least `min_visible` of the cloud's points and whose
    usable depth pixels are at least `min_coverage` explained by its voxels (module docstring)."""
    xyz = cloud.xyz
    if len(xyz) == 0:
        return np.zeros(0, np.int64)
    near = voxels_and_neighbours(cloud.keys)
    seen = []
    for view in views:
        agree = points_agreeing_with_depth(xyz, view.depth, view.K, view.world_to_cam, opts.depth_tolerance)
        sees = agree.sum() >= opts.min_visible * len(xyz)
        if sees and view_coverage(near, view) >= opts.min_coverage:
            seen.append(view.index)
    return np.asarray(seen, np.int64)


def voxels_and_neighbours(keys: np.ndarray) -> np.ndarray:
    """[K] int64 sorted keys of the voxels `keys` [V] (packed) and their 6 face neighbours."""
    return np.unique(np.concatenate([keys + offset for offset in VOXEL_NEIGHBOURS]))


def view_coverage(near: np.ndarray, view: _ViewGeometry) -> float:
    """Share of the view's depth pixels within [depth_min, depth_max] whose back-projected point lies in
    an occupied voxel of a cloud or in one of its 6 face neighbours (`near`: voxels_and_neighbours of
    the cloud's keys)."""
    total = int(view.voxel_pixels.sum())
    if total == 0 or len(near) == 0:
        return 0.0
    at = np.minimum(np.searchsorted(near, view.voxel_keys), len(near) - 1)
    return int(view.voxel_pixels[near[at] == view.voxel_keys].sum()) / total


def _chunk(cloud: VoxelCloud, frames: np.ndarray, kind: int) -> FusedChunk:
    inst = label = None
    if cloud.instance is not None:
        inst = (cloud.instance // LABEL_BASE).astype(np.int32)
        label = (cloud.instance % LABEL_BASE).astype(np.int32)
    return FusedChunk(*cloud_points(cloud), frames, kind, inst, label)


def view_geometry(frame: Frame, opts: FuseOptions) -> _ViewGeometry:
    """The frame's depth sampled every `visibility_step` pixels, with intrinsics that map onto the
    samples, and the voxels its samples within [depth_min, depth_max] fall into (each with its count)."""
    K = frame.K_depth.copy()
    K[:2] /= opts.visibility_step
    depth = np.ascontiguousarray(frame.depth[:: opts.visibility_step, :: opts.visibility_step])
    usable = np.where((depth >= opts.depth_min) & (depth <= opts.depth_max), depth, 0.0)
    points, _ = unproject_depth(usable, K, frame.cam_to_world)
    world_to_cam = np.linalg.inv(frame.cam_to_world)
    keys, pixels = np.unique(voxel_keys(points, opts.voxel, np.zeros(3)), return_counts=True)
    return _ViewGeometry(frame.index, depth, K, world_to_cam, keys, pixels.astype(np.int64))


class _Windows:
    """Window chunks cut as the scene pass streams: the voxel rows of the last `window` frames read are
    kept (each frame's reduction, `ReducedBatch`), and a window's cloud is their sum when its last frame
    arrives, so no frame is read or reduced a second time. Windows are those of `window_starts` over the
    frames read, in its order: the regular ones as they complete, the one ending at the last frame (or
    the only one, when fewer frames were read than a window) at `finish`."""

    def __init__(self, opts: FuseOptions):
        self.opts = opts
        self.stride = opts.window_stride or max(1, opts.window // 2)
        self.recent: deque[ReducedBatch] = deque(maxlen=opts.window)
        self.read = 0
        self.clouds: list[VoxelCloud] = []

    def add(self, frame: ReducedBatch) -> None:
        self.recent.append(frame)
        self.read += 1
        start = self.read - self.opts.window
        if start >= 0 and start % self.stride == 0:  # a regular window of window_starts ends here
            self._cut()

    def finish(self) -> list[VoxelCloud]:
        """The windows' clouds in window_starts order (none when no frame was read)."""
        if self.read and len(window_starts(self.read, self.opts.window, self.stride)) > len(self.clouds):
            self._cut()  # its frames are the last ones read: what `recent` holds
        return self.clouds

    def _cut(self) -> None:
        acc = VoxelAccumulator(self.opts.voxel)
        for frame in self.recent:
            acc.add_reduced(frame)
        self.clouds.append(acc.result())


def _fuse(
    share: FairShare,
    reader: ScanReader,
    records: list,
    opts: FuseOptions,
    on_error: OnError,
    report: ScanReport,
    views: list[_ViewGeometry],
    windows: _Windows | None,
    progress: tqdm,
    frames: FrameProgress | None = None,
) -> tuple[VoxelCloud, int]:
    acc = VoxelAccumulator(opts.voxel)
    # the next frames decode in a thread while this one is reduced (decoding is about a third of fusion)
    for frame in iter_frames(reader, on_error=on_error, report=report, records=records, read_ahead=2):
        share.follow_torch()
        xyz, rgb, votes, keep = frame_points(frame, opts)
        reduced = reduce_batch(xyz, rgb, votes, acc.size, acc.origin, keep)
        acc.add_reduced(reduced)
        if windows is not None:
            windows.add(reduced)
        views.append(view_geometry(frame, opts))
        progress.update(1)
        if frames is not None:
            frames.update(1)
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


def fuse_scan(
    reader: ScanReader,
    opts: FuseOptions,
    on_error: OnError = "skip",
    progress: bool = False,
    frames: FrameProgress | None = None,
) -> FusedScene:
    """Fuse every `frame_stride`-th frame of a scan into a scene chunk plus optional window chunks.
    `progress`: a tqdm bar per frame of the scene pass; `frames`: told of each such frame too (a Ray
    actor's counter).

    Frames are streamed, read once: memory holds the voxel totals, one depth map per used frame and the
    voxels it sees (for the visibility test), the voxel rows of the last `window` frames and the
    windows' clouds (_Windows).
    """
    start = time.perf_counter()
    report = ScanReport()
    records = reader.records[:: max(1, opts.frame_stride)]
    views: list[_ViewGeometry] = []
    windows = _Windows(opts) if opts.window > 0 else None
    with (
        torch_fair_share() as share,  # torch's threads leave other processes' cores alone (schemas.cpu)
        tqdm(
            total=len(records), desc=f"fuse {reader.name}", unit="frame", leave=False, disable=not progress
        ) as bar,
    ):
        scene_cloud, points_in = _fuse(
            share, reader, records, opts, on_error, report, views, windows, bar, frames
        )
        chunks = [_chunk(scene_cloud, np.asarray([v.index for v in views], np.int64), 0)]
        for cloud in windows.finish() if windows is not None else []:
            chunks.append(_chunk(cloud, visible_frames(cloud, views, opts), 1))
    return FusedScene(chunks, report, opts, [v.index for v in views], points_in, time.perf_counter() - start)
