"""Fusion on synthetic scans (against the ground-truth mesh and instances) and on the real 7-Scenes sample."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from liftgs.labeler.fusion.fuse import FuseOptions, fuse_scan, window_starts
from liftgs.labeler.scans import open_scan
from liftgs.labeler.synth.scan import MESH_FILE, read_ground_truth
from liftgs.schemas.ply import write_ply


def test_synthetic_scene_points_lie_on_the_surfaces_and_keep_instances(synth_scan: Path):
    fused = fuse_scan(open_scan(synth_scan), FuseOptions(window=3, window_stride=2))
    scene = fused.chunks[0]
    assert scene.kind == 0 and list(scene.frames) == list(range(6)) and len(scene.xyz) > 1000
    mesh = o3d.t.geometry.TriangleMesh.from_legacy(o3d.io.read_triangle_mesh(str(synth_scan / MESH_FILE)))
    ray = o3d.t.geometry.RaycastingScene()
    ray.add_triangles(mesh)
    dist = ray.compute_distance(o3d.core.Tensor(scene.xyz)).numpy()
    # voxel means of points on a plane stay on it; at edges and curved parts they move inside a 5 cm cell
    assert np.median(dist) < 0.002 and dist.mean() < 0.01
    gt = read_ground_truth(synth_scan)
    ids = {i["instance_id"]: i for i in gt["instances"]}
    assert set(np.unique(scene.gt_instance)) - {0} == set(ids), "every object gets points"
    for iid, info in ids.items():
        mine = scene.xyz[scene.gt_instance == iid]
        lo, hi = np.array(info["box_min"]), np.array(info["box_max"])
        inside = np.all((mine >= lo - 0.025) & (mine <= hi + 0.025), axis=1)
        assert inside.mean() >= 0.95, f"instance {iid}: purity {inside.mean():.3f}"
        assert np.all(scene.gt_label[scene.gt_instance == iid] == info["label_id"])
    # windows: 6 frames, 3 per window, stride 2 -> starts 0, 2, 3
    assert window_starts(6, 3, 2) == [0, 2, 3]
    windows = fused.chunks[1:]
    assert len(windows) == 3 and all(c.kind == 1 for c in windows)
    for start, chunk in zip([0, 2, 3], windows, strict=True):
        assert set(range(start, start + 3)) <= set(chunk.frames), "a window's own frames see it"


def test_ply_opens_in_open3d_with_points_and_colours(tmp_path: Path):
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(500, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, (500, 3), dtype=np.uint8)
    write_ply(tmp_path / "cloud.ply", xyz, rgb)
    ply = o3d.io.read_point_cloud(str(tmp_path / "cloud.ply"))
    np.testing.assert_array_equal(np.asarray(ply.points), xyz.astype(np.float64))
    np.testing.assert_allclose(np.asarray(ply.colors) * 255, rgb, atol=1e-6)
    assert [p.name for p in tmp_path.iterdir()] == ["cloud.ply"]  # no partial file left
    with pytest.raises(ValueError, match=r"bad.ply: expected xyz and rgb of shape \[P, 3\]"):
        write_ply(tmp_path / "bad.ply", xyz, rgb[:10])


def test_real_7scenes_sample_fuses_to_a_plausible_cloud(seven_scenes: Path, tmp_path: Path):
    fused = fuse_scan(open_scan(seven_scenes), FuseOptions(frame_stride=5))
    cloud = fused.chunks[0]
    write_ply(tmp_path / "sample.ply", cloud.xyz, cloud.rgb)
    ply = o3d.io.read_point_cloud(str(tmp_path / "sample.ply"))
    np.testing.assert_allclose(np.asarray(ply.points), cloud.xyz, atol=1e-6)
    assert len(ply.points) == len(cloud.xyz) and ply.has_colors()
    extent = cloud.xyz.max(axis=0) - cloud.xyz.min(axis=0)
    assert np.all(extent > 0.5) and np.all(extent < 8.0)
    assert 10_000 < len(cloud.xyz) < 500_000 and cloud.gt_instance is None
    assert fused.points_in > 10 * len(cloud.xyz)


def test_window_frames_match_a_per_point_check(synth_scan: Path):
    """A window's target views: frames that see >= min_visible of its points (projected one by one) and
    whose depth pixels fall >= min_coverage into its voxels or their face neighbours (a set of cells)."""
    opts = FuseOptions(window=2, window_stride=2, visibility_step=1, min_visible=0.3, min_coverage=0.8)
    reader = open_scan(synth_scan)
    fused = fuse_scan(reader, opts)
    frames = [reader.load(r) for r in reader.records]
    seen_only = 0
    for chunk in fused.chunks[1:]:
        cells = {tuple(c) for c in np.floor(chunk.xyz.astype(np.float64) / opts.voxel).astype(int)}
        expected = []
        for frame in frames:
            world_to_cam = np.linalg.inv(frame.cam_to_world)
            K, depth = frame.K_depth, frame.depth
            agree = 0
            for p in chunk.xyz.astype(np.float64):
                x, y, z = world_to_cam[:3, :3] @ p + world_to_cam[:3, 3]
                if z <= 1e-6:
                    continue
                u, v = round(K[0, 0] * x / z + K[0, 2]), round(K[1, 1] * y / z + K[1, 2])
                if 0 <= u < depth.shape[1] and 0 <= v < depth.shape[0]:
                    d = depth[v, u]
                    agree += bool(d > 0 and abs(d - z) <= opts.depth_tolerance)
            vs, us = np.nonzero((depth >= opts.depth_min) & (depth <= opts.depth_max))
            z = depth[vs, us].astype(np.float64)
            cam = np.stack([(us - K[0, 2]) / K[0, 0] * z, (vs - K[1, 2]) / K[1, 1] * z, z], axis=1)
            world = cam @ frame.cam_to_world[:3, :3].T + frame.cam_to_world[:3, 3]
            steps = [(0, 0, 0), (1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]
            explained = sum(
                any((c[0] + a, c[1] + b, c[2] + e) in cells for a, b, e in steps)
                for c in np.floor(world / opts.voxel).astype(int).tolist()
            )
            sees = agree >= opts.min_visible * len(chunk.xyz)
            if sees and explained >= opts.min_coverage * len(world):
                expected.append(frame.index)
            seen_only += sees and frame.index not in expected
        assert list(chunk.frames) == expected
    assert any(len(c.frames) > 2 for c in fused.chunks[1:]), "some window is seen beyond its own frames"
    assert seen_only > 0, "some frame sees a window that does not explain it"


def test_frame_points_are_open3d_rgbd_unprojection(seven_scenes: Path):
    """Every kept depth pixel is the point open3d's create_from_rgbd_image makes of it, in the same
    order, with its colour; depth 0 is never kept, even with a depth range from 0 (open3d's own rule)."""
    from liftgs.labeler.fusion.fuse import frame_points

    reader = open_scan(seven_scenes)
    frame = reader.load(reader.records[3])
    opts = FuseOptions(depth_min=0.0, depth_max=4.0)
    xyz, rgb, _, keep = frame_points(frame, opts)
    h, w = frame.depth.shape
    K = frame.K_depth
    rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(np.ascontiguousarray(frame.color)),
        o3d.geometry.Image(frame.depth),
        depth_scale=1.0,
        depth_trunc=opts.depth_max,
        convert_rgb_to_intensity=False,
    )
    intrinsic = o3d.camera.PinholeCameraIntrinsic(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    ref = o3d.geometry.PointCloud.create_from_rgbd_image(rgbd, intrinsic, np.linalg.inv(frame.cam_to_world))
    kept = keep.numpy()
    assert kept.sum() == len(ref.points) and not kept[frame.depth.ravel() == 0].any()
    np.testing.assert_allclose(xyz.numpy()[kept], np.asarray(ref.points), atol=1e-5)
    np.testing.assert_allclose(rgb.numpy()[kept] / 255.0, np.asarray(ref.colors), atol=1e-6)


@pytest.fixture(scope="module")
def twelve_frame_scan(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from liftgs.labeler.synth.scan import SynthOptions, write_synthetic_scan

    opts = SynthOptions(frames=12, width=96, height=72, depth_width=64, depth_height=48, objects=4)
    scan = write_synthetic_scan(tmp_path_factory.mktemp("windows") / "synth0002_00", 2, opts)
    (scan / "depth" / "4.png").unlink()  # an unreadable frame: windows run over the frames read
    return scan


@pytest.mark.parametrize(("window", "stride"), [(5, 2), (4, 0), (3, 3), (11, 0), (20, 0)])
def test_windows_are_the_clouds_of_their_frames(twelve_frame_scan: Path, window: int, stride: int):
    """The windows cut as the scene pass streams are, voxel for voxel, the clouds of their frames fused
    on their own, at window_starts over the frames read (the last one ending at the last frame; one
    window when a window is longer than the scan)."""
    from liftgs.labeler.fusion.fuse import frame_points
    from liftgs.labeler.scans import iter_frames
    from liftgs.schemas.voxel import VoxelAccumulator, cloud_points

    reader = open_scan(twelve_frame_scan)
    opts = FuseOptions(window=window, window_stride=stride)
    fused = fuse_scan(reader, opts)
    frames = list(iter_frames(reader, on_error="skip"))
    assert len(frames) == 11 and fused.frames_used == [f.index for f in frames]
    starts = window_starts(len(frames), window, stride or max(1, window // 2))
    assert len(fused.chunks) == 1 + len(starts)
    for chunk, start in zip(fused.chunks[1:], starts, strict=True):
        acc = VoxelAccumulator(opts.voxel)
        for frame in frames[start : start + window]:
            acc.add(*frame_points(frame, opts))
        cloud = acc.result()
        xyz, rgb = cloud_points(cloud)
        np.testing.assert_array_equal(chunk.xyz, xyz)
        np.testing.assert_array_equal(chunk.rgb, rgb)
        np.testing.assert_array_equal(chunk.gt_instance, cloud.instance // (1 << 16))
