"""liftgs-synth: determinism, ground truth consistent with geometry, readable as a ScanNet export."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from liftgs.labeler.scans import iter_frames, open_scan
from liftgs.labeler.synth.cli import main as synth_main
from liftgs.labeler.synth.palette import ALL_COLORS, OBJECT_COLORS
from liftgs.labeler.synth.room import OBJECT_CATEGORIES, make_room
from liftgs.labeler.synth.scan import read_ground_truth
from liftgs.schemas.frame import unproject_depth

VOXEL = 0.05


def _digest(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def test_cli_is_deterministic_for_a_seed(tmp_path: Path):
    args = [
        "--scenes",
        "1",
        "--frames",
        "3",
        "--width",
        "80",
        "--height",
        "60",
        "--depth-width",
        "40",
        "--depth-height",
        "30",
        "--seed",
        "5",
        "--depth-noise",
        "0.01",
        "--holes",
        "0.05",
    ]
    r1 = CliRunner().invoke(synth_main, ["--out", str(tmp_path / "a"), *args])
    r2 = CliRunner().invoke(synth_main, ["--out", str(tmp_path / "b"), *args])
    assert r1.exit_code == 0 and r2.exit_code == 0, r1.output
    a, b = _digest(tmp_path / "a" / "synth0005_00"), _digest(tmp_path / "b" / "synth0005_00")
    assert a == b and "liftgs_gt.json" in a and "color/2.jpg" in a and "instance-filt/0.png" in a
    r3 = CliRunner().invoke(synth_main, ["--out", str(tmp_path / "c"), *args[:-6], "--seed", "6"])
    assert r3.exit_code == 0
    assert _digest(tmp_path / "c" / "synth0006_00")["depth/0.png"] != a["depth/0.png"]


def test_instance_pixels_back_project_inside_their_boxes(synth_scan: Path):
    gt = read_ground_truth(synth_scan)
    boxes = {i["instance_id"]: (np.array(i["box_min"]), np.array(i["box_max"])) for i in gt["instances"]}
    assert len({i["color"] for i in gt["instances"]}) == len(gt["instances"]), "colours are distinct"
    assert {i["category"] for i in gt["instances"]} <= set(OBJECT_CATEGORIES)
    reader = open_scan(synth_scan)
    seen: set[int] = set()
    for frame in iter_frames(reader):
        pts, idx = unproject_depth(frame.depth, frame.K_depth, frame.cam_to_world)
        inst = frame.instance.ravel()[idx]
        for iid, (lo, hi) in boxes.items():
            mine = pts[inst == iid]
            if len(mine) == 0:
                continue
            seen.add(iid)
            assert np.all(mine >= lo - VOXEL) and np.all(mine <= hi + VOXEL), f"instance {iid}"
    assert seen == set(boxes), "every object is seen by the trajectory"


def test_reads_like_a_scannet_export(synth_scan: Path):
    reader = open_scan(synth_scan)
    assert reader.layout == "scannet" and len(reader) == 6 and not reader.invalid_poses
    frame = reader.load(reader.records[0])
    assert frame.color.shape == (240, 320, 3) and frame.depth.shape == (120, 160)
    assert frame.instance.shape == (120, 160) and frame.label.shape == (120, 160)
    assert frame.K_color[0, 0] == pytest.approx(2 * frame.K_depth[0, 0], rel=1e-6)
    valid = frame.depth > 0
    assert valid.mean() > 0.99 and frame.depth[valid].max() < 8.0
    # labels agree with instances: every instance pixel has that instance's category
    gt = read_ground_truth(synth_scan)
    label_of = {i["instance_id"]: i["label_id"] for i in gt["instances"]}
    for iid in np.unique(frame.instance[frame.instance > 0]):
        assert np.all(frame.label[frame.instance == iid] == label_of[int(iid)])


def test_referring_expressions_single_out_the_target():
    from liftgs.labeler.synth.refer import referring_expressions

    def obj(i, category, color, x, y):
        return {"instance_id": i, "category": category, "color": color, "box_min": [x - 0.2, y - 0.2, 0],
                "box_max": [x + 0.2, y + 0.2, 0.5]}  # fmt: skip

    gt = {
        "scene": "s",
        "instances": [
            obj(1, "box", "red", 1, 1),
            obj(2, "box", "blue", 3, 1),
            obj(3, "sphere", "green", 1.2, 1.5),
        ],
    }
    rows = referring_expressions(gt)
    got = {r["description"]: (r["object_id"], r["anchor_ids"]) for r in rows}
    assert got == {
        "the red box": (1, []),
        "the blue box": (2, []),
        "the green sphere": (3, []),
        "the box closest to the green sphere": (1, [3]),
        "the box farthest from the green sphere": (2, [3]),
    }
    assert all(r["scene_id"] == "s" and r["object_name"] in ("box", "sphere") for r in rows)
    gt["instances"][1]["color"] = "red"  # two red boxes: colour alone no longer names one
    assert "the red box" not in {r["description"] for r in referring_expressions(gt)}


def test_scans_carry_scanrefer_style_expressions(synth_scan: Path):
    import json

    rows = json.loads((synth_scan / "liftgs_refer.json").read_text())
    ids = {o["instance_id"] for o in read_ground_truth(synth_scan)["instances"]}
    assert rows and {r["object_id"] for r in rows} <= ids
    assert {"scene_id", "object_id", "object_name", "ann_id", "description", "anchor_ids"} <= set(rows[0])


def test_palette_colours_are_apart_in_chromaticity():
    """The stub SAM and CLIP tell colours apart by chromaticity (3 rgb / sum), which shading keeps."""
    rgb = np.array(list(ALL_COLORS.values()), dtype=np.float64)
    chroma = 3.0 * rgb / rgb.sum(1, keepdims=True)
    d = np.linalg.norm(chroma[:, None] - chroma[None], axis=-1) + np.eye(len(rgb)) * 9
    assert d.min() >= 0.35


def test_rooms_cannot_be_memorised():
    """Colours, categories, counts and sizes vary per room: no colour -> category or colour -> place table
    holds across rooms, and every category comes in several colours."""
    rooms = [make_room(seed, 3 + seed % 8) for seed in range(24)]
    objects = [o for room in rooms for o in room.objects if o.instance_id > 0]
    colours_of = {c: {o.color_name for o in objects if o.category == c} for c in OBJECT_CATEGORIES}
    assert all(len(colours) >= 6 for colours in colours_of.values()), colours_of
    categories_of = {c: {o.category for o in objects if o.color_name == c} for c in OBJECT_COLORS}
    assert all(len(cats) >= 3 for cats in categories_of.values()), categories_of
    assert len({sum(o.instance_id > 0 for o in room.objects) for room in rooms}) == 8
    heights = [o.box()[1][2] for o in objects if o.category == "box"]
    assert max(heights) > 2 * min(heights)
    surfaces = {o.category: o.color_name for o in rooms[0].objects if o.instance_id == 0}
    assert len(set(surfaces.values())) == 3, "floor, walls and ceiling have their own tints"
    with pytest.raises(ValueError, match="objects_per_room"):
        make_room(0, len(OBJECT_COLORS) + 1)


def test_crowded_draws_restart_the_layout():
    room = make_room(30, 6)  # seed 30's first layout draw cannot fit 6 objects
    assert sum(o.instance_id > 0 for o in room.objects) == 6


def _footprint(obj) -> tuple[np.ndarray, float]:
    """(xy centre [2], radius): a circle around the mesh's footprint (its xy box centre)."""
    v = np.asarray(obj.mesh.vertices)[:, :2]
    centre = (v.min(0) + v.max(0)) / 2
    return centre, float(np.linalg.norm(v - centre, axis=1).max())


