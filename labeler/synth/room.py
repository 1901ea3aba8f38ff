"""Procedural indoor rooms: floor, walls, ceiling and object instances laid out without overlap.

World frame: z up, floor at z = 0, room spans [0, width] x [0, depth] metres. Deterministic for a seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from labeler.synth.palette import OBJECT_COLORS, SURFACE_COLORS

CATEGORIES: dict[int, str] = {
    1: "wall",
    2: "floor",
    3: "ceiling",
    4: "box",
    5: "table",
    6: "cylinder",
    7: "sphere",
    8: "chair",
    9: "lamp",
}
OBJECT_CATEGORIES = ["box", "table", "cylinder", "sphere", "chair", "lamp"]
LABEL_IDS = {name: i for i, name in CATEGORIES.items()}
ROOM_HEIGHT = 2.6
WALL_MARGIN = 0.7  # objects keep this far from walls, so the camera path stays free


@dataclass(frozen=True)
class SceneObject:
    """One mesh of the room. instance_id 0 = room surface (no instance ground truth)."""

    mesh: o3d.geometry.TriangleMesh
    instance_id: int
    category: str
    color_name: str
    rgb: tuple[int, int, int]

    @property
    def label_id(self) -> int:
        return LABEL_IDS[self.category]

    def box(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned 3D box (min [3], max [3]) in metres."""
        v = np.asarray(self.mesh.vertices)
        return v.min(axis=0), v.max(axis=0)


@dataclass(frozen=True)
class Room:
    width: float
    depth: float
    height: float
    objects: list[SceneObject]


def _box(size: tuple[float, float, float], corner: tuple[float, float, float]) -> o3d.geometry.TriangleMesh:
    mesh = o3d.geometry.TriangleMesh.create_box(*size)
    mesh.translate(corner)
    return mesh


def _legs(w: float, d: float, leg: float, height: float) -> o3d.geometry.TriangleMesh:
    """Four square legs of side `leg` and `height` at the corners of a w x d footprint centred on 0."""
    mesh = o3d.geometry.TriangleMesh()
    for x in (-w / 2, w / 2 - leg):
        for y in (-d / 2, d / 2 - leg):
            mesh += _box((leg, leg, height), (x, y, 0.0))
    return mesh


def _object_mesh(category: str, rng: np.random.Generator) -> tuple[o3d.geometry.TriangleMesh, float]:
    """A mesh centred on x = y = 0 standing on z = 0, and its footprint radius."""
    if category == "box":
        w, d, h = rng.uniform(0.2, 0.7, size=3)
        mesh = _box((w, d, h), (-w / 2, -d / 2, 0.0))
        return mesh, float(np.hypot(w, d) / 2)
    if category == "table":
        w, d = rng.uniform(0.8, 1.2), rng.uniform(0.5, 0.8)
        h, top, leg = rng.uniform(0.68, 0.8), 0.05, 0.06
        mesh = _box((w, d, top), (-w / 2, -d / 2, h - top)) + _legs(w, d, leg, h - top)
        return mesh, float(np.hypot(w, d) / 2)
    if category == "chair":
        w, d = rng.uniform(0.4, 0.55), rng.uniform(0.4, 0.55)
        seat, back, leg, t = rng.uniform(0.4, 0.5), rng.uniform(0.35, 0.55), 0.045, 0.05
        mesh = _box((w, d, t), (-w / 2, -d / 2, seat - t))
        mesh += _box((w, t, back), (-w / 2, d / 2 - t, seat))
        mesh += _legs(w, d, leg, seat - t)
        return mesh, float(np.hypot(w, d) / 2)
    if category == "lamp":
        base, pole, h = rng.uniform(0.12, 0.18), 0.04, rng.uniform(1.1, 1.6)
        shade_r, shade_h = rng.uniform(0.15, 0.25), rng.uniform(0.2, 0.3)
        mesh = o3d.geometry.TriangleMesh.create_cylinder(radius=base, height=0.04, resolution=24)
        mesh.translate((0.0, 0.0, 0.02))
        stem = o3d.geometry.TriangleMesh.create_cylinder(radius=pole, height=h - shade_h, resolution=12)
        stem.translate((0.0, 0.0, (h - shade_h) / 2))
        shade = o3d.geometry.TriangleMesh.create_cone(radius=shade_r, height=shade_h, resolution=24)
        shade.translate((0.0, 0.0, h - shade_h))
        mesh += stem
        mesh += shade
        return mesh, float(max(base, shade_r))
    if category == "cylinder":
        r, h = rng.uniform(0.1, 0.3), rng.uniform(0.3, 1.0)
        mesh = o3d.geometry.TriangleMesh.create_cylinder(radius=r, height=h, resolution=32)
        mesh.translate((0.0, 0.0, h / 2))
        return mesh, float(r)
    if category == "sphere":
        r = rng.uniform(0.1, 0.35)
        mesh = o3d.geometry.TriangleMesh.create_sphere(radius=r, resolution=24)
        mesh.translate((0.0, 0.0, r))
        return mesh, float(r)
    raise ValueError(f"unknown object category {category!r}")


