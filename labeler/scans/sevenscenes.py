"""7-Scenes / tsdf-fusion layout: frame-XXXXXX.color.{jpg,png}, frame-XXXXXX.depth.png (uint16 mm, 0 and
65535 invalid), frame-XXXXXX.pose.txt (4x4 camera-to-world), camera-intrinsics.txt (3x3, shared by colour
and depth). Original 7-Scenes sequences ship no intrinsics file: the Kinect defaults below apply then.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from liftgs.labeler.scans.base import FrameRecord, ScanError, ScanReader, natural_key
from liftgs.labeler.scans.images import FrameError, read_color, read_matrix, read_uint16_png
from liftgs.schemas.frame import Frame

DEPTH_SCALE = 1000.0
INVALID_DEPTH = 65535
KINECT_DEFAULT_K = np.array([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]])


def looks_like(root: Path) -> bool:
    return any(root.glob("frame-*.depth.png"))


class SevenScenesReader(ScanReader):
    layout = "7scenes"

    def __init__(self, root: Path):
        super().__init__(root)
        k_file = self.root / "camera-intrinsics.txt"
        try:
            self.K = read_matrix(k_file, (3, 3)) if k_file.exists() else KINECT_DEFAULT_K.copy()
        except FrameError as exc:
            raise ScanError(f"7-Scenes scan {self.root}: {exc}") from None
        stems = sorted(
            {p.name.split(".")[0] for p in self.root.glob("frame-*.color.*")}
            | {p.name.split(".")[0] for p in self.root.glob("frame-*.depth.png")},
            key=natural_key,
        )
        if not stems:
            raise ScanError(f"7-Scenes scan {self.root}: no frame-*.color.* or frame-*.depth.png files")
        for stem in stems:
            pose_file = self.root / f"{stem}.pose.txt"
            try:
                pose = read_matrix(pose_file, (4, 4))
            except FrameError:
                pose = None
            color = next(
                (
                    self.root / f"{stem}.color.{ext}"
                    for ext in ("jpg", "png")
                    if (self.root / f"{stem}.color.{ext}").exists()
                ),
                self.root / f"{stem}.color.jpg",
            )
            self._add(stem, pose, {"color": color, "depth": self.root / f"{stem}.depth.png"}, pose_file)

    def _decode(self, record: FrameRecord) -> Frame:
        color = read_color(record.files["color"])
        raw = read_uint16_png(record.files["depth"])
        depth = raw.astype(np.float32) / DEPTH_SCALE
        depth[raw == INVALID_DEPTH] = 0.0
        return Frame(
            color=color,
            depth=depth,
            K_color=self.K.copy(),
            K_depth=self.K.copy(),
            cam_to_world=record.pose,
            frame_id=record.frame_id,
            index=record.index,
        )
