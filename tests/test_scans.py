"""Scan readers on the real 7-Scenes sample and on generated ScanNet / TUM / 7-Scenes fixtures."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from liftgs.labeler.scans import (
    FrameError,
    ScanError,
    ScanReport,
    detect_layout,
    find_scans,
    iter_frames,
    open_scan,
)

RNG = np.random.default_rng(0)


def _pose(i: int) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("xyz", [0.1 * i, 0.05, -0.02 * i]).as_matrix()
    pose[:3, 3] = [0.1 * i, 0.0, 1.0]
    return pose


def _write_matrix(path: Path, m: np.ndarray) -> None:
    path.write_text("\n".join(" ".join(str(v) for v in row) for row in m) + "\n")


def make_scannet(root: Path, n: int = 12) -> Path:
    for sub in ("color", "depth", "pose", "intrinsic"):
        (root / sub).mkdir(parents=True)
    Kc, Kd = np.eye(4), np.eye(4)
    Kc[:3, :3] = [[60, 0, 31.5], [0, 60, 23.5], [0, 0, 1]]
    Kd[:3, :3] = [[30, 0, 15.5], [0, 30, 11.5], [0, 0, 1]]
    _write_matrix(root / "intrinsic" / "intrinsic_color.txt", Kc)
    _write_matrix(root / "intrinsic" / "intrinsic_depth.txt", Kd)
    for i in range(n):
        cv2.imwrite(str(root / "color" / f"{i}.jpg"), RNG.integers(0, 255, (48, 64, 3), dtype=np.uint8))
        cv2.imwrite(str(root / "depth" / f"{i}.png"), np.full((24, 32), 1000 + i, np.uint16))
        _write_matrix(root / "pose" / f"{i}.txt", _pose(i))
    return root


def test_7scenes_real_sample(seven_scenes: Path):
    reader = open_scan(seven_scenes)
    assert reader.layout == "7scenes" and len(reader) == 100 and not reader.invalid_poses
    ids = [r.frame_id for r in reader.records]
    assert ids == sorted(ids) and ids[0] == "frame-000000" and ids[-1] == "frame-000990"
    for record in reader.records[::25]:
        frame = reader.load(record)
        np.testing.assert_allclose(frame.K_color, [[585, 0, 320], [0, 585, 240], [0, 0, 1]])
        np.testing.assert_allclose(frame.K_depth, frame.K_color)
        assert frame.color.shape == (480, 640, 3) and frame.color.dtype == np.uint8
        assert frame.depth.shape == (480, 640) and frame.depth.dtype == np.float32
        R = frame.cam_to_world[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-3)
        valid = frame.depth[frame.depth > 0]
        assert np.percentile(valid, 1) >= 0.3 and np.percentile(valid, 99) <= 5.0
        assert 0.5 < valid.size / frame.depth.size <= 1.0


def test_7scenes_invalid_depth_and_default_intrinsics(tmp_path: Path):
    root = tmp_path / "seq-01"
    root.mkdir()
    depth = np.full((24, 32), 1500, np.uint16)
    depth[0, 0] = 65535
    depth[0, 1] = 0
    cv2.imwrite(str(root / "frame-000000.color.png"), np.zeros((24, 32, 3), np.uint8))
    cv2.imwrite(str(root / "frame-000000.depth.png"), depth)
    _write_matrix(root / "frame-000000.pose.txt", _pose(0))
    frame = open_scan(root).load(open_scan(root).records[0])
    assert frame.depth[0, 0] == 0 and frame.depth[0, 1] == 0 and frame.depth[5, 5] == pytest.approx(1.5)
    np.testing.assert_allclose(frame.K_color[0, 0], 585.0)


def test_scannet_numeric_order_and_intrinsics(tmp_path: Path):
    reader = open_scan(make_scannet(tmp_path / "scene0000_00"))
    assert reader.layout == "scannet"
    assert [r.frame_id for r in reader.records] == [str(i) for i in range(12)]  # 10 after 9, not after 1
    frame = reader.load(reader.records[10])
    assert frame.color_size == (64, 48) and frame.depth_size == (32, 24)
    assert frame.depth[0, 0] == pytest.approx(1.010)
    assert frame.K_color[0, 0] == 60 and frame.K_depth[0, 0] == 30
    np.testing.assert_allclose(frame.cam_to_world, _pose(10))
    assert frame.index == 10 and frame.instance is None


@pytest.mark.parametrize("read_ahead", [0, 3])
def test_scannet_bad_frames_fail_or_skip(tmp_path: Path, read_ahead: int):
    """The same frames, errors and report whether frames are decoded in turn or ahead in a thread."""
    root = make_scannet(tmp_path / "scene0001_00")
    bad_pose = _pose(2)
    bad_pose[:] = -np.inf
    _write_matrix(root / "pose" / "2.txt", bad_pose)
    nan_pose = _pose(3)
    nan_pose[0, 3] = np.nan
    _write_matrix(root / "pose" / "3.txt", nan_pose)
    (root / "depth" / "4.png").unlink()  # missing depth
    data = (root / "color" / "5.jpg").read_bytes()
    (root / "color" / "5.jpg").write_bytes(data[: len(data) // 2])  # truncated JPEG
    data = (root / "depth" / "6.png").read_bytes()
    (root / "depth" / "6.png").write_bytes(data[: len(data) - 20])  # truncated PNG
    cv2.imwrite(str(root / "color" / "7.jpg"), np.zeros((40, 60, 3), np.uint8))  # mismatched size
    cv2.imwrite(str(root / "depth" / "8.png"), np.zeros((24, 32), np.uint8))  # 8-bit depth

    reader = open_scan(root)
    assert [fid for fid, _ in reader.invalid_poses] == ["2", "3"]
    assert len(reader) == 10

    report = ScanReport()
    frames = list(iter_frames(reader, on_error="skip", report=report, read_ahead=read_ahead))
    assert [f.frame_id for f in frames] == ["0", "1", "9", "10", "11"]
    failed = dict(report.failed)
    assert set(failed) == {"4", "5", "6", "7", "8"}
    assert "depth/4.png" in failed["4"] and "missing" in failed["4"]
    assert "color/5.jpg" in failed["5"] and "truncated JPEG" in failed["5"]
    assert "depth/6.png" in failed["6"] and "truncated PNG" in failed["6"]
    assert "color/7.jpg" in failed["7"] and "60x40" in failed["7"]
    assert "depth/8.png" in failed["8"] and "uint16" in failed["8"]
    assert len(report.invalid_poses) == 2 and report.frames_read == 5
    assert "5 frames read, 2 skipped for invalid poses, 5 skipped" in report.summary()

    with pytest.raises(FrameError, match=r"depth/4\.png: file is missing"):
        list(iter_frames(open_scan(root), on_error="fail", read_ahead=read_ahead))


def test_scannet_missing_intrinsics_is_a_scan_error(tmp_path: Path):
    root = make_scannet(tmp_path / "scene0002_00", n=2)
    (root / "intrinsic" / "intrinsic_depth.txt").unlink()
    with pytest.raises(ScanError, match=r"intrinsic_depth\.txt: file is missing"):
        open_scan(root)


def make_tum(root: Path) -> tuple[Path, list[float]]:
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rgb_t = [100.000, 100.033, 100.066, 100.100, 100.133]
    depth_t = [100.005, 100.030, 100.070, 100.300, 100.131]  # frame 3 has no depth within 0.02 s
    gt = ["# ground truth trajectory", "# timestamp tx ty tz qx qy qz qw"]
    for k in range(0, 20):  # 100 Hz ground truth, with a gap around 100.13
        t = 100.0 + 0.01 * k
        if 100.115 < t < 100.16:
            continue
        q = Rotation.from_euler("z", 0.5 * (t - 100.0)).as_quat()
        gt.append(f"{t:.4f} {t - 100.0:.4f} 0 1 {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}")
    (root / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    lines_rgb, lines_depth = ["# color images"], ["# depth maps"]
    for t in rgb_t:
        cv2.imwrite(str(root / "rgb" / f"{t:.6f}.png"), np.zeros((24, 32, 3), np.uint8))
        lines_rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
    for t in depth_t:
        cv2.imwrite(str(root / "depth" / f"{t:.6f}.png"), np.full((24, 32), 5000, np.uint16))
        lines_depth.append(f"{t:.6f} depth/{t:.6f}.png")
    (root / "rgb.txt").write_text("\n".join(lines_rgb) + "\n")
    (root / "depth.txt").write_text("\n".join(lines_depth) + "\n")
    return root, rgb_t


def test_tum_association_interpolation_and_depth_factor(tmp_path: Path):
    root, rgb_t = make_tum(tmp_path / "rgbd_dataset_freiburg1_xyz")
    reader = open_scan(root)
    assert reader.layout == "tum"
    assert [r.frame_id for r in reader.records] == [f"{t:.6f}" for t in rgb_t[:3]]
    reasons = dict(reader.invalid_poses)
    assert "no depth frame" in reasons[f"{rgb_t[3]:.6f}"]
    assert "no ground-truth pose" in reasons[f"{rgb_t[4]:.6f}"]
    frame = reader.load(reader.records[1])  # t = 100.033, between gt samples 100.03 and 100.04
    t = rgb_t[1] - 100.0
    np.testing.assert_allclose(frame.cam_to_world[:3, 3], [t, 0, 1], atol=1e-6)
    np.testing.assert_allclose(
        frame.cam_to_world[:3, :3], Rotation.from_euler("z", 0.5 * t).as_matrix(), atol=1e-6
    )
    assert frame.depth[0, 0] == pytest.approx(1.0)
    assert frame.K_color[0, 0] == pytest.approx(517.3)  # freiburg1 calibration from the folder name


def test_detection_override_and_parent_folders(tmp_path: Path):
    make_scannet(tmp_path / "scans" / "scene10_00", n=1)
    make_scannet(tmp_path / "scans" / "scene9_00", n=1)
    assert detect_layout(tmp_path / "scans" / "scene9_00") == "scannet"
    assert [p.name for p in find_scans([tmp_path / "scans"])] == ["scene9_00", "scene10_00"]
    with pytest.raises(ScanError, match="no supported scan layout"):
        open_scan(tmp_path / "scans")
    with pytest.raises(ScanError, match="neither a scan folder"):
        find_scans([tmp_path / "scans" / "scene9_00" / "pose"])
    with pytest.raises(ScanError):
        open_scan(tmp_path / "scans" / "scene9_00", layout="tum")  # override is obeyed: no rgb.txt there
    shutil.rmtree(tmp_path / "scans")
