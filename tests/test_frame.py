import cv2
import numpy as np
import pytest

from liftgs.schemas.frame import pose_problem, scale_intrinsics, unproject_depth


def test_scale_intrinsics_matches_cv2_resize():
    # a bright pixel at (x, y) in a 64x48 image lands where the scaled intrinsics say after cv2.resize
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    img = np.zeros((48, 64), np.float32)
    img[10:14, 20:24] = 1.0  # centre at (21.5, 11.5)
    big = cv2.resize(img, (128, 96), interpolation=cv2.INTER_LINEAR)
    ys, xs = np.nonzero(big > 0.5)
    K2 = scale_intrinsics(K, (64, 48), (128, 96))
    assert xs.mean() == pytest.approx((21.5 + 0.5) * 2 - 0.5, abs=0.01)
    assert ys.mean() == pytest.approx((11.5 + 0.5) * 2 - 0.5, abs=0.01)
    assert K2[0, 0] == 100.0 and K2[1, 1] == 100.0
    assert K2[0, 2] == pytest.approx(63.5) and K2[1, 2] == pytest.approx(47.5)


def test_pose_problem():
    good = np.eye(4)
    good[:3, 3] = [1, 2, 3]
    assert pose_problem(good) is None
    bad = good.copy()
    bad[0, 0] = -np.inf
    assert "non-finite" in pose_problem(bad)
    nan = good.copy()
    nan[1, 3] = np.nan
    assert "non-finite" in pose_problem(nan)
    scaled = good.copy()
    scaled[:3, :3] *= 2
    assert "non-rigid" in pose_problem(scaled)
    mirrored = good.copy()
    mirrored[0, 0] = -1
    assert "non-rigid" in pose_problem(mirrored)
    row = good.copy()
    row[3, 0] = 0.5
    assert "last row" in pose_problem(row)


def test_unproject_depth_against_projection():
    rng = np.random.default_rng(0)
    K = np.array([[100.0, 0, 40], [0, 110.0, 30], [0, 0, 1]])
    depth = rng.uniform(0.5, 3.0, (60, 80)).astype(np.float32)
    depth[rng.random((60, 80)) < 0.2] = 0
    pose = np.eye(4)
    pose[:3, :3] = cv2.Rodrigues(np.array([0.1, -0.3, 0.2]))[0]
    pose[:3, 3] = [0.5, -1, 2]
    pts, idx = unproject_depth(depth, K, pose)
    assert len(pts) == int((depth > 0).sum())
    cam = (pts - pose[:3, 3]) @ pose[:3, :3]
    uv = cam @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    np.testing.assert_allclose(uv[:, 0], idx % 80, atol=1e-6)
    np.testing.assert_allclose(uv[:, 1], idx // 80, atol=1e-6)
    np.testing.assert_allclose(cam[:, 2], depth.ravel()[idx], rtol=1e-6)
