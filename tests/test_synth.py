"""liftgs-synth: determinism, ground truth consistent with geometry, readable as a ScanNet export."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from labeler.scans import iter_frames, open_scan
from labeler.synth.cli import main as synth_main
from labeler.synth.palette import ALL_COLORS, OBJECT_COLORS
from labeler.synth.room import OBJECT_CATEGORIES, make_room
from labeler.synth.scan import read_ground_truth
from schemas.frame import unproject_depth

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
    from labeler.synth.refer import referring_expressions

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
