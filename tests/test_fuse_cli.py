"""liftgs-fuse as users run it: store contents, PLY output, resume after SIGKILL, shards, bad input."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from click.testing import CliRunner

from liftgs.labeler.fuse_cli import main as fuse_main
from liftgs.labeler.sharding import in_shard, parse_shard
from liftgs.labeler.synth.scan import SynthOptions, write_synthetic_scan
from liftgs.schemas.inspect_cli import main as inspect_main
from liftgs.schemas.store import Store
from liftgs.schemas.validate import validate_store

OPTS = SynthOptions(frames=4, width=160, height=120, depth_width=80, depth_height=60, objects=4)
POINT_ARRAYS = (
    "xyz",
    "rgb",
    "chunk_offset",
    "chunk_kind",
    "chunk_frames_offset",
    "chunk_frames",
    "gt_instance",
    "gt_label",
)


def _scans(root: Path, n: int) -> Path:
    for i in range(n):
        write_synthetic_scan(root / f"synth{i:04d}_00", 100 + i, OPTS)
    return root


def _arrays(store: Store) -> dict[str, np.ndarray]:
    out = {}
    for scene in store.scenes():
        reader = store.scene(scene)
        for name in POINT_ARRAYS:
            out[f"{scene}/{name}"] = np.asarray(reader.array("points", name)[:])
    return out


def test_fuse_writes_points_ply_and_summary(tmp_path: Path):
    scans = _scans(tmp_path / "scans", 2)
    args = [str(scans), "--out", str(tmp_path / "s.zarr"), "--window", "2", "--ply", str(tmp_path / "ply")]
    result = CliRunner().invoke(fuse_main, args)
    assert result.exit_code == 0, result.output
    assert (
        "fused 2 scene(s)" in result.output
        and "8 frames used" in result.output
        and "points/s" in result.output
    )
    store = Store.open(tmp_path / "s.zarr")
    assert store.scenes() == ["synth0000_00", "synth0001_00"] and validate_store(store) == []
    scene = store.scene("synth0000_00")
    assert scene.num_chunks == 1 + 3 and list(scene.chunk_kinds) == [0, 1, 1, 1]
    chunk = scene.chunk(0)
    assert (
        list(chunk.frames) == [0, 1, 2, 3] and chunk.gt_instance is not None and chunk.xyz.dtype == np.float32
    )
    assert scene.part_attrs("points")["provenance"]["voxel"] == 0.05
    ply = o3d.io.read_point_cloud(str(tmp_path / "ply" / "synth0000_00.ply"))
    np.testing.assert_allclose(np.asarray(ply.points), chunk.xyz, atol=1e-6)
    np.testing.assert_allclose(np.asarray(ply.colors) * 255, chunk.rgb, atol=0.51)
    assert store.frame_table().column("status").to_pylist() == ["ok"] * 8
    assert CliRunner().invoke(inspect_main, [str(tmp_path / "s.zarr")]).exit_code == 0
    again = CliRunner().invoke(fuse_main, [str(scans), "--out", str(tmp_path / "s.zarr")])
    assert "fused 0 scene(s) (2 already done" in again.output


def test_killed_run_resumes_to_the_same_store(tmp_path: Path):
    scans = _scans(tmp_path / "scans", 5)
    CliRunner().invoke(fuse_main, [str(scans), "--out", str(tmp_path / "ref.zarr"), "--window", "2"])
    reference = _arrays(Store.open(tmp_path / "ref.zarr"))
    target = tmp_path / "killed.zarr"
    cmd = [
        sys.executable,
        "-m",
        "liftgs.labeler.fuse_cli",
        str(scans),
        "--out",
        str(target),
        "--window",
        "2",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env={**os.environ})
    deadline = time.time() + 120
    while time.time() < deadline and not (target / "scenes" / "synth0000_00" / "points").exists():
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    partial = Store.open(target)
    assert len(partial.scenes()) < 5 and validate_store(partial) == []
    result = CliRunner().invoke(fuse_main, [str(scans), "--out", str(target), "--window", "2"])
    assert result.exit_code == 0, result.output
    resumed = _arrays(Store.open(target))
    assert resumed.keys() == reference.keys()
    for key, value in reference.items():
        np.testing.assert_array_equal(resumed[key], value, err_msg=key)


def test_shards_cover_every_scene_exactly_once(tmp_path: Path):
    names = [f"scene{i:04d}_00" for i in range(40)]
    picks = [[n for n in names if in_shard(n, (i, 3))] for i in range(3)]
    assert sorted(n for pick in picks for n in pick) == names and all(picks)
    assert parse_shard("2/3") == (2, 3)
    scans = _scans(tmp_path / "scans", 3)
    for i in range(2):
        result = CliRunner().invoke(
            fuse_main, [str(scans), "--out", str(tmp_path / "s.zarr"), "--shard", f"{i}/2"]
        )
        assert result.exit_code == 0, result.output
    assert Store.open(tmp_path / "s.zarr").scenes() == ["synth0000_00", "synth0001_00", "synth0002_00"]


def test_bad_arguments_and_unreadable_frames(tmp_path: Path):
    scans = _scans(tmp_path / "scans", 1)
    result = CliRunner().invoke(fuse_main, [str(scans), "--out", str(tmp_path / "s.zarr"), "--shard", "3/2"])
    assert result.exit_code == 2 and "0 <= I < N" in result.output
    (scans / "synth0000_00" / "depth" / "1.png").write_bytes(b"\x89PNG\r\n\x1a\nbroken")
    failed = CliRunner().invoke(
        fuse_main, [str(scans), "--out", str(tmp_path / "f.zarr"), "--on-error", "fail"]
    )
    assert failed.exit_code == 1 and "depth/1.png" in failed.output and "truncated PNG" in failed.output
    assert Store.open(tmp_path / "f.zarr").scenes() == []
    skipped = CliRunner().invoke(fuse_main, [str(scans), "--out", str(tmp_path / "k.zarr")])
    assert skipped.exit_code == 0 and "1 failed to read" in skipped.output
    rows = Store.open(tmp_path / "k.zarr").frame_table().to_pylist()
    assert [(r["frame_id"], r["status"]) for r in rows] == [
        ("0", "ok"),
        ("1", "failed"),
        ("2", "ok"),
        ("3", "ok"),
    ]
    assert "truncated PNG" in rows[1]["reason"]


@pytest.mark.parametrize(
    ("option", "message"),
    [
        (["--frame-stride", "0"], "--frame-stride"),
        (["--frame-stride", "-2"], "--frame-stride"),
        (["--voxel", "0"], "--voxel"),
        (["--voxel", "-1"], "--voxel"),
        (["--depth-range", "5", "1"], "MIN must be below MAX"),
        (["--window", "-3"], "--window"),
        (["--min-visible", "1.5"], "--min-visible"),
    ],
)
def test_bad_options_are_refused_before_any_work(synth_scan, tmp_path: Path, option, message):
    out = tmp_path / "store.zarr"
    result = CliRunner().invoke(fuse_main, [str(synth_scan), "--out", str(out), *option])
    assert result.exit_code == 2 and message in result.output, result.output
    assert not out.exists()


TSV_HEADER = (
    "id\traw_category\tcategory\tcount\tnyu40id\teigen13id\tnyuClass\tnyu40class\teigen13class\tModelNet40\t"
    "ModelNet10\tShapeNetCore55\tsynsetoffset\twnsynsetid\twnsynsetkey\tmpcat40\tmpcat40index"
)


def _tsv_row(raw: int, name: str, nyu40: str) -> str:
    """A row in scannetv2-labels.combined.tsv's real layout (empty cells where ScanNet has them)."""
    cells = [raw, name, name, 10, nyu40, 13, name, name, "furniture", "", "", "", "", "n0", f"{name}.n.01"]
    return "\t".join(map(str, [*cells, "furniture", 39]))


