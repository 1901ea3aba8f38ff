"""ScanNet SensReader export: color/<i>.jpg, depth/<i>.png (uint16 mm), pose/<i>.txt (4x4 camera-to-world),
intrinsic/intrinsic_{color,depth}.txt (4x4), optional instance-filt/<i>.png and label-filt/<i>.png.

Frame names are not zero-padded and sort numerically. Poses of lost tracking are -inf: skipped, counted.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from liftgs.labeler.scans.base import FrameRecord, ScanError, ScanReader, natural_key
from liftgs.labeler.scans.images import FrameError, read_color, read_label_png, read_matrix, read_uint16_png
from liftgs.schemas.frame import Frame

DEPTH_SCALE = 1000.0  # uint16 units per metre


def looks_like(root: Path) -> bool:
    return (root / "color").is_dir() and (root / "depth").is_dir() and (root / "pose").is_dir()


class ScanNetReader(ScanReader):
    layout = "scannet"

    def __init__(self, root: Path):
        super().__init__(root)
        try:
            self.K_color = read_matrix(self.root / "intrinsic" / "intrinsic_color.txt", (4, 4))[:3, :3]
            self.K_depth = read_matrix(self.root / "intrinsic" / "intrinsic_depth.txt", (4, 4))[:3, :3]
        except FrameError as exc:
            raise ScanError(f"ScanNet scan {self.root}: {exc}") from None
        stems = sorted(
            (p.stem for p in (self.root / "color").iterdir() if p.suffix.lower() in (".jpg", ".png")),
            key=natural_key,
        )
        if not stems:
            raise ScanError(f"ScanNet scan {self.root}: no colour images in {self.root / 'color'}")
        color_ext = {p.stem: p for p in (self.root / "color").iterdir()}
        for stem in stems:
            pose_file = self.root / "pose" / f"{stem}.txt"
            try:
                pose = read_matrix(pose_file, (4, 4))
            except FrameError:
                pose = None
            files = {"color": color_ext[stem], "depth": self.root / "depth" / f"{stem}.png"}
            if (self.root / "instance-filt").is_dir():
                files["instance"] = self.root / "instance-filt" / f"{stem}.png"
            if (self.root / "label-filt").is_dir():
                files["label"] = self.root / "label-filt" / f"{stem}.png"
            self._add(stem, pose, files, pose_file)

    def _decode(self, record: FrameRecord) -> Frame:
        color = read_color(record.files["color"])
        depth = read_uint16_png(record.files["depth"]).astype(np.float32) / DEPTH_SCALE
        instance = (
            read_label_png(record.files["instance"], "instance") if "instance" in record.files else None
        )
        label = read_label_png(record.files["label"], "label") if "label" in record.files else None
        return Frame(
            color=color,
            depth=depth,
            K_color=self.K_color.copy(),
            K_depth=self.K_depth.copy(),
            cam_to_world=record.pose,
            frame_id=record.frame_id,
            index=record.index,
            instance=instance,
            label=label,
        )
