"""The PLY files liftgs writes: coloured point clouds (scene clouds, query answers), read by MeshLab,
CloudCompare and open3d; and 3D Gaussians in the layout of the 3D Gaussian Splatting reference
implementation (graphdeco-inria/gaussian-splatting), read by splat viewers and the nerfstudio / gsplat
tools."""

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


SH_C0 = 0.28209479177387814  # the degree-0 real spherical harmonic, 1 / (2 sqrt(pi))


def gaussian_ply_properties(sh_degree: int) -> list[str]:
    """The vertex properties of a 3DGS PLY, in the reference implementation's order: position, normal
    (unused, zeros), SH DC, the higher SH bands (channel-major), opacity, scale, rotation (w, x, y, z)."""
    rest = 3 * ((sh_degree + 1) ** 2 - 1)
    return [
        *("x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"),
        *(f"f_rest_{i}" for i in range(rest)),
        *("opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"),
    ]


def write_gaussian_ply(
    path: Path,
    means: np.ndarray,
    quats: np.ndarray,
    scales: np.ndarray,
    opacities: np.ndarray,
    rgb: np.ndarray,
    sh_degree: int = 3,
) -> None:
    """N Gaussians as a binary little-endian 3DGS PLY, stored as the reference implementation stores them
    (it applies the activations when loading): log scales, logit opacity, unit quaternion (w, x, y, z),
    SH DC = (rgb - 0.5) / SH_C0 and zero higher bands up to `sh_degree` (3, the reference default; its
    loader expects 3 * ((d + 1)^2 - 1) f_rest properties). Written to a temporary name and renamed.

    means [N,3] metres, quats [N,4] (w,x,y,z; normalised here), scales [N,3] metres > 0, opacities [N] in
    [0,1] (clipped to [1e-7, 1 - 1e-7] so the logit is finite), rgb [N,3] in [0,1]."""
    n = len(means)
    shapes = {"means": (means, (n, 3)), "quats": (quats, (n, 4)), "scales": (scales, (n, 3))}
    shapes |= {"opacities": (opacities, (n,)), "rgb": (rgb, (n, 3))}
    for name, (array, shape) in shapes.items():
        if np.shape(array) != shape:
            raise ValueError(f"{path}: {name} must have shape {list(shape)}, got {list(np.shape(array))}")
    if sh_degree < 0:
        raise ValueError(f"{path}: sh_degree must be >= 0, got {sh_degree}")
    if n and float(np.min(scales)) <= 0:
        raise ValueError(f"{path}: scales must be positive metres (the file stores their logarithm)")
    quats = np.asarray(quats, np.float64)
    quats = quats / np.maximum(np.linalg.norm(quats, axis=1, keepdims=True), 1e-12)
    alpha = np.clip(np.asarray(opacities, np.float64), 1e-7, 1 - 1e-7)
    names = gaussian_ply_properties(sh_degree)
    rows = np.zeros((n, len(names)), np.float32)
    rows[:, 0:3] = means
    rows[:, 6:9] = (np.asarray(rgb, np.float64) - 0.5) / SH_C0
    rows[:, -8] = np.log(alpha / (1 - alpha))
    rows[:, -7:-4] = np.log(np.asarray(scales, np.float64))
    rows[:, -4:] = quats
    header = "".join(
        [
            f"ply\nformat binary_little_endian 1.0\nelement vertex {n}\n",
            *(f"property float {name}\n" for name in names),
            "end_header\n",
        ]
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    partial.write_bytes(header.encode("ascii") + rows.astype("<f4").tobytes())
    partial.replace(path)
