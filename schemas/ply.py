"""The PLY files liftgs writes (scene clouds, query answers): one format, read by MeshLab, CloudCompare and
open3d."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray) -> None:
    """A coloured binary little-endian PLY (float32 x y z, uchar red green blue) that MeshLab,
    CloudCompare and open3d open; written to a temporary name and renamed. xyz [P,3], rgb [P,3] uint8."""
    if xyz.ndim != 2 or xyz.shape[1] != 3 or rgb.shape != xyz.shape:
        raise ValueError(f"{path}: expected xyz and rgb of shape [P, 3], got {xyz.shape} and {rgb.shape}")
    vertices = np.empty(len(xyz), [("xyz", "<f4", 3), ("rgb", "u1", 3)])
    vertices["xyz"], vertices["rgb"] = xyz, rgb
    header = (
        f"ply\nformat binary_little_endian 1.0\nelement vertex {len(xyz)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    partial.write_bytes(header.encode("ascii") + vertices.tobytes())
    partial.replace(path)
