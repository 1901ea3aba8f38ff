"""The shard-store contract: round trips, atomic commits under SIGKILL, validation, versions, locks, CLI."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zarr
from click.testing import CliRunner
from store_fixtures import T, write_labels, write_points

from liftgs.schemas.inspect_cli import main as inspect_main
from liftgs.schemas.store import SceneLockedError, Store, StoreError, StoreVersionError
from liftgs.schemas.validate import validate_store


def test_round_trip_every_array(tmp_path: Path):
    store = Store.create(tmp_path / "store.zarr")
    labels = write_labels(store, "scene0000_00")
    points = write_points(store, "scene0000_00")
    assert store.scenes() == ["scene0000_00"]
    scene = store.scene("scene0000_00")
    assert scene.num_frames == T and scene.num_chunks == 3
    offsets = labels["segments/frame_offset"]
    for t in range(T):
        frame = scene.frame(t)
        assert frame.frame_index == 2 * t and frame.frame_id == f"frame-{2 * t:06d}"
        for key, got in (
            ("frames/color", frame.color),
            ("frames/depth", frame.depth),
            ("semantics", frame.semantics),
            ("frames/K_color", frame.K_color),
            ("frames/K_depth", frame.K_depth),
            ("frames/cam_to_world", frame.cam_to_world),
        ):
            np.testing.assert_array_equal(got, labels[key][t])
            assert got.dtype == labels[key].dtype
        seg = scene.segments(t)
        lo, hi = offsets[t], offsets[t + 1]
        np.testing.assert_array_equal(seg.features, labels["segments/features"][lo:hi])
        np.testing.assert_array_equal(seg.area, labels["segments/area"][lo:hi])
        np.testing.assert_array_equal(seg.box, labels["segments/box"][lo:hi])
        np.testing.assert_array_equal(seg.pred_iou, labels["segments/pred_iou"][lo:hi])
        np.testing.assert_array_equal(seg.stability, labels["segments/stability"][lo:hi])
    assert scene.row_of_frame_index(4) == 2
    for c in range(3):
        chunk = scene.chunk(c)
        lo, hi = points["chunk_offset"][c], points["chunk_offset"][c + 1]
        np.testing.assert_array_equal(chunk.xyz, points["xyz"][lo:hi])
        np.testing.assert_array_equal(chunk.rgb, points["rgb"][lo:hi])
        np.testing.assert_array_equal(chunk.gt_instance, points["gt_instance"][lo:hi])
        flo, fhi = points["chunk_frames_offset"][c], points["chunk_frames_offset"][c + 1]
        np.testing.assert_array_equal(chunk.frames, points["chunk_frames"][flo:fhi])
        assert chunk.kind == points["chunk_kind"][c] and chunk.gt_label is None
    assert scene.part_attrs("points")["provenance"] == {"voxel": 0.05}
    assert validate_store(store) == []
    # manifests
    table = store.frame_table().to_pylist()
    assert [(r["frame_id"], r["status"]) for r in table][-1] == ("frame-000099", "skipped")
    assert len(table) == T + 1
    scenes = store.scene_table().to_pylist()
    assert scenes[0]["frames"] == T and scenes[0]["points"] == 100 and scenes[0]["has_points"]


def test_each_commit_writes_its_scene_row_and_the_table_is_assembled_on_read(tmp_path: Path):
    """The scene table is one small file per scene, written with each commit (no store-wide rebuild); a
    missing or stale row (a killed writer, an older liftgs) is computed on read and rewritten by recover."""
    store = Store.create(tmp_path / "s.zarr")
    write_labels(store, "a")
    write_points(store, "b")
    rows = store.root / "manifests" / "scenes"
    assert sorted(p.name for p in rows.iterdir()) == ["a.json", "b.json"]
    expected = store.scene_table().to_pylist()
    assert [(r["scene"], r["has_labels"], r["has_points"]) for r in expected] == [
        ("a", True, False),
        ("b", False, True),
    ]
    assert json.loads((rows / "b.json").read_text())["commits"]["points"] == store.part_commit("b", "points")
    write_points(store, "a")  # a second part rewrites the row for both commits
    assert store.scene_table().to_pylist()[0]["has_points"] and store.scene_table_problem() is None
    expected = store.scene_table().to_pylist()
    (rows / "a.json").unlink()
    (rows / "b.json").write_text(json.dumps({"commits": {"labels": None, "points": "0" * 32}, "row": {}}))
    (store.root / "manifests" / "scenes.parquet").write_bytes(b"an older liftgs's whole table")
    assert store.scene_table().to_pylist() == expected
    assert "2 scene row(s) missing or stale: a, b" in (store.scene_table_problem() or "")
    assert store.recover() == ["a", "b"]
    assert store.scene_table_problem() is None and store.scene_table().to_pylist() == expected
    assert not (store.root / "manifests" / "scenes.parquet").exists()


def test_sharding_keeps_file_count_small(tmp_path: Path):
    store = Store.create(tmp_path / "s.zarr")
    write_labels(store, "a")
    color_files = [
        p for p in (store.scene_dir("a") / "labels" / "frames" / "color").rglob("*") if p.is_file()
    ]
    # 5 frames, one chunk per frame, 2 chunks per shard: 3 shard files + zarr.json
    assert len(color_files) == 4


def test_sigkill_mid_scene_leaves_no_scene_and_rerun_succeeds(tmp_path: Path):
    path = tmp_path / "store.zarr"
    Store.create(path)
    helper = Path(__file__).with_name("store_fixtures.py")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(helper.parent), str(Path.cwd())])}
    proc = subprocess.Popen([sys.executable, str(helper), str(path), "scene0000_00", "0.5"], env=env)
    store = Store.open(path)
    deadline = time.time() + 60
    staged = "scene0000_00~labels~*/labels/frames/color"
    while time.time() < deadline and not list((path / ".staging").glob(staged)):
        time.sleep(0.05)
    time.sleep(0.6)  # mid-way through the frames
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert list((path / ".staging").iterdir()), "the writer had started"
    assert store.scenes() == []
    assert not store.has_part("scene0000_00", "labels")
    assert validate_store(store) == []
    write_labels(store, "scene0000_00")  # rerun, in this process
    assert store.scenes() == ["scene0000_00"]
    assert not list((path / ".staging").iterdir()), "leftovers of the killed writer are cleared"
    assert validate_store(store) == []


def test_exception_before_commit_changes_nothing(tmp_path: Path):
    store = Store.create(tmp_path / "s.zarr")
    write_labels(store, "a")
    before = store.scene("a").frame(0).color.copy()
    with pytest.raises(RuntimeError), store.write_part("a", "labels", overwrite=True) as writer:
        writer.write("frames/frame_index", np.arange(3))
        raise RuntimeError("disk on fire")
    np.testing.assert_array_equal(store.scene("a").frame(0).color, before)
    with (
        pytest.raises(StoreError, match="already has a committed 'labels' part"),
        store.write_part("a", "labels"),
    ):
        pass


def test_second_writer_of_a_scene_is_refused(tmp_path: Path):
    store = Store.create(tmp_path / "s.zarr")
    with store.lock_scene("a"):
        code = (
            "import sys; sys.path.insert(0, '.');"
            "from schemas.store import Store, SceneLockedError\n"
            f"try:\n    Store.open({str(store.root)!r}).lock_scene('a').__enter__()\n"
            "except SceneLockedError as e:\n    print('LOCKED', e)"
        )
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=Path.cwd())
        assert "LOCKED" in out.stdout and "another process" in out.stdout
        with pytest.raises(SceneLockedError), store.lock_scene("a"):
            pass  # a second lock in the same process is refused too


def _corrupt(store: Store, scene: str, array: str, data: np.ndarray | None) -> None:
    group = zarr.open_group(str(store.scene_dir(scene) / "labels"), mode="a")
    del group[array]
    if data is not None:
        group.create_array(array, data=data)


@pytest.mark.parametrize(
    ("array", "make", "message"),
    [
        ("segments/frame_offset", lambda d: d["segments/frame_offset"][:-1], "T+1"),
        ("segments/area", lambda d: d["segments/area"].astype(np.float32), "dtype float32, expected int64"),
        ("semantics", lambda d: None, "semantics: missing array"),
        ("segments/frame_offset", lambda d: d["segments/frame_offset"] + 1, "starts at 1"),
        ("frames/depth", lambda d: d["frames/depth"][0], "rank 2"),
    ],
)
def test_validation_catches_broken_arrays(tmp_path: Path, array, make, message):
    store = Store.create(tmp_path / "s.zarr")
    data = write_labels(store, "a")
    _corrupt(store, "a", array, make(data))
    problems = validate_store(store)
    assert any(message in p and array.split("/")[-1] in p for p in problems), problems
    result = CliRunner().invoke(inspect_main, [str(store.root)])
    assert result.exit_code == 1 and "INVALID" in result.output and message in result.output


def test_other_schema_version_is_a_clear_error(tmp_path: Path):
    store = Store.create(tmp_path / "s.zarr")
    meta = json.loads((store.root / "zarr.json").read_text())
    meta["attributes"]["liftgs"]["schema_version"] = 99
    (store.root / "zarr.json").write_text(json.dumps(meta))
    with pytest.raises(StoreVersionError, match=r"schema version 99.*reads versions 1, 2"):
        Store.open(store.root)
    result = CliRunner().invoke(inspect_main, [str(store.root)])
    assert result.exit_code == 2 and "schema version 99" in result.output


def test_not_a_store(tmp_path: Path):
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "file.txt").write_text("x")
    with pytest.raises(StoreError, match="not a liftgs store"):
        Store.open(tmp_path / "junk")
    with pytest.raises(StoreError, match="not empty and is not a liftgs store"):
        Store.create(tmp_path / "junk")


def test_inspect_cli_prints_counts_and_provenance(tmp_path: Path):
    store = Store.create(tmp_path / "s.zarr")
    write_labels(store, "scene0000_00")
    write_points(store, "scene0000_00")
    write_labels(store, "scene0001_00", seed=1)
    result = CliRunner().invoke(inspect_main, [str(store.root)])
    assert result.exit_code == 0, result.output
    assert "schema v2" in result.output and "2 scene(s)" in result.output and "valid" in result.output
    row = next(line for line in result.output.splitlines() if line.startswith("scene0000_00"))
    assert row.split()[2:6] == [str(T), str(int(store.scene("scene0000_00").segment_offsets[-1])), "100", "3"]
    assert '"voxel": 0.05' in result.output
    result = CliRunner().invoke(inspect_main, [str(store.root), "scene0001_00", "--json"])
    doc = json.loads(result.output)
    assert [s["scene"] for s in doc["scenes"]] == ["scene0001_00"] and doc["problems"] == []
    result = CliRunner().invoke(inspect_main, [str(store.root), "nope"])
    assert result.exit_code == 2 and "no scene 'nope'" in result.output


def test_part_writer_refuses_arrays_the_layout_does_not_have(tmp_path: Path):
    """schemas/layout.py owns names, dtypes and ranks: a writer cannot drift from what readers expect."""
    store = Store.create(tmp_path / "s.zarr")
    cases = [
        (
            lambda w: w.write("segments/area", np.zeros(3, np.float32)),
            "rank 1 float32, schemas.layout says rank 1 int64",
        ),
        (lambda w: w.write("bogus", np.zeros(3)), "has no array 'bogus'"),
        (lambda w: w.appender("frames/color", "uint8", (4, 4)), "rank 3 uint8, schemas.layout says rank 4"),
    ]
    for write, message in cases:
        with pytest.raises(StoreError, match=re.escape(message)), store.write_part("a", "labels") as writer:
            write(writer)
    assert not store.has_part("a", "labels")
