"""Instance predictions in the ScanNet benchmark's text format, over the store's fused points or, given the
scene's mesh, over the mesh vertices that the benchmark's evaluate_semantic_instance.py scores.

A mesh vertex takes the masks of its nearest fused point (scipy cKDTree) when that point lies within
`max_distance`; vertices farther from every point (parts of the mesh the labeled frames never saw) are in
no mask. The mesh must be in the frame of the scan's poses: ScanNet's <scene>_vh_clean_2.ply is, an
axis-aligned copy is not, and a mesh that the fused points barely cover is refused as probably misaligned.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from liftgs.evaluation.instance_ap import InstancePrediction

MESH_SUFFIX = "_vh_clean_2.ply"
MAX_DISTANCE = 0.1  # metres: two 5 cm voxels
MIN_COVERED = 0.5  # fraction of the mesh's vertices that must lie near a fused point


class MeshError(ValueError):
    """A scene mesh that is missing, unreadable or not in the frame of the fused points."""


def find_mesh(meshes: Path, scene: str) -> Path:
    """DIR/<scene>/<scene>_vh_clean_2.ply (ScanNet's scans/ folder) or DIR/<scene>_vh_clean_2.ply."""
    for path in (meshes / scene / f"{scene}{MESH_SUFFIX}", meshes / f"{scene}{MESH_SUFFIX}"):
        if path.is_file():
            return path
    raise MeshError(
        f"{meshes}: no mesh for scene {scene} (expected {scene}/{scene}{MESH_SUFFIX} or {scene}{MESH_SUFFIX})"
    )


def read_mesh_vertices(path: Path) -> np.ndarray:
    """[V,3] float64 vertex positions of a PLY mesh, in the file's vertex order (the order ScanNet's
    ground-truth files and the benchmark's mask files use)."""
    import open3d as o3d  # here: the commands that never read a mesh start without it

    mesh = o3d.io.read_triangle_mesh(str(path))
    vertices = np.asarray(mesh.vertices)
    if len(vertices) == 0:
        raise MeshError(f"{path}: no vertices (expected a PLY mesh such as ScanNet's {MESH_SUFFIX})")
    return vertices


def point_for_vertex(
    points: np.ndarray, vertices: np.ndarray, max_distance: float = MAX_DISTANCE, source: str = "mesh"
) -> np.ndarray:
    """points [P,3], vertices [V,3] (same frame, metres) -> [V] int64: the nearest point of each vertex,
    -1 where it is farther than max_distance. MeshError when under half the vertices are covered."""
    distance, nearest = cKDTree(points).query(vertices, k=1, distance_upper_bound=max_distance)
    covered = np.isfinite(distance)
    if covered.mean() < MIN_COVERED:
        raise MeshError(
            f"{source}: only {covered.mean():.0%} of its {len(vertices):,} vertices lie within "
            f"{max_distance} m of the fused points; is the mesh in the frame of the scan's poses (ScanNet's "
            f"{MESH_SUFFIX} is, an axis-aligned copy is not)?"
        )
    return np.where(covered, nearest, -1).astype(np.int64)


def write_predictions(
    out_dir: Path,
    scene: str,
    predictions: list[InstancePrediction],
    vertex_points: np.ndarray | None = None,
) -> Path:
    """out_dir/<scene>.txt with one line per instance, "pred_mask/<scene>_<k>.txt <label id> <confidence>",
    and one 0/1 line per point in each mask file: per fused point, or per mesh vertex when vertex_points
    ([V] int64 from point_for_vertex) is given. Confidences are written losslessly (Python's repr of the
    float): with fewer digits two predictions can tie in the file and the official script then ranks
    them differently, giving another AP than the one computed in memory."""
    masks = out_dir / "pred_mask"
    masks.mkdir(parents=True, exist_ok=True)
    lines = []
    for k, p in enumerate(predictions):
        mask = p.mask if vertex_points is None else np.where(vertex_points >= 0, p.mask[vertex_points], False)
        name = f"{scene}_{k:03d}.txt"
        np.savetxt(masks / name, mask.astype(np.uint8), fmt="%d")
        lines.append(f"pred_mask/{name} {p.label} {float(p.score)!r}")  # repr: the float, losslessly
    path = out_dir / f"{scene}.txt"
    path.write_text("\n".join(lines) + ("\n" if lines else ""))
    return path


class PredictionFileError(ValueError):
    """A prediction file of the benchmark's text format that cannot be read; the message names the file."""


def read_predictions(path: Path, num_points: int | None = None) -> list[InstancePrediction]:
    """The predictions of one scene from the benchmark's text format (what `write_predictions` writes,
    or any method's output in that format): "<mask file> <label id> <confidence>" per line, mask files
    relative to `path`'s folder, one 0/1 line per point. num_points: the expected mask length."""
    path = Path(path)
    predictions = []
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise PredictionFileError(f"{path}: cannot read: {exc}") from None
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        fields = line.split()
        try:
            name, label, score = fields[0], int(fields[1]), float(fields[2])
        except (IndexError, ValueError):
            raise PredictionFileError(
                f"{path}:{number}: expected '<mask file> <label id> <confidence>', got {line!r}"
            ) from None
        mask_path = (path.parent / name).resolve()
        if path.parent.resolve() not in mask_path.parents:
            raise PredictionFileError(f"{path}:{number}: mask file {name!r} lies outside {path.parent}")
        try:
            mask = np.loadtxt(mask_path, dtype=np.int64, ndmin=1)
        except (OSError, ValueError) as exc:
            raise PredictionFileError(f"{mask_path}: expected one 0/1 value per line: {exc}") from None
        if num_points is not None and len(mask) != num_points:
            raise PredictionFileError(
                f"{mask_path}: {len(mask)} values, expected {num_points} (one per point)"
            )
        predictions.append(InstancePrediction(mask != 0, label, score))
    return predictions
