"""Fusion benchmark: unproject + voxelise throughput against open3d on the same frames, the cost of
training windows against the scene pass alone, the same fusion beside busy processes (one per core,
started and stopped here) against its time alone, and peak memory when fusing 1000 frames of 640x480.

    .venv/bin/python benchmarks/bench_fuse.py [--frames 1000]

Frames come from the real 7-Scenes sample when ../shared/data is present, else from a synthetic room.
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import open3d as o3d

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from neighbours import alone_and_loaded, loaded_line  # noqa: E402  (benchmarks/neighbours.py)

from liftgs.labeler.fusion.fuse import FuseOptions, frame_points, fuse_scan  # noqa: E402
from liftgs.labeler.scans import ScanReader, open_scan  # noqa: E402
from liftgs.labeler.scans.base import FrameRecord  # noqa: E402
from liftgs.schemas.cpu import keep_freed_memory  # noqa: E402
from liftgs.schemas.frame import Frame  # noqa: E402
from liftgs.schemas.voxel import VoxelAccumulator  # noqa: E402

SAMPLE = ROOT.parent / "shared" / "data" / "7scenes-sample"


def source_scan() -> ScanReader:
    if SAMPLE.exists():
        return open_scan(SAMPLE)
    from liftgs.labeler.synth.scan import SynthOptions, write_synthetic_scan

    folder = Path(tempfile.mkdtemp()) / "synth0000_00"
    opts = SynthOptions(frames=40, width=640, height=480, depth_width=640, depth_height=480)
    return open_scan(write_synthetic_scan(folder, 0, opts))


class RepeatingReader(ScanReader):
    """`n` frames cycling through another scan's decoded frames (decoded once), as a long scan would."""

    layout = "bench"

    def __init__(self, base: ScanReader, n: int):
        super().__init__(base.root)
        self.frames = [base.load(r) for r in base.records]
        self.records = [
            FrameRecord(i, str(i), self.frames[i % len(self.frames)].cam_to_world, {}) for i in range(n)
        ]

    def _decode(self, record: FrameRecord) -> Frame:
        f = self.frames[record.index % len(self.frames)]
        return Frame(f.color, f.depth, f.K_color, f.K_depth, f.cam_to_world, record.frame_id, record.index)


def throughput(frames: list[Frame], voxel: float) -> tuple[float, float, int, int]:
    """(our seconds, open3d seconds, points in, voxels out of ours)."""
    opts = FuseOptions(voxel=voxel)
    t0 = time.perf_counter()
    acc = VoxelAccumulator(voxel)
    for f in frames:
        acc.add(*frame_points(f, opts))
    ours = acc.result()
    t_ours = time.perf_counter() - t0

    t0 = time.perf_counter()
    merged = o3d.geometry.PointCloud()
    for f in frames:
        h, w = f.depth.shape
        intr = o3d.camera.PinholeCameraIntrinsic(
            w, h, f.K_depth[0, 0], f.K_depth[1, 1], f.K_depth[0, 2], f.K_depth[1, 2]
        )
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(f.color)),
            o3d.geometry.Image(f.depth),
            depth_scale=1.0,
            depth_trunc=opts.depth_max,
            convert_rgb_to_intensity=False,
        )
        merged += o3d.geometry.PointCloud.create_from_rgbd_image(rgbd, intr, np.linalg.inv(f.cam_to_world))
    merged.voxel_down_sample(voxel)
    t_o3d = time.perf_counter() - t0
    return t_ours, t_o3d, acc.points_added, len(ours.xyz)


def windows_cost(reader: ScanReader, window: int = 10) -> None:
    """fuse_scan with training windows against the scene pass alone, on the same scan, best of 2 each."""
    runs = {w: min(fuse_scan(reader, FuseOptions(window=w)).seconds for _ in range(2)) for w in (0, window)}
    print(
        f"  fuse_scan of {len(reader.records)} frames with windows of {window} (stride {window // 2}): "
        f"{runs[window]:.2f} s, {runs[window] / runs[0]:.2f}x the scene pass alone ({runs[0]:.2f} s)"
    )


def peak_memory_child(n: int) -> None:
    base = source_scan()
    reader = RepeatingReader(base, n)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    fused = fuse_scan(reader, FuseOptions())
    seconds = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(
        f"{after / 1024:.0f} {(after - before) / 1024:.0f} {seconds:.1f} {fused.points_in} "
        f"{len(fused.chunks[0].xyz)}"
    )


def main() -> None:
    keep_freed_memory()  # schemas.cpu: freed tensors' pages are reused, not faulted in again
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=1000, help="frames for the peak-memory run")
    parser.add_argument("--child", type=int, default=0, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        peak_memory_child(args.child)
        return
    base = source_scan()
    frames = [base.load(r) for r in base.records[:40]]
    print(
        f"fusion benchmark on {len(frames)} frames of {base.name} "
        f"({frames[0].depth.shape[1]}x{frames[0].depth.shape[0]})"
    )
    runs = [throughput(frames, 0.05) for _ in range(3)]  # best of 3 for each side, interleaved
    t_ours, t_o3d = min(r[0] for r in runs), min(r[1] for r in runs)
    points, voxels = runs[0][2], runs[0][3]
    print(
        f"  unproject + voxelise 5 cm: liftgs {t_ours:.2f} s ({points / t_ours:,.0f} points/s), "
        f"open3d create_from_rgbd_image + voxel_down_sample {t_o3d:.2f} s ({points / t_o3d:,.0f} points/s)"
    )
    print(f"  ratio liftgs / open3d throughput: {t_o3d / t_ours:.2f}x  (target >= 2.0)  -> {voxels:,} voxels")
    windows_cost(base)
    print(
        loaded_line(
            f"fuse_scan of {len(base.records)} frames with windows of 10",
            *alone_and_loaded(lambda: fuse_scan(base, FuseOptions(window=10))),
        )
    )
    out = subprocess.run(
        [sys.executable, __file__, "--child", str(args.frames)], capture_output=True, text=True, check=True
    ).stdout.split()
    peak, growth, seconds, pin, pout = out
    print(
        f"  {args.frames} frames streamed in {seconds} s: peak RSS {peak} MB ({growth} MB above the decoded "
        f"source frames), target < 2048 MB; {int(pin):,} points -> {int(pout):,} voxels"
    )


if __name__ == "__main__":
    main()
