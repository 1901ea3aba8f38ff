"""The one `Frame` type every scan reader yields, and the camera helpers that go with it.

Conventions (docs/DESIGN.md, "Scan readers"): OpenCV camera (+x right, +y down, +z forward),
`cam_to_world` maps camera coordinates to world coordinates in metres, pixel centres at integer
coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Frame:
    """One posed RGB-D frame.

    color:        [H, W, 3] uint8 RGB
    depth:        [h, w] float32 metres, 0 = invalid
    K_color:      [3, 3] float64 intrinsics of `color`
    K_depth:      [3, 3] float64 intrinsics of `depth`
    cam_to_world: [4, 4] float64, OpenCV camera to world, metres
    frame_id:     name of the frame in its scan ("frame-000010", "17", a TUM timestamp)
    index:        position of the frame in the scan's sorted frame list (stable across stages)
    instance:     optional [h, w] int32 2D instance ground truth at depth resolution (0 = none)
    label:        optional [h, w] int32 2D category ground truth at depth resolution (0 = none)
    """

    color: np.ndarray
    depth: np.ndarray
    K_color: np.ndarray
    K_depth: np.ndarray
    cam_to_world: np.ndarray
    frame_id: str
    index: int
    instance: np.ndarray | None = None
    label: np.ndarray | None = None

    @property
    def color_size(self) -> tuple[int, int]:
        """(width, height) of the colour image."""
        return int(self.color.shape[1]), int(self.color.shape[0])

    @property
    def depth_size(self) -> tuple[int, int]:
        """(width, height) of the depth image."""
        return int(self.depth.shape[1]), int(self.depth.shape[0])


def scale_intrinsics(K: np.ndarray, from_size: tuple[int, int], to_size: tuple[int, int]) -> np.ndarray:
    """Intrinsics of an image resized from `from_size` to `to_size` (both (width, height)).

    K: [3, 3]. Pixel centres sit at integer coordinates, so the principal point maps as
    c' = (c + 0.5) * s - 0.5 (the convention of cv2.resize).
    """
    sx = to_size[0] / from_size[0]
    sy = to_size[1] / from_size[1]
    out = np.array(K, dtype=np.float64, copy=True)
    out[0, 0] *= sx
    out[0, 1] *= sx
    out[1, 1] *= sy
    out[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    out[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return out


def pose_problem(pose: np.ndarray, tol: float = 1e-3) -> str | None:
    """Why a camera-to-world matrix is unusable, or None when it is a rigid transform.

    pose: [4, 4]. Rejects non-finite entries (ScanNet writes -inf for lost tracking), a last row other
    than [0, 0, 0, 1], and a rotation block that is not orthonormal with determinant +1 within `tol`.
    """
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4):
        return f"pose has shape {pose.shape}, expected (4, 4)"
    if not np.all(np.isfinite(pose)):
        return "pose has non-finite entries (inf/nan)"
    if not np.allclose(pose[3], [0.0, 0.0, 0.0, 1.0], atol=tol):
        return f"pose last row is {pose[3].tolist()}, expected [0, 0, 0, 1]"
    R = pose[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=tol) or abs(np.linalg.det(R) - 1.0) > tol:
        return "pose rotation is not orthonormal with determinant +1 (non-rigid)"
    return None


def unproject_depth(
    depth: np.ndarray, K: np.ndarray, cam_to_world: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Back-project valid depth pixels to world points.

    depth: [h, w] float32 metres (0 = invalid); K: [3, 3]; cam_to_world: [4, 4].
    Returns (points [P, 3] float64 world frame, pixel indices [P] int64 into depth.ravel()).
    """
    w = depth.shape[1]
    flat = depth.reshape(-1)
    idx = np.flatnonzero(flat > 0)
    z = flat[idx].astype(np.float64)
    u = (idx % w).astype(np.float64)
    v = (idx // w).astype(np.float64)
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    cam = np.stack([x, y, z], axis=1)
    world = cam @ cam_to_world[:3, :3].T + cam_to_world[:3, 3]
    return world, idx


def points_agreeing_with_depth(
    xyz: np.ndarray, depth: np.ndarray, K: np.ndarray, world_to_cam: np.ndarray, tolerance: float
) -> np.ndarray:
    """[P] bool: points xyz [P,3] (world, metres) that project (nearest pixel) inside depth [h,w] (metres,
    0 = invalid; K [3,3] maps onto it) in front of the camera and agree with its depth within
    `tolerance` metres: the points this view sees. world_to_cam [4,4]."""
    cam = xyz @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
    z = cam[:, 2]
    seen = np.zeros(len(xyz), bool)
    front = np.flatnonzero(z > 1e-6)
    uv = cam[front] @ K.T
    u = np.rint(uv[:, 0] / uv[:, 2]).astype(np.int64)
    v = np.rint(uv[:, 1] / uv[:, 2]).astype(np.int64)
    h, w = depth.shape
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    at = front[inside]
    measured = depth[v[inside], u[inside]]
    seen[at] = (measured > 0) & (np.abs(measured - z[at]) <= tolerance)
    return seen