def test_grounding_rooms_need_more_than_colour():
    """The learning benchmark's style: colours repeat (2-4 objects per hue), new categories, objects on
    tables and shelves, objects touching, rooms of other shapes and heights, and still no mesh inside
    another."""
    from collections import Counter

    from liftgs.labeler.synth.style import GROUNDING

    rooms = [make_room(seed, 3 + seed % 8, GROUNDING) for seed in range(24)]
    shared = [max(Counter(o.color_name for o in r.objects if o.instance_id).values()) for r in rooms]
    assert sum(s >= 2 for s in shared) >= 12 and max(shared) <= 4, shared
    objects = [(r, o) for r in rooms for o in r.objects if o.instance_id > 0]
    assert {"shelf", "bottle", "bowl"} <= {o.category for _, o in objects}
    assert {r.shape for r in rooms} == {"rect", "L", "pillar", "alcove"}
    assert np.ptp([r.height for r in rooms]) > 0.4
    on = [(r, o) for r, o in objects if o.support]
    assert len(on) >= 10
    for room, o in on:  # standing on its support's surface, inside its footprint
        support = next(s for s in room.objects if s.instance_id == o.support)
        assert support.category in ("table", "shelf")
        lo, hi = o.box()
        slo, shi = support.box()
        centre = (lo + hi) / 2
        assert np.all(centre[:2] > slo[:2]) and np.all(centre[:2] < shi[:2])
        heights = np.unique(np.round(np.asarray(support.mesh.vertices)[:, 2], 6))
        assert np.isclose(heights, lo[2], atol=1e-6).any(), "on one of the support's board tops"
    touching = 0
    for room in rooms:
        floor = [o for o in room.objects if o.instance_id > 0 and not o.support]
        for i, a in enumerate(floor):
            (ca, ra), (alo, ahi) = _footprint(a), a.box()
            for x0, y0, x1, y1 in room.blocks:  # clear of the wall blocks
                assert ahi[0] <= x0 or alo[0] >= x1 or ahi[1] <= y0 or alo[1] >= y1
            for b in floor[i + 1 :]:
                (cb, rb), (blo, bhi) = _footprint(b), b.box()
                apart = np.linalg.norm(ca - cb) > ra + rb
                gap = np.max(np.maximum(blo[:2] - ahi[:2], alo[:2] - bhi[:2]))
                assert apart or gap >= -1e-3, (room.shape, a.category, b.category)
                touching += (not apart) and gap < 0.01
    assert touching >= 5


