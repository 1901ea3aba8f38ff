"""Voxel averaging against open3d's voxel_down_sample, streaming equivalence, majority instance vote."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from liftgs.schemas.voxel import VoxelAccumulator, key_cells, voxel_keys, voxelize


def test_matches_open3d_voxel_down_sample():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1.3, 2.1, (20000, 3))
    cols = rng.uniform(0, 1, (20000, 3))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.colors = o3d.utility.Vector3dVector(cols)
    size = 0.05
    ref = pcd.voxel_down_sample(size)
    # open3d's grid starts half a voxel below the cloud's minimum bound
    origin = pts.min(axis=0) - size * 0.5
    ours = voxelize(pts, cols, size, origin)
    ref_xyz, ref_rgb = np.asarray(ref.points), np.asarray(ref.colors)
    assert len(ours.xyz) == len(ref_xyz)
    ref_keys = voxel_keys(ref_xyz, size, origin)  # a centroid lies inside its own voxel
    order = np.argsort(ref_keys)
    np.testing.assert_array_equal(np.sort(ref_keys), ours.keys)
    np.testing.assert_allclose(ours.xyz, ref_xyz[order], atol=1e-5)
    np.testing.assert_allclose(ours.rgb, ref_rgb[order], atol=1e-5)
    assert ours.count.sum() == len(pts)


def test_streaming_equals_one_shot_and_keys_round_trip():
    rng = np.random.default_rng(1)
    pts = rng.normal(0, 2, (30000, 3))
    cols = rng.uniform(0, 255, (30000, 3))
    inst = rng.integers(0, 4, 30000)
    one = voxelize(pts, cols, 0.1, instance=inst)
    acc = VoxelAccumulator(0.1, merge_points=5000)
    for lo in range(0, 30000, 3000):
        acc.add(pts[lo : lo + 3000], cols[lo : lo + 3000], inst[lo : lo + 3000])
    streamed = acc.result()
    np.testing.assert_array_equal(streamed.keys, one.keys)
    np.testing.assert_allclose(streamed.xyz, one.xyz, atol=1e-9)
    np.testing.assert_allclose(streamed.rgb, one.rgb, atol=1e-9)
    np.testing.assert_array_equal(streamed.instance, one.instance)
    cells = key_cells(one.keys)
    np.testing.assert_array_equal(cells, np.floor(one.xyz / 0.1).astype(np.int64))


def test_majority_instance_brute_force():
    rng = np.random.default_rng(2)
    pts = rng.uniform(0, 0.3, (2000, 3))
    inst = rng.integers(0, 5, 2000)
    cloud = voxelize(pts, np.zeros((2000, 3)), 0.1, instance=inst)
    keys = voxel_keys(pts, 0.1, np.zeros(3))
    for v, key in enumerate(cloud.keys):
        votes = np.bincount(inst[(keys == key) & (inst > 0)], minlength=5)
        expected = int(np.argmax(votes)) if votes.sum() else 0
        assert cloud.instance[v] == expected


def test_rejects_bad_size_and_far_points():
    with pytest.raises(ValueError, match="positive"):
        VoxelAccumulator(0.0)
    with pytest.raises(ValueError, match="span more than"):
        voxelize(np.array([[1e6, 0, 0]]), np.zeros((1, 3)), 0.05)


@pytest.mark.parametrize("colour_kind", ["uint8", "float"])
def test_points_not_kept_are_as_if_never_given(colour_kind: str):
    """`keep` leaves points out of every sum, count and vote without gathering them first, whatever they
    hold (finite values), including runs of kept points broken by skipped ones."""
    rng = np.random.default_rng(3)
    n = 40000
    pts = np.cumsum(rng.normal(0, 0.01, (n, 3)), axis=0)  # scan-like: neighbours share voxels, in runs
    cols = rng.integers(0, 256, (n, 3)).astype(np.uint8)
    if colour_kind == "float":
        cols = cols / 255.0
    inst = rng.integers(0, 3, n)
    keep = rng.uniform(size=n) > 0.3
    keep[:50] = False  # a skipped run first, as an image's invalid top rows
    acc = VoxelAccumulator(0.05, merge_points=5000)
    for lo in range(0, n, 8000):
        part = slice(lo, lo + 8000)
        acc.add(pts[part], cols[part], inst[part], keep[part])
    ours = acc.result()
    ref = voxelize(pts[keep], cols[keep].astype(np.float64), 0.05, instance=inst[keep])
    assert acc.points_added == keep.sum()
    np.testing.assert_array_equal(ours.keys, ref.keys)
    np.testing.assert_array_equal(ours.count, ref.count)
    np.testing.assert_allclose(ours.xyz, ref.xyz, atol=1e-9)
    np.testing.assert_allclose(ours.rgb, ref.rgb, atol=1e-9)
    np.testing.assert_array_equal(ours.instance, ref.instance)


def test_a_batch_with_every_point_skipped_adds_nothing():
    """A frame whose depth is all invalid: nothing added, votes or not, and the cloud stays as it was."""
    rng = np.random.default_rng(4)
    pts, cols, inst = rng.uniform(0, 1, (500, 3)), rng.uniform(0, 255, (500, 3)), rng.integers(0, 3, 500)
    acc = VoxelAccumulator(0.1)
    acc.add(pts, cols, inst)
    before = acc.result()
    acc.add(pts + 5.0, cols, inst, keep=np.zeros(500, bool))
    after = acc.result()
    assert acc.points_added == 500
    np.testing.assert_array_equal(after.keys, before.keys)
    np.testing.assert_array_equal(after.instance, before.instance)
