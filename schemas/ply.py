"""The PLY files liftgs writes: coloured point clouds (scene clouds, query answers), read by MeshLab,
CloudCompare and open3d; and 3D Gaussians in the layout of the 3D Gaussian Splatting reference
implementation (graphdeco-inria/gaussian-splatting), read by splat viewers and the nerfstudio / gsplat
tools."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np


def _write_whole(path: Path, data: bytes) -> None:
    """`data` to `path` through a temporary name and a rename: a reader never sees half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    partial.write_bytes(data)
    partial.replace(path)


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
    _write_whole(path, header.encode("ascii") + vertices.tobytes())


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
    _write_whole(path, header.encode("ascii") + rows.astype("<f4").tobytes())


_PLY_TYPES = {
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
    "uchar": "u1",
    "uint8": "u1",
    "char": "i1",
    "int8": "i1",
    "ushort": "u2",
    "uint16": "u2",
    "short": "i2",
    "int16": "i2",
    "uint": "u4",
    "uint32": "u4",
    "int": "i4",
    "int32": "i4",
}


@dataclass(frozen=True)
class GaussianCloud:
    """3D Gaussians as a renderer takes them: means [N,3] metres, quats [N,4] (w,x,y,z) unit, scales
    [N,3] metres, opacities [N] in (0,1), rgb [N,3] in [0,1] (from the SH DC term; higher bands ignored)."""

    means: np.ndarray
    quats: np.ndarray
    scales: np.ndarray
    opacities: np.ndarray
    rgb: np.ndarray

    def covariances(self) -> np.ndarray:
        """[N,3,3] R diag(scales^2) R^T, the form splat viewers (viser) take."""
        w, x, y, z = self.quats.T
        R = np.stack(
            [
                np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
                np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
                np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
            ],
            axis=1,
        )
        return (R * self.scales[:, None, :] ** 2) @ R.transpose(0, 2, 1)


def _vertex_header(f: BinaryIO, path: Path) -> tuple[int, list[tuple[str, str]]]:
    """Read a PLY header up to end_header: (vertex count, numpy fields of the vertex properties). The
    vertex element must come first and the format be binary_little_endian (ValueError naming `path`)."""
    fields: list[tuple[str, str]] = []
    count, in_vertex, fmt = 0, False, ""
    while True:
        line = f.readline()
        if not line:
            raise ValueError(f"{path}: the PLY header has no end_header line")
        words = line.decode("ascii", "replace").split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "end_header":
            break
        if words[0] == "format":
            fmt = words[1]
        elif words[0] == "element":
            in_vertex = words[1] == "vertex"
            if in_vertex:
                count = int(words[2])
            elif not fields:
                raise ValueError(f"{path}: expected the vertex element first, found {words[1]!r}")
        elif words[0] == "property" and in_vertex:
            if words[1] == "list" or words[1] not in _PLY_TYPES:
                raise ValueError(f"{path}: unsupported vertex property {' '.join(words[1:])!r}")
            fields.append((words[2], "<" + _PLY_TYPES[words[1]]))
    if fmt != "binary_little_endian":
        raise ValueError(f"{path}: format {fmt!r}; 3DGS PLY files are binary_little_endian")
    return count, fields


def read_gaussian_ply(path: Path) -> GaussianCloud:
    """A binary little-endian 3DGS PLY (written by the reference implementation, gsplat, nerfstudio or
    liftgs), activated as the reference implementation's loader does: exp scales, sigmoid opacity,
    normalised quaternion, rgb = 0.5 + SH_C0 * f_dc. Raises ValueError naming the file and what is
    missing."""
    path = Path(path)
    with path.open("rb") as f:
        if f.readline().strip() != b"ply":
            raise ValueError(f"{path}: not a PLY file (no 'ply' magic line)")
        count, fields = _vertex_header(f, path)
        vertex = np.frombuffer(f.read(count * np.dtype(fields).itemsize), dtype=np.dtype(fields), count=count)
    names = set(vertex.dtype.names or ())
    need = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity"]
    need += [f"scale_{i}" for i in range(3)] + [f"rot_{i}" for i in range(4)]
    missing = [n for n in need if n not in names]
    if missing:
        raise ValueError(f"{path}: not a 3D Gaussian Splatting PLY: no vertex properties {missing}")

    def stack(*keys: str) -> np.ndarray:
        return np.stack([vertex[k].astype(np.float64) for k in keys], axis=1)

    quats = stack("rot_0", "rot_1", "rot_2", "rot_3")
    return GaussianCloud(
        stack("x", "y", "z").astype(np.float32),
        (quats / np.maximum(np.linalg.norm(quats, axis=1, keepdims=True), 1e-12)).astype(np.float32),
        np.exp(stack("scale_0", "scale_1", "scale_2")).astype(np.float32),
        (1 / (1 + np.exp(-vertex["opacity"].astype(np.float64)))).astype(np.float32),
        np.clip(0.5 + SH_C0 * stack("f_dc_0", "f_dc_1", "f_dc_2"), 0, 1).astype(np.float32),
    )
