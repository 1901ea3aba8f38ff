"""How a family of synthetic rooms looks: the generator's knobs, as plain presets.

- `BASIC`: the first miniature (`liftgs-synth`'s default, the tests' rooms): an axis-aligned box room at a
  2.6 m ceiling, six categories on the floor, every object colour once per room, one directional light
  without shadows, an inward-looking elliptical camera path at a fixed field of view, perfect sensors.
  Colour alone tells the objects apart there.
- `GROUNDING`: the learning benchmark's rooms, where colour is not an instance key: 2-4 objects may share
  a hue (in shades that vary a little), nine categories, small objects on tables and shelves, objects
  touching, L-shaped rooms, pillars and alcoves, ceilings of 2.4-3.2 m, 2-3 point lights with shadows,
  textured floor, walls and objects, a hand-held-like camera (roll, a field of view drawn per scan, lost
  tracking), depth noise and dropouts, pose jitter, depth at half the colour resolution.
- `SHIFTED`: a second look the benchmark never trains on (its shifted held-out set): other shades of the
  same colour names (hue turned, less saturated, darker or brighter), warm and dimmer lights with lower
  ambient, other surface tints, more pillars and alcoves, wider fields of view, noisier depth.

Every draw a preset switches off is not made, so `BASIC` rooms are the rooms the generator always made.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

FLOOR_CATEGORIES = ("box", "table", "cylinder", "sphere", "chair", "lamp", "shelf")
SMALL_CATEGORIES = ("box", "cylinder", "sphere", "bottle", "bowl")  # what can stand on a table or shelf


@dataclass(frozen=True)
class RoomStyle:
    name: str
    categories: tuple[str, ...]  # object categories drawn (uniformly) for a room
    same_colour_max: int = 1  # objects that may share one palette colour in a room
    shade_jitter: tuple[float, float, float] = (0.0, 0.0, 0.0)  # per object: hue (turns), saturation, value
    shade_shift: tuple[float, float, float] = (0.0, 1.0, 1.0)  # every object: hue turn, saturation x, value x
    surface_tints: int = 1  # wall / floor / ceiling tints to choose from (1: the palette's surfaces)
    ceiling: tuple[float, float] = (2.6, 2.6)  # metres
    shapes: tuple[str, ...] = ("rect",)  # drawn per room: "rect", "L" (a corner cut off), "pillar", "alcove"
    on_support: float = 0.0  # chance that a small object stands on a table or shelf
    touching: float = 0.0  # chance that a floor object is placed against one already placed
    lights: int = 0  # point lights with shadows; 0: one directional light, no shadows
    light_tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    ambient: float = 0.45
    texture: float = 0.0  # amplitude of the albedo's procedural texture (planks, plaster, stripes)
    handheld: bool = False  # a hand-held-like path (roll, wander, looks at objects) instead of the ellipse
    hfov_deg: tuple[float, float] | None = None  # field of view drawn per scan; None: the options' hfov_deg
    roll_deg: float = 0.0
    lost_frames: float = 0.0  # share of frames whose tracking is lost (pose written as -inf, as ScanNet)
    pose_jitter: tuple[float, float] = (0.0, 0.0)  # written pose error: metres, degrees (sigma)
    depth_noise: float = 0.0  # sigma in metres at 1 m, grows with z^2 (added to the options')
    holes: float = 0.0  # share of depth pixels dropped in blobs (added to the options')
    depth_scale: float = 1.0  # depth resolution / colour resolution, for scans made from a style


BASIC = RoomStyle("basic", categories=("box", "table", "cylinder", "sphere", "chair", "lamp"))
GROUNDING = RoomStyle(
    "grounding",
    categories=("box", "table", "cylinder", "sphere", "chair", "lamp", "shelf", "bottle", "bowl"),
    same_colour_max=4,
    shade_jitter=(0.012, 0.08, 0.08),
    surface_tints=3,
    ceiling=(2.4, 3.2),
    shapes=("rect", "L", "pillar", "alcove"),
    on_support=0.6,
    touching=0.3,
    lights=3,
    texture=0.12,
    handheld=True,
    hfov_deg=(58.0, 78.0),
    roll_deg=8.0,
    lost_frames=0.08,
    pose_jitter=(0.01, 0.5),
    depth_noise=0.004,
    holes=0.02,
    depth_scale=0.5,
)
SHIFTED = replace(  # what differs from GROUNDING
    GROUNDING,
    name="shifted",
    shade_jitter=(0.015, 0.1, 0.1),
    shade_shift=(0.02, 0.8, 0.85),
    ceiling=(2.3, 3.4),
    shapes=("L", "pillar", "alcove"),
    lights=2,
    light_tint=(1.0, 0.9, 0.78),
    ambient=0.35,
    texture=0.18,
    hfov_deg=(70.0, 90.0),
    roll_deg=12.0,
    pose_jitter=(0.015, 0.8),
    depth_noise=0.008,
    holes=0.04,
)
STYLES: dict[str, RoomStyle] = {s.name: s for s in (BASIC, GROUNDING, SHIFTED)}


def room_style(name: str) -> RoomStyle:
    """The preset called `name` (a clear error naming the choices otherwise)."""
    if name not in STYLES:
        raise ValueError(f"unknown room style {name!r}; choose one of {', '.join(STYLES)}")
    return STYLES[name]