def test_a_grounding_scan_has_the_faults_of_a_real_capture(tmp_path: Path):
    """Depth at half the colour resolution, noisy and with holes, tracking lost on some frames (-inf
    poses, skipped by the reader), jittered poses: ground truth still back-projects near its objects."""
    from liftgs.labeler.synth.scan import style_options, write_synthetic_scan
    from liftgs.labeler.synth.style import GROUNDING

    scan = write_synthetic_scan(tmp_path / "synth0100_00", 100, style_options(GROUNDING, 12, 128, 96, 6))
    reader = open_scan(scan)
    lost = [p for p in (scan / "pose").iterdir() if "inf" in p.read_text()]
    assert lost and len(reader.invalid_poses) == len(lost) and len(reader) == 12 - len(lost)
    gt = read_ground_truth(scan)
    assert gt["room"]["style"] == "grounding" and gt["options"]["style"] == "grounding"
    assert {"10", "11", "12"} <= set(gt["categories"])
    boxes = {i["instance_id"]: (np.array(i["box_min"]), np.array(i["box_max"])) for i in gt["instances"]}
    inside, total, holes = 0, 0, []
    for frame in iter_frames(reader):
        assert frame.color.shape == (96, 128, 3) and frame.depth.shape == (48, 64)
        holes.append((frame.depth == 0).mean())
        pts, idx = unproject_depth(frame.depth, frame.K_depth, frame.cam_to_world)
        inst = frame.instance.ravel()[idx]
        for iid, (lo, hi) in boxes.items():
            mine = pts[inst == iid]
            inside += int(np.all((mine >= lo - 0.1) & (mine <= hi + 0.1), axis=1).sum())
            total += len(mine)
    assert total > 0 and inside / total > 0.95
    assert 0.0 < np.mean(holes) < 0.2


