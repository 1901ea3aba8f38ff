"""Procedural indoor rooms: floor, walls, ceiling and object instances laid out without overlap.

World frame: z up, floor at z = 0, room spans [0, width] x [0, depth] metres. Deterministic for a seed and a
style (labeler.synth.style): the `BASIC` style draws exactly the rooms it always drew; the other styles'
extra draws come from a stream of their own.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d

from liftgs.labeler.synth.palette import OBJECT_COLORS, SURFACE_COLORS
from liftgs.labeler.synth.style import BASIC, SMALL_CATEGORIES, RoomStyle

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
    10: "shelf",
    11: "bottle",
    12: "bowl",
}
OBJECT_CATEGORIES = list(BASIC.categories)  # the basic style's (the first miniature's six)
LABEL_IDS = {name: i for i, name in CATEGORIES.items()}
ROOM_HEIGHT = 2.6  # the basic style's ceiling
WALL_MARGIN = 0.7  # objects keep this far from walls, so the camera path stays free


def style_categories(style: RoomStyle) -> dict[int, str]:
    """{label id: name} of the room surfaces and a style's object categories (a scan's ground truth)."""
    keep = {"wall", "floor", "ceiling", *style.categories}
    return {i: n for i, n in CATEGORIES.items() if n in keep}


@dataclass(frozen=True)
class SceneObject:
    """One mesh of the room. instance_id 0 = room surface (no instance ground truth). color_name is the
    palette name the object is painted in (its query word); rgb the albedo actually rendered (a shade of
    the palette colour in the styles that vary shades); support the instance id it stands on (0: floor)."""

    mesh: o3d.geometry.TriangleMesh
    instance_id: int
    category: str
    color_name: str
    rgb: tuple[int, int, int]
    support: int = 0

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
    style: RoomStyle = BASIC
    blocks: list[tuple[float, float, float, float]] = field(default_factory=list)  # x0, y0, x1, y1 walls
    shape: str = "rect"
    lights: list[np.ndarray] = field(default_factory=list)  # [3] point lights (the style's; none: BASIC)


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


MeshParts = tuple[o3d.geometry.TriangleMesh, float, list[tuple[float, float, float, float]]]


def _box_mesh(rng: np.random.Generator, small: bool) -> MeshParts:
    w, d, h = rng.uniform(0.08, 0.25, size=3) if small else rng.uniform(0.2, 0.7, size=3)
    mesh = _box((w, d, h), (-w / 2, -d / 2, 0.0))
    return mesh, float(np.hypot(w, d) / 2), []


def _table_mesh(rng: np.random.Generator, small: bool) -> MeshParts:
    w, d = rng.uniform(0.8, 1.2), rng.uniform(0.5, 0.8)
    h, top, leg = rng.uniform(0.68, 0.8), 0.05, 0.06
    mesh = _box((w, d, top), (-w / 2, -d / 2, h - top)) + _legs(w, d, leg, h - top)
    return mesh, float(np.hypot(w, d) / 2), [(float(h), w / 2, d / 2, 0.6)]


def _chair_mesh(rng: np.random.Generator, small: bool) -> MeshParts:
    w, d = rng.uniform(0.4, 0.55), rng.uniform(0.4, 0.55)
    seat, back, leg, t = rng.uniform(0.4, 0.5), rng.uniform(0.35, 0.55), 0.045, 0.05
    mesh = _box((w, d, t), (-w / 2, -d / 2, seat - t))
    mesh += _box((w, t, back), (-w / 2, d / 2 - t, seat))
    mesh += _legs(w, d, leg, seat - t)
    return mesh, float(np.hypot(w, d) / 2), []


def _lamp_mesh(rng: np.random.Generator, small: bool) -> MeshParts:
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
    return mesh, float(max(base, shade_r)), []


def _cylinder_mesh(rng: np.random.Generator, small: bool) -> MeshParts:
    r, h = (
        (rng.uniform(0.04, 0.1), rng.uniform(0.1, 0.3))
        if small
        else (rng.uniform(0.1, 0.3), rng.uniform(0.3, 1.0))
    )
    mesh = o3d.geometry.TriangleMesh.create_cylinder(radius=r, height=h, resolution=32)
    mesh.translate((0.0, 0.0, h / 2))
    return mesh, float(r), []


def _sphere_mesh(rng: np.random.Generator, small: bool) -> MeshParts:
    r = rng.uniform(0.05, 0.12) if small else rng.uniform(0.1, 0.35)
    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=r, resolution=24)
    mesh.translate((0.0, 0.0, r))
    return mesh, float(r), []


def _shelf_mesh(rng: np.random.Generator, small: bool) -> MeshParts:
    w, d, h, t = rng.uniform(0.6, 1.0), rng.uniform(0.3, 0.4), rng.uniform(1.2, 1.8), 0.03
    boards = [0.05, h / 3, 2 * h / 3, h - t]
    mesh = _box((t, d, h), (-w / 2, -d / 2, 0.0)) + _box((t, d, h), (w / 2 - t, -d / 2, 0.0))
    mesh += _box((w, 0.02, h), (-w / 2, d / 2 - 0.02, 0.0))  # back panel
    for z in boards:
        mesh += _box((w - 2 * t, d - 0.02, t), (-w / 2 + t, -d / 2, z - t))
    surfaces = [
        (z, w / 2 - t, d / 2 - 0.02, nxt - z - t)
        for z, nxt in zip(boards, [*boards[1:], h + 0.6], strict=True)
    ]
    return mesh, float(np.hypot(w, d) / 2), surfaces


def _bottle_mesh(rng: np.random.Generator, small: bool) -> MeshParts:
    r, h = rng.uniform(0.035, 0.06), rng.uniform(0.15, 0.28)
    body = o3d.geometry.TriangleMesh.create_cylinder(radius=r, height=h, resolution=24)
    body.translate((0.0, 0.0, h / 2))
    neck_h = 0.45 * h
    neck = o3d.geometry.TriangleMesh.create_cylinder(radius=0.35 * r, height=neck_h, resolution=16)
    neck.translate((0.0, 0.0, h + neck_h / 2))
    shoulder = o3d.geometry.TriangleMesh.create_cone(radius=r, height=0.25 * h, resolution=24)
    shoulder.translate((0.0, 0.0, h))
    return body + shoulder + neck, float(r), []


def _bowl_mesh(rng: np.random.Generator, small: bool) -> MeshParts:
    r = rng.uniform(0.07, 0.16)
    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=r, resolution=24)
    mesh.remove_vertices_by_mask(np.asarray(mesh.vertices)[:, 2] > 0.35 * r)  # an open cap, rim up
    mesh.translate((0.0, 0.0, r))
    return mesh, float(r), []


_MESHES = {  # category -> its mesh builder
    "box": _box_mesh,
    "table": _table_mesh,
    "chair": _chair_mesh,
    "lamp": _lamp_mesh,
    "cylinder": _cylinder_mesh,
    "sphere": _sphere_mesh,
    "shelf": _shelf_mesh,
    "bottle": _bottle_mesh,
    "bowl": _bowl_mesh,
}


def _object_mesh(category: str, rng: np.random.Generator, small: bool = False) -> MeshParts:
    """A mesh centred on x = y = 0 standing on z = 0, its footprint radius, and the surfaces other objects
    can stand on: (height, half width, half depth, headroom) in its own frame. `small`: the table-top size
    of a box, cylinder or sphere (bottles and bowls are always small)."""
    if category not in _MESHES:
        raise ValueError(f"unknown object category {category!r}")
    return _MESHES[category](rng, small)


def _shade(rgb: tuple[int, int, int], hsv_turn: tuple[float, float, float]) -> tuple[int, int, int]:
    """A shade of `rgb`: hue turned by hsv_turn[0] turns, saturation and value scaled by the others."""
    h, s, v = colorsys.rgb_to_hsv(*(c / 255.0 for c in rgb))
    out = colorsys.hsv_to_rgb((h + hsv_turn[0]) % 1.0, min(s * hsv_turn[1], 1.0), min(v * hsv_turn[2], 1.0))
    return tuple(round(c * 255) for c in out)  # type: ignore[return-value]


def _object_shade(
    rgb: tuple[int, int, int], style: RoomStyle, extra: np.random.Generator
) -> tuple[int, int, int]:
    """The albedo an object of palette colour `rgb` is painted with in `style` (its shift, its jitter)."""
    if style.shade_jitter == (0.0, 0.0, 0.0) and style.shade_shift == (0.0, 1.0, 1.0):
        return rgb
    jh, js, jv = style.shade_jitter
    sh, ss, sv = style.shade_shift
    turn = (
        sh + extra.uniform(-jh, jh),
        ss * extra.uniform(1 - js, 1 + js),
        sv * extra.uniform(1 - jv, 1 + jv),
    )
    return _shade(rgb, turn)


def _colours(n: int, palette: list[str], style: RoomStyle, extra: np.random.Generator) -> list[str]:
    """Palette names of n objects: `palette` in order, one each, or with same_colour_max > 1 a colour
    already used (by fewer than same_colour_max objects) half of the time."""
    if style.same_colour_max <= 1:
        return palette[:n]
    out: list[str] = []
    for _ in range(n):
        reuse = [c for c in dict.fromkeys(out) if out.count(c) < style.same_colour_max]
        fresh = [c for c in palette if c not in out]
        if reuse and (not fresh or extra.random() < 0.5):
            out.append(str(reuse[int(extra.integers(len(reuse)))]))
        else:
            out.append(fresh[0])
    return out


def _blocks(
    shape: str, width: float, depth: float, extra: np.random.Generator
) -> list[tuple[float, float, float, float]]:
    """Wall blocks (x0, y0, x1, y1) that make a `shape` room of the width x depth rectangle."""
    if shape == "rect":
        return []
    if shape == "L":  # a corner cut off
        bw, bd = extra.uniform(0.3, 0.42) * width, extra.uniform(0.3, 0.42) * depth
        x0 = 0.0 if extra.random() < 0.5 else width - bw
        y0 = 0.0 if extra.random() < 0.5 else depth - bd
        return [(x0, y0, x0 + bw, y0 + bd)]
    if shape == "pillar":
        side = extra.uniform(0.3, 0.5)
        x0, y0 = extra.uniform(1.3, width - 1.3 - side), extra.uniform(1.3, depth - 1.3 - side)
        return [(x0, y0, x0 + side, y0 + side)]
    if shape == "alcove":  # a wall brought forward but for a recess
        a, recess = extra.uniform(0.5, 0.8), extra.uniform(1.2, 1.8)
        along_x = extra.random() < 0.5
        length = width if along_x else depth
        r0 = extra.uniform(0.6, length - 0.6 - recess)
        spans = [(0.0, r0), (r0 + recess, length)]
        far = extra.random() < 0.5
        across = depth if along_x else width
        c0, c1 = (across - a, across) if far else (0.0, a)
        return [(s0, c0, s1, c1) if along_x else (c0, s0, c1, s1) for s0, s1 in spans]
    raise ValueError(f"unknown room shape {shape!r}")


def _rect_distance(x: float, y: float, block: tuple[float, float, float, float]) -> float:
    x0, y0, x1, y1 = block
    return float(np.hypot(max(x0 - x, 0.0, x - x1), max(y0 - y, 0.0, y - y1)))


def make_room(seed: int, objects_per_room: int = 6, style: RoomStyle = BASIC) -> Room:
    """A room with `objects_per_room` objects (1..12) of the style's categories drawn at random (so the
    same category comes in several colours and sizes); colours drawn from the palette, without repeats
    unless the style lets objects share one (labeler.synth.style)."""
    if not 1 <= objects_per_room <= len(OBJECT_COLORS):
        raise ValueError(f"objects_per_room must be in 1..{len(OBJECT_COLORS)}, got {objects_per_room}")
    rng = np.random.default_rng(seed)
    extra = np.random.default_rng(
        [seed, 1]
    )  # the styles' draws: BASIC makes none, its rooms stay as they were
    grow = 0.2 * max(0, objects_per_room - 6)  # crowded rooms are larger, so that every count fits
    width, depth = float(rng.uniform(4.5, 6.0)) + grow, float(rng.uniform(4.0, 5.0)) + grow
    shape = str(extra.choice(style.shapes)) if len(style.shapes) > 1 else style.shapes[0]
    if shape != "rect":
        width, depth = width + 0.8, depth + 0.6
    lo, hi = style.ceiling
    height = float(extra.uniform(lo, hi)) if hi > lo else lo
    surface_rgb = dict(SURFACE_COLORS)
    if style.surface_tints > 1 or style.shade_shift != (0.0, 1.0, 1.0):
        for name, rgb in surface_rgb.items():
            value = 1.0 + 0.08 * (int(extra.integers(style.surface_tints)) - (style.surface_tints - 1) / 2)
            surface_rgb[name] = _shade(
                rgb, (style.shade_shift[0], style.shade_shift[1], style.shade_shift[2] * value)
            )
    t = 0.05
    surfaces = [
        ("floor", "brown", _box((width, depth, t), (0.0, 0.0, -t))),
        ("ceiling", "white", _box((width, depth, t), (0.0, 0.0, height))),
        ("wall", "gray", _box((t, depth, height), (-t, 0.0, 0.0))),
        ("wall", "gray", _box((t, depth, height), (width, 0.0, 0.0))),
        ("wall", "gray", _box((width, t, height), (0.0, -t, 0.0))),
        ("wall", "gray", _box((width, t, height), (0.0, depth, 0.0))),
    ]
    blocks = _blocks(shape, width, depth, extra)
    surfaces += [
        ("wall", "gray", _box((x1 - x0, y1 - y0, height), (x0, y0, 0.0))) for x0, y0, x1, y1 in blocks
    ]
    objects = [SceneObject(mesh, 0, cat, color, surface_rgb[color]) for cat, color, mesh in surfaces]
    colors = list(rng.permutation(list(OBJECT_COLORS)))
    categories = [str(c) for c in rng.choice(list(style.categories), size=objects_per_room)]
    for _ in range(20):  # a crowded draw restarts the layout (the same stream continues: seeds that fit stay)
        layout = _place(categories, width, depth, rng, style, extra, blocks)
        if layout is not None:
            break
    else:
        raise RuntimeError(f"seed {seed}: could not place {objects_per_room} objects without overlap")
    names = _colours(objects_per_room, [str(c) for c in colors], style, extra)
    for i, (category, placed) in enumerate(zip(categories, layout, strict=True)):
        rgb = _object_shade(OBJECT_COLORS[names[i]], style, extra)
        objects.append(SceneObject(placed.mesh, i + 1, category, names[i], rgb, placed.support))
    lights = [_light(width, depth, height, blocks, extra) for _ in range(style.lights)]
    return Room(width, depth, height, objects, style, blocks, shape, lights)


def _light(width: float, depth: float, height: float, blocks: list, extra: np.random.Generator) -> np.ndarray:
    """[3] a point light under the ceiling, outside the wall blocks."""
    for _ in range(100):
        p = np.array([extra.uniform(0.5, width - 0.5), extra.uniform(0.5, depth - 0.5), height - 0.15])
        if all(_rect_distance(p[0], p[1], b) > 0.3 for b in blocks):
            return p
    return np.array([width / 2, depth / 2, height - 0.15])


@dataclass
class _Placed:
    mesh: o3d.geometry.TriangleMesh
    x: float
    y: float
    radius: float
    support: int = 0  # instance id (index + 1) it stands on; 0: the floor
    surfaces: list[tuple[np.ndarray, float, float, float, float]] = field(default_factory=list)
    # world surfaces: (rotation [2,2] local -> world, height, half width, half depth, headroom) at x, y


def _place(
    categories: list[str],
    width: float,
    depth: float,
    rng: np.random.Generator,
    style: RoomStyle = BASIC,
    extra: np.random.Generator | None = None,
    blocks: list[tuple[float, float, float, float]] | None = None,
) -> list[_Placed] | None:
    """Meshes placed without overlap (500 tries per object); None if one fails. With the style's
    on_support, small objects go onto a table's top or a shelf's boards (placed after the floor objects,
    a floor spot if no surface has room); with `touching`, a floor object is slid against one placed
    before until their boxes meet."""
    blocks = blocks or []
    wants_support = [
        style.on_support > 0
        and c in SMALL_CATEGORIES
        and extra is not None
        and extra.random() < style.on_support
        for c in categories
    ]
    order = [i for i, w in enumerate(wants_support) if not w] + [i for i, w in enumerate(wants_support) if w]
    placed: dict[int, _Placed] = {}
    for i in order:
        category = categories[i]
        spot = None
        if wants_support[i]:
            spot = _on_support(category, placed, rng)
        if spot is None:
            spot = _on_floor(
                category, placed, width, depth, rng, style, extra, blocks, small=wants_support[i]
            )
        if spot is None:
            return None
        placed[i] = spot
    return [placed[i] for i in range(len(categories))]


def _yaw(angle: float) -> np.ndarray:
    return o3d.geometry.get_rotation_matrix_from_xyz((0.0, 0.0, angle))


def _on_floor(
    category: str,
    placed: dict[int, _Placed],
    width: float,
    depth: float,
    rng: np.random.Generator,
    style: RoomStyle,
    extra: np.random.Generator | None,
    blocks: list[tuple[float, float, float, float]],
    small: bool = False,
) -> _Placed | None:
    floor = [p for p in placed.values() if p.support == 0]
    touch = bool(floor) and style.touching > 0 and extra is not None and extra.random() < style.touching
    for _ in range(500):
        mesh, radius, surfaces = _object_mesh(category, rng, small)
        if touch:
            anchor = floor[int(rng.integers(len(floor)))]
            angle = rng.uniform(0, np.pi)
            mesh.rotate(_yaw(angle), center=(0, 0, 0))
            x, y = _slide_against(mesh, anchor, rng.uniform(0, 2 * np.pi))
            others = [p for p in floor if p is not anchor]
        else:
            x = rng.uniform(WALL_MARGIN + radius, width - WALL_MARGIN - radius)
            y = rng.uniform(WALL_MARGIN + radius, depth - WALL_MARGIN - radius)
            others = floor
        inside = (
            WALL_MARGIN + radius <= x <= width - WALL_MARGIN - radius
            and WALL_MARGIN + radius <= y <= depth - WALL_MARGIN - radius
        )
        clear = all(np.hypot(x - p.x, y - p.y) > radius + p.radius + 0.15 for p in others)
        if inside and clear and all(_rect_distance(x, y, b) > radius + 0.4 for b in blocks):
            break
    else:
        return None
    if not touch:
        angle = rng.uniform(0, np.pi)
        mesh.rotate(_yaw(angle), center=(0, 0, 0))
    mesh.translate((x, y, 0.0))
    rot = _yaw(angle)[:2, :2]
    return _Placed(mesh, x, y, radius, 0, [(rot, *s) for s in surfaces])


def _slide_against(mesh: o3d.geometry.TriangleMesh, anchor: _Placed, direction: float) -> tuple[float, float]:
    """(x, y) for `mesh` (centred on 0, rotated) along `direction` from the anchor's centre, where their
    xy boxes just meet (bisection on the distance)."""
    v = np.asarray(mesh.vertices)[:, :2]
    a = np.asarray(anchor.mesh.vertices)[:, :2]
    a_lo, a_hi = a.min(0), a.max(0)
    u = np.array([np.cos(direction), np.sin(direction)])
    lo, hi = 0.0, anchor.radius + float(np.linalg.norm(v, axis=1).max()) + 0.01
    for _ in range(30):
        mid = (lo + hi) / 2
        c = np.array([anchor.x, anchor.y]) + mid * u
        b_lo, b_hi = v.min(0) + c, v.max(0) + c
        overlap = np.all(b_lo < a_hi) and np.all(a_lo < b_hi)
        lo, hi = (mid, hi) if overlap else (lo, mid)
    c = np.array([anchor.x, anchor.y]) + hi * u
    return float(c[0]), float(c[1])


def _on_support(category: str, placed: dict[int, _Placed], rng: np.random.Generator) -> _Placed | None:
    """A small object on a free spot of a table top or shelf board (50 tries), or None."""
    options = [(i, s) for i, p in placed.items() for s in p.surfaces]
    if not options:
        return None
    for _ in range(50):
        owner, (rot, z, hw, hd, headroom) = options[int(rng.integers(len(options)))]
        mesh, radius, _ = _object_mesh(category, rng, small=True)
        height = float(np.asarray(mesh.vertices)[:, 2].max())
        if hw <= radius or hd <= radius or height > headroom - 0.02:
            continue
        local = np.array([rng.uniform(-hw + radius, hw - radius), rng.uniform(-hd + radius, hd - radius)])
        base = placed[owner]
        x, y = (rot @ local) + np.array([base.x, base.y])
        neighbours = [
            p for p in placed.values() if p.support == owner + 1 and abs(p.mesh.get_min_bound()[2] - z) < 0.01
        ]
        if all(np.hypot(x - p.x, y - p.y) > radius + p.radius + 0.02 for p in neighbours):
            mesh.rotate(_yaw(rng.uniform(0, np.pi)), center=(0, 0, 0))
            mesh.translate((x, y, z))
            return _Placed(mesh, float(x), float(y), radius, owner + 1)
    return None


def look_at(eye: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """[4,4] OpenCV camera-to-world at `eye` looking at `target`, world z up, turned by `roll` radians
    about the optical axis."""
    f = target - eye
    f = f / np.linalg.norm(f)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r = r / np.linalg.norm(r)
    d = np.cross(f, r)
    c, s = np.cos(roll), np.sin(roll)
    r, d = c * r + s * d, -s * r + c * d
    pose = np.eye(4)
    pose[:3, :3] = np.stack([r, d, f], axis=1)
    pose[:3, 3] = eye
    return pose


def trajectory(room: Room, frames: int, seed: int) -> list[np.ndarray]:
    """Camera poses: on an ellipse near the walls, looking at the room's middle with some jitter; for a
    hand-held style, a wandering loop (radius and height vary, the camera rolls) that looks at objects
    and at the room's middle, never from inside a wall block or an object."""
    rng = np.random.default_rng(seed + 7919)
    cx, cy = room.width / 2, room.depth / 2
    ax, ay = room.width / 2 - 0.35, room.depth / 2 - 0.35
    if not room.style.handheld:
        poses = []
        for k in range(frames):
            a = 2 * np.pi * k / max(frames, 1) + rng.uniform(-0.05, 0.05)
            eye = np.array([cx + ax * np.cos(a), cy + ay * np.sin(a), rng.uniform(1.35, 1.65)])
            target = np.array(
                [cx + rng.uniform(-0.6, 0.6), cy + rng.uniform(-0.6, 0.6), rng.uniform(0.2, 0.5)]
            )
            poses.append(look_at(eye, target))
        return poses
    things = [o for o in room.objects if o.instance_id > 0]
    phase, turn = rng.uniform(0, 2 * np.pi), rng.choice([-1.0, 1.0])
    poses = []
    for k in range(frames):
        a = phase + turn * 2 * np.pi * k / max(frames, 1) + rng.normal(0.0, 0.1)
        scale = rng.uniform(0.6, 0.9)
        for _ in range(40):
            eye = np.array(
                [cx + scale * ax * np.cos(a), cy + scale * ay * np.sin(a), rng.uniform(1.15, 1.85)]
            )
            if _free(room, eye):
                break
            scale, a = scale * 0.93, a + rng.normal(0.0, 0.15)
        target = np.array([cx + rng.uniform(-0.8, 0.8), cy + rng.uniform(-0.8, 0.8), rng.uniform(0.2, 0.6)])
        if things and rng.random() < 0.6:
            lo, hi = things[int(rng.integers(len(things)))].box()
            target = (lo + hi) / 2
        if np.hypot(*(target - eye)[:2]) < 1.2:  # too close or steep: look across the room's middle instead
            target = np.array([cx, cy, 0.4])
        poses.append(look_at(eye, target, np.radians(rng.normal(0.0, room.style.roll_deg))))
    return poses


def _free(room: Room, eye: np.ndarray) -> bool:
    """Whether a camera at eye [3] stands clear of the walls, wall blocks and every object under it."""
    if not (0.3 < eye[0] < room.width - 0.3 and 0.3 < eye[1] < room.depth - 0.3):
        return False
    if any(_rect_distance(eye[0], eye[1], b) < 0.3 for b in room.blocks):
        return False
    for o in room.objects:
        if o.instance_id == 0:
            continue
        lo, hi = o.box()
        if hi[2] > eye[2] - 0.3 and lo[0] - 0.2 < eye[0] < hi[0] + 0.2 and lo[1] - 0.2 < eye[1] < hi[1] + 0.2:
            return False
    return True