def make_room(seed: int, objects_per_room: int = 6) -> Room:
    """A room with `objects_per_room` objects (1..12) of categories drawn at random (so the same category
    comes in several colours and sizes), colours drawn from the palette without repeats."""
    if not 1 <= objects_per_room <= len(OBJECT_COLORS):
        raise ValueError(f"objects_per_room must be in 1..{len(OBJECT_COLORS)}, got {objects_per_room}")
    rng = np.random.default_rng(seed)
    grow = 0.2 * max(0, objects_per_room - 6)  # crowded rooms are larger, so that every count fits
    width, depth = float(rng.uniform(4.5, 6.0)) + grow, float(rng.uniform(4.0, 5.0)) + grow
    t = 0.05
    surfaces = [
        ("floor", "brown", _box((width, depth, t), (0.0, 0.0, -t))),
        ("ceiling", "white", _box((width, depth, t), (0.0, 0.0, ROOM_HEIGHT))),
        ("wall", "gray", _box((t, depth, ROOM_HEIGHT), (-t, 0.0, 0.0))),
        ("wall", "gray", _box((t, depth, ROOM_HEIGHT), (width, 0.0, 0.0))),
        ("wall", "gray", _box((width, t, ROOM_HEIGHT), (0.0, -t, 0.0))),
        ("wall", "gray", _box((width, t, ROOM_HEIGHT), (0.0, depth, 0.0))),
    ]
    objects = [SceneObject(mesh, 0, cat, color, SURFACE_COLORS[color]) for cat, color, mesh in surfaces]
    colors = list(rng.permutation(list(OBJECT_COLORS)))
    categories = [str(c) for c in rng.choice(OBJECT_CATEGORIES, size=objects_per_room)]
    for _ in range(20):  # a crowded draw restarts the layout (the same stream continues: seeds that fit stay)
        layout = _place(categories, width, depth, rng)
        if layout is not None:
            break
    else:
        raise RuntimeError(f"seed {seed}: could not place {objects_per_room} objects without overlap")
    for i, (category, (mesh, _)) in enumerate(zip(categories, layout, strict=True)):
        color = str(colors[i])
        objects.append(SceneObject(mesh, i + 1, category, color, OBJECT_COLORS[color]))
    return Room(width, depth, ROOM_HEIGHT, objects)


def _place(
    categories: list[str], width: float, depth: float, rng: np.random.Generator
) -> list[tuple[o3d.geometry.TriangleMesh, tuple[float, float, float]]] | None:
    """Meshes placed without overlap (500 tries per object), with their (x, y, radius); None if one fails."""
    placed: list[tuple[o3d.geometry.TriangleMesh, tuple[float, float, float]]] = []
    for category in categories:
        for _ in range(500):
            mesh, radius = _object_mesh(category, rng)
            x = rng.uniform(WALL_MARGIN + radius, width - WALL_MARGIN - radius)
            y = rng.uniform(WALL_MARGIN + radius, depth - WALL_MARGIN - radius)
            if all(np.hypot(x - px, y - py) > radius + pr + 0.15 for _, (px, py, pr) in placed):
                break
        else:
            return None
        mesh.rotate(
            o3d.geometry.get_rotation_matrix_from_xyz((0.0, 0.0, rng.uniform(0, np.pi))), center=(0, 0, 0)
        )
        mesh.translate((x, y, 0.0))
        placed.append((mesh, (x, y, radius)))
    return placed


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """[4,4] OpenCV camera-to-world at `eye` looking at `target`, world z up."""
    f = target - eye
    f = f / np.linalg.norm(f)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r = r / np.linalg.norm(r)
    d = np.cross(f, r)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([r, d, f], axis=1)
    pose[:3, 3] = eye
    return pose


def trajectory(room: Room, frames: int, seed: int) -> list[np.ndarray]:
    """Camera poses on an ellipse near the walls, looking at the room's middle with some jitter."""
    rng = np.random.default_rng(seed + 7919)
    cx, cy = room.width / 2, room.depth / 2
    ax, ay = room.width / 2 - 0.35, room.depth / 2 - 0.35
    poses = []
    for k in range(frames):
        a = 2 * np.pi * k / max(frames, 1) + rng.uniform(-0.05, 0.05)
        eye = np.array([cx + ax * np.cos(a), cy + ay * np.sin(a), rng.uniform(1.35, 1.65)])
        target = np.array([cx + rng.uniform(-0.6, 0.6), cy + rng.uniform(-0.6, 0.6), rng.uniform(0.2, 0.5)])
        poses.append(look_at(eye, target))
    return poses