def test_point_lights_cast_shadows():
    """A plate 0.75 m up between a point light and the floor: the floor point on the line from the light
    through the plate's centre gets the ambient term only; a floor point the light sees gets more."""
    import open3d as o3d

    from liftgs.labeler.synth.render import RoomRenderer
    from liftgs.labeler.synth.room import Room, SceneObject
    from liftgs.labeler.synth.style import GROUNDING

    floor = o3d.geometry.TriangleMesh.create_box(4.0, 4.0, 0.05)
    floor.translate((0.0, 0.0, -0.05))
    plate = o3d.geometry.TriangleMesh.create_box(0.4, 0.4, 0.02)
    plate.translate((1.8, 1.8, 0.73))
    light = np.array([3.0, 2.0, 1.5])
    room = Room(
        4.0,
        4.0,
        2.6,
        [
            SceneObject(floor, 0, "floor", "brown", (150, 110, 80)),
            SceneObject(plate, 1, "box", "red", (205, 35, 35)),
        ],
        GROUNDING,
        lights=[light],
    )
    renderer = RoomRenderer(room)
    pose = np.eye(4)
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking straight down, image x along world x
    pose[:3, 3] = (2.0, 2.0, 2.5)
    K = np.array([[100.0, 0.0, 99.5], [0.0, 100.0, 99.5], [0.0, 0.0, 1.0]])
    hits = renderer.cast(K, pose, 200, 200)

    def shade_at(x: float, y: float) -> float:
        cam = np.linalg.inv(pose) @ np.array([x, y, 0.0, 1.0])
        u, v = (K @ cam[:3])[:2] / cam[2]
        return float(hits.shade[round(v), round(u)])

    shadow = 2 * np.array([2.0, 2.0]) - light[:2]  # light + 2 (plate centre - light) reaches z = 0
    assert shade_at(*shadow) == pytest.approx(GROUNDING.ambient, abs=1e-4)
    assert shade_at(2.0, 3.0) > GROUNDING.ambient + 0.1


def test_query_sets_isolate_one_skill_each():
    """unique colour: colour alone decides; shared colour: colour + category; category only: the one
    object of its category; absent: near misses that name no object."""
    from liftgs.labeler.synth.queries import skill_queries

    def obj(i: int, colour: str, category: str) -> dict:
        return {"instance_id": i, "color": colour, "category": category}

    gt = {
        "seed": 3,
        "instances": [
            obj(1, "red", "box"),
            obj(2, "red", "sphere"),
            obj(3, "blue", "box"),
            obj(4, "green", "table"),
            obj(5, "red", "sphere"),
        ],
    }
    sets = skill_queries(gt, ["box", "table", "sphere", "lamp"])
    assert [(q.text, q.instance_id) for q in sets["unique_colour"]] == [
        ("the blue box", 3),
        ("the green table", 4),
    ]
    assert [(q.text, q.instance_id) for q in sets["shared_colour"]] == [("the red box", 1)]  # two red spheres
    assert [(q.text, q.instance_id) for q in sets["category"]] == [("the table", 4)]
    absent = [q.text for q in sets["absent"]]
    assert len(absent) == 3 and all(q.instance_id == 0 for q in sets["absent"])
    named = {f"the {o['color']} {o['category']}" for o in gt["instances"]}
    colours, categories = {"red", "blue", "green"}, {"box", "sphere", "table"}
    for text in absent:  # a colour and a category of the room, never together
        _, colour, category = text.split()
        assert text not in named and colour in colours and category in categories
    assert skill_queries(gt, ["box", "table", "sphere", "lamp"]) == sets  # deterministic
