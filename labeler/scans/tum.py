"""TUM RGB-D: rgb.txt and depth.txt ("timestamp path" lines), groundtruth.txt ("t tx ty tz qx qy qz qw",
camera-to-world), depth PNGs uint16 with factor 5000.

Colour frames are associated with the nearest depth frame within `max_dt` seconds (0.02 s, as TUM's
associate.py), and get a pose interpolated (linear translation, slerp rotation) between the bracketing
ground-truth samples when both lie within `max_dt`. Intrinsics: a `camera-intrinsics.txt` (3x3) in the
folder if present, else the published calibration of the freiburg1/2/3 sensor named in the folder, else
TUM's ROS default (525, 525, 319.5, 239.5).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from liftgs.labeler.scans.base import FrameRecord, ScanError, ScanReader
from liftgs.labeler.scans.images import FrameError, read_color, read_matrix, read_uint16_png
from liftgs.schemas.frame import Frame

DEPTH_SCALE = 5000.0
FREIBURG_K = {  # fx, fy, cx, cy from the TUM RGB-D calibration page
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
}
ROS_DEFAULT_K = (525.0, 525.0, 319.5, 239.5)


def looks_like(root: Path) -> bool:
    return (root / "rgb.txt").is_file() and (root / "depth.txt").is_file()


def _read_list(path: Path) -> list[tuple[float, list[str]]]:
    """(timestamp, remaining fields) of every non-comment line."""
    if not path.is_file():
        raise ScanError(f"TUM scan: {path} is missing")
    rows = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.replace(",", " ").split()
        try:
            rows.append((float(fields[0]), fields[1:]))
        except ValueError:
            raise ScanError(f"{path}:{lineno}: expected a timestamp first, found {fields[0]!r}") from None
    return rows


def _intrinsics(root: Path) -> np.ndarray:
    k_file = root / "camera-intrinsics.txt"
    if k_file.exists():
        try:
            return read_matrix(k_file, (3, 3))
        except FrameError as exc:
            raise ScanError(str(exc)) from None
    fx, fy, cx, cy = next((v for k, v in FREIBURG_K.items() if k in str(root.resolve())), ROS_DEFAULT_K)
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


class TumReader(ScanReader):
    layout = "tum"

    def __init__(self, root: Path, max_dt: float = 0.02):
        super().__init__(root)
        self.K = _intrinsics(self.root)
        rgb = _read_list(self.root / "rgb.txt")
        depth = _read_list(self.root / "depth.txt")
        gt_path = self.root / "groundtruth.txt"
        gt = _read_list(gt_path)
        if not rgb:
            raise ScanError(f"TUM scan {self.root}: rgb.txt lists no frames")
        depth_t = np.array([t for t, _ in depth])
        gt_t = np.array([t for t, _ in gt])
        gt_values = [v for _, v in gt]
        for t, fields in sorted(rgb, key=lambda r: r[0]):
            frame_id = f"{t:.6f}"
            files = {"color": self.root / fields[0]}
            if len(depth_t):
                j = int(np.argmin(np.abs(depth_t - t)))
                if abs(depth_t[j] - t) <= max_dt:
                    files["depth"] = self.root / depth[j][1][0]
            if "depth" not in files:
                self.invalid_poses.append(
                    (frame_id, f"{self.root / 'depth.txt'}: no depth frame within {max_dt} s")
                )
                continue
            pose, why = self._pose_at(t, gt_t, gt_values, max_dt)
            self._add(frame_id, pose, files, f"{gt_path} ({why})" if why else gt_path)

    @staticmethod
    def _pose_at(
        t: float, gt_t: np.ndarray, gt_values: list[list[str]], max_dt: float
    ) -> tuple[np.ndarray | None, str]:
        if len(gt_t) == 0:
            return None, "no ground truth"
        hi = int(np.searchsorted(gt_t, t))
        lo = hi - 1
        try:
            if lo >= 0 and hi < len(gt_t) and t - gt_t[lo] <= max_dt and gt_t[hi] - t <= max_dt:
                a = np.array(gt_values[lo][:7], dtype=np.float64)
                b = np.array(gt_values[hi][:7], dtype=np.float64)
                w = 0.0 if gt_t[hi] == gt_t[lo] else (t - gt_t[lo]) / (gt_t[hi] - gt_t[lo])
                if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
                    return None, "non-finite ground truth"
                rot = Slerp([0.0, 1.0], Rotation.from_quat([a[3:], b[3:]]))([w])[0]
                trans = (1 - w) * a[:3] + w * b[:3]
            else:
                j = int(np.argmin(np.abs(gt_t - t)))
                if abs(gt_t[j] - t) > max_dt:
                    return None, f"no ground-truth pose within {max_dt} s"
                v = np.array(gt_values[j][:7], dtype=np.float64)
                if not np.all(np.isfinite(v)):
                    return None, "non-finite ground truth"
                rot, trans = Rotation.from_quat(v[3:]), v[:3]
        except ValueError as exc:  # zero-norm quaternion, short line
            return None, f"bad ground-truth line: {exc}"
        pose = np.eye(4)
        pose[:3, :3] = rot.as_matrix()
        pose[:3, 3] = trans
        return pose, ""

    def _decode(self, record: FrameRecord) -> Frame:
        color = read_color(record.files["color"])
        depth = read_uint16_png(record.files["depth"]).astype(np.float32) / DEPTH_SCALE
        return Frame(
            color=color,
            depth=depth,
            K_color=self.K.copy(),
            K_depth=self.K.copy(),
            cam_to_world=record.pose,
            frame_id=record.frame_id,
            index=record.index,
        )