def test_a_label_map_carries_benchmark_ids_into_gt_label(tmp_path: Path):
    """liftgs-synth's label-filt ids mapped like ScanNet's raw ids (the room holds a chair, two tables and
    a sphere): chair (8) -> 5, table (5) -> 7, cylinder has no nyu40 id (void), sphere is not in the
    table (void)."""
    scans = _scans(tmp_path / "scans", 1)
    table = tmp_path / "scannetv2-labels.combined.tsv"
    rows = [
        _tsv_row(1, "wall", "1"),
        _tsv_row(8, "chair", "5"),
        _tsv_row(5, "table", "7"),
        _tsv_row(6, "cyl", ""),
    ]
    table.write_text("\n".join([TSV_HEADER, *rows]) + "\n")
    plain, mapped = tmp_path / "plain.zarr", tmp_path / "mapped.zarr"
    assert CliRunner().invoke(fuse_main, [str(scans), "--out", str(plain)]).exit_code == 0
    result = CliRunner().invoke(fuse_main, [str(scans), "--out", str(mapped), "--label-map", str(table)])
    assert result.exit_code == 0, result.output
    raw = np.asarray(Store.open(plain).scene("synth0000_00").array("points", "gt_label")[:])
    got = np.asarray(Store.open(mapped).scene("synth0000_00").array("points", "gt_label")[:])
    lut = {1: 1, 8: 5, 5: 7, 6: 0, 7: 0}
    expected = np.array([lut.get(int(v), 0) for v in raw])
    assert set(np.unique(got)) <= {0, 1, 5, 7} and {5, 7} <= set(np.unique(got))
    assert (got == expected).mean() > 0.99  # voting on mapped ids may settle a mixed voxel otherwise
    provenance = Store.open(mapped).scene("synth0000_00").part_attrs("points")["provenance"]
    assert provenance["label_map"]["column"] == "nyu40id" and len(provenance["label_map"]["sha256"]) == 64
    # a table without the column: named, with what was found
    result = CliRunner().invoke(
        fuse_main,
        [str(scans), "--out", str(tmp_path / "x.zarr"), "--label-map", str(table), "--label-column", "nyu20"],
    )
    assert (
        result.exit_code == 2
        and f"{table}: expected a tab-separated table whose header names" in result.output
    )
    assert "'nyu20'" in result.output and "found columns ['id', 'raw_category'" in result.output
