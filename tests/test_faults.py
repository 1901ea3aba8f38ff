"""Fault injection: kills at every visible store mutation, racing writers, bad scan folders.

Each case asserts that the store afterwards equals an uninterrupted one (tests/faults.py: store_digest)
or that the run ended with a clear error, and that nothing committed was lost or changed.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
import zarr
from click.testing import CliRunner
from faults import KILLED, KillServer, part_digest, store_digest

from liftgs.labeler.fuse_cli import main as fuse_main
from liftgs.labeler.synth.scan import SynthOptions, write_synthetic_scan
from liftgs.schemas.inspect_cli import main as inspect_main
from liftgs.schemas.store import Store

OPTS = SynthOptions(frames=3, width=96, height=72, depth_width=96, depth_height=72, objects=3)
FAST_LABEL = ["--set", "amg.points_per_side=4", "--set", "min_segment_pixels=10"]


@pytest.fixture(scope="module")
def server():
    with KillServer() as running:
        yield running


@pytest.fixture(scope="module")
def scans(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("fault_scans")
    for i in range(2):
        write_synthetic_scan(root / f"room{i}", 300 + i, OPTS)
    return root


def _fuse(scans: Path, out: Path, *extra: str) -> list:
    """The fork server's job: liftgs-fuse SCANS --out OUT --window 2 EXTRA."""
    return [
        "faults",
        "cli",
        "liftgs.labeler.fuse_cli",
        [str(scans), "--out", str(out), "--window", "2", *extra],
    ]


# `make test-faults`: every mutation killed on both sides. By default just after each one and just before
# the first: the store states a kill can leave (tests/faults.py: the points between two visible mutations
# are equivalent to the one just after the first of them), at half the runs.
BOTH_SIDES = os.environ.get("LIFTGS_FAULTS_BOTH_SIDES") == "1"


def _campaign(server, job, fresh, expected: dict, check=None, both_sides: bool = BOTH_SIDES) -> list[str]:
    """Kill `job(out)` at its visible mutations (after each, and before the first; before each too
    when `both_sides`), `check(out)` what the kill left, run the job again, compare with `expected`;
    the failures, which include every planned kill that did not happen (a campaign that killed nothing
    fails)."""
    code, total = server.run(job(fresh()))
    assert code == 0 and total > 0, (code, total)
    points = [("before", k) for k in range(1, total + 1 if both_sides else 2)]
    points += [("after", k) for k in range(1, total + 1)]
    failures = []
    killed = 0
    for when, k in points:
        out = fresh()
        code, _ = server.run(job(out), kill_at=k, when=when)
        if code != KILLED:
            failures.append(f"kill {when} mutation {k}/{total}: exited {code} instead of being killed")
            continue
        killed += 1
        if check is not None and (problem := check(out)):
            failures.append(f"kill {when} mutation {k}/{total}: {problem}")
        code, _ = server.run(job(out))
        if code != 0:
            failures.append(f"kill {when} mutation {k}/{total}: the rerun exited {code}")
        elif (found := store_digest(out)) != expected:
            diff = sorted(key for key in expected if expected[key] != found[key])
            failures.append(f"kill {when} mutation {k}/{total}: store differs in {diff}")
    if killed != len(points):  # every planned kill point was reached and killed the job
        failures.append(f"{killed} of {len(points)} planned kills happened")
    return failures


def test_a_kill_at_any_point_of_fusion_resumes_to_the_uninterrupted_store(
    server, scans: Path, tmp_path: Path
):
    reference = tmp_path / "reference.zarr"
    assert server.run(_fuse(scans, reference))[0] == 0
    expected = store_digest(reference)
    assert sorted(expected["scenes"]) == ["room0", "room1"] and expected["scene_table_problem"] is None
    trials = iter(range(1000))

    def fresh() -> Path:
        return tmp_path / f"t{next(trials)}" / "store.zarr"

    failures = _campaign(server, lambda out: _fuse(scans, out), fresh, expected)
    assert not failures, "\n".join(failures)


def test_a_kill_at_any_point_of_an_overwrite_loses_nothing(server, scans: Path, tmp_path: Path):
    """--overwrite under a kill: afterwards each scene holds its old part or its new one (never none, once
    the next writer has recovered the store), and a rerun gives what an uninterrupted --overwrite gives."""
    old = tmp_path / "old.zarr"
    assert server.run(_fuse(scans, old))[0] == 0
    new = tmp_path / "new.zarr"
    shutil.copytree(old, new)
    assert server.run(_fuse(scans, new, "--voxel", "0.08", "--overwrite"))[0] == 0
    expected = store_digest(new)
    old_store, new_store = Store.open(old), Store.open(new)
    versions = {
        scene: (part_digest(old_store, scene, "points"), part_digest(new_store, scene, "points"))
        for scene in ("room0", "room1")
    }
    assert all(a != b for a, b in versions.values())
    trials = iter(range(1000))

    def fresh() -> Path:
        out = tmp_path / f"t{next(trials)}" / "store.zarr"
        shutil.copytree(old, out)
        return out

    def old_or_new(out: Path) -> str:
        store = Store.open(out)
        store.recover()
        lost = [s for s, choices in versions.items() if part_digest(store, s, "points") not in choices]
        return f"{lost} hold neither their old nor their new points" if lost else ""

    job = lambda out: _fuse(scans, out, "--voxel", "0.08", "--overwrite")  # noqa: E731
    failures = _campaign(server, job, fresh, expected, check=old_or_new)
    assert not failures, "\n".join(failures)


def test_a_kill_after_the_last_commit_leaves_a_stale_manifest_row_that_inspect_reports_and_a_rerun_fixes(
    server, scans: Path, tmp_path: Path
):
    out = tmp_path / "s.zarr"
    # killed at the second manifest row: the second scene's commit rename is done, its row not written
    job = ["faults", "kill_on_call", "liftgs.schemas.store:Store._write_scene_row", 2, *_fuse(scans, out)]
    assert server.run(job)[0] == KILLED
    store = Store.open(out)
    assert store.scenes() == ["room0", "room1"]
    assert [r["scene"] for r in store.scene_table().to_pylist()] == ["room0", "room1"]  # computed on read
    result = CliRunner().invoke(inspect_main, [str(out)])
    assert result.exit_code == 1, result.output
    assert "1 scene row(s) missing or stale: room1" in result.output
    assert "rewrites them" in result.output
    result = CliRunner().invoke(fuse_main, [str(scans), "--out", str(out), "--window", "2"])
    assert result.exit_code == 0 and "2 already done" in result.output, result.output
    assert "killed runs left in 1 scene(s)" in result.output
    assert [r["scene"] for r in Store.open(out).scene_table().to_pylist()] == ["room0", "room1"]
    assert CliRunner().invoke(inspect_main, [str(out)]).exit_code == 0


@pytest.mark.slow  # 45 s (onnxruntime sessions per run); fusion's campaigns cover the same store protocol
def test_a_kill_at_any_point_of_labeling_resumes_to_the_uninterrupted_store(
    server, stub_bundles, scans: Path, tmp_path: Path
):
    one = tmp_path / "scans"
    shutil.copytree(scans / "room0", one / "room0")
    bundles = ["--sam", str(stub_bundles["sam-batched"]), "--clip", str(stub_bundles["clip"])]

    def label(out: Path) -> list:
        argv = [str(one), *bundles, *FAST_LABEL, "--frame-stride", "3", "--out", str(out)]  # one frame
        return ["faults", "cli", "liftgs.labeler.cli", argv]

    reference = tmp_path / "reference.zarr"
    assert server.run(label(reference))[0] == 0
    expected = store_digest(reference)
    assert list(expected["scenes"]) == ["room0"] and expected["scenes"]["room0"]["labels"]
    trials = iter(range(1000))

    def fresh() -> Path:
        return tmp_path / f"t{next(trials)}" / "store.zarr"

    failures = _campaign(server, label, fresh, expected)
    assert not failures, "\n".join(failures)


def test_first_writers_racing_to_create_a_store_keep_every_scene(server, tmp_path: Path):
    """Several processes create the same new store at the same moment and each commits its own scene:
    creation never wipes what another process committed (it was `open_group(mode="w")`)."""
    for round_ in range(4):
        out = tmp_path / f"race{round_}" / "store.zarr"
        jobs = [["faults", "create_and_write_points", str(out), f"s{i}", i] for i in range(6)]
        assert server.together(jobs) == [0] * 6
        store = Store.open(out)
        assert store.scenes() == [f"s{i}" for i in range(6)]
        assert store.scene_table_problem() is None
        assert store.attrs["schema_version"]


def test_an_unfinished_creation_by_an_older_liftgs_is_finished(scans: Path, tmp_path: Path):
    """Older releases wrote zarr.json first: a kill then left a Zarr group without liftgs attributes, and
    every later run exited 2 for good. Now a rerun finishes the creation."""
    out = tmp_path / "s.zarr"
    zarr.open_group(str(out), mode="w")
    zarr.open_group(str(out / "scenes"), mode="w")
    (out / ".staging").mkdir()
    result = CliRunner().invoke(fuse_main, [str(scans), "--out", str(out), "--window", "2"])
    assert result.exit_code == 0, result.output
    assert Store.open(out).scenes() == ["room0", "room1"]
    # a Zarr group that holds anything else is somebody's data: refused, untouched
    other = tmp_path / "other.zarr"
    zarr.open_group(str(other), mode="w").create_array("theirs", shape=(2,), dtype="f4")
    before = sorted(p.relative_to(other) for p in other.rglob("*"))
    result = CliRunner().invoke(fuse_main, [str(scans), "--out", str(other)])
    assert result.exit_code == 2 and "not a liftgs store" in result.output, result.output
    assert sorted(p.relative_to(other) for p in other.rglob("*")) == before


def test_a_second_writer_takes_the_lock_first_and_skips_without_working(
    scans: Path, tmp_path: Path, monkeypatch
):
    import liftgs.labeler.jobs

    out = tmp_path / "s.zarr"
    fused: list[str] = []
    original = liftgs.labeler.jobs.fuse_scan

    def counting(reader, *args, **kwargs):
        fused.append(reader.name)
        return original(reader, *args, **kwargs)

    monkeypatch.setattr(liftgs.labeler.jobs, "fuse_scan", counting)
    store = Store.create(out)
    with store.lock_scene("room0"):  # another process is writing room0
        result = CliRunner().invoke(fuse_main, [str(scans), "--out", str(out), "--window", "2"])
    assert result.exit_code == 0, result.output
    assert "room0: skipped" in result.output and "being written by another process" in result.output
    assert "fused 1 scene(s) (0 already done, 1 locked elsewhere" in result.output
    assert fused == ["room1"]  # room0 was not fused for nothing
    assert Store.open(out).scenes() == ["room1"]


@pytest.mark.parametrize(
    ("name", "why"),
    [
        ("room~1", "contains a '~'"),
        ("__room", "starts with '__'"),
        ("r" * 240, "is 240 bytes long, at most 200"),
    ],
)
def test_scan_folders_whose_names_cannot_be_scenes_are_refused_before_any_work(
    scans: Path, tmp_path: Path, name: str, why: str
):
    root = tmp_path / "scans"
    shutil.copytree(scans / "room0", root / "room0")
    shutil.copytree(scans / "room1", root / name)
    out = tmp_path / "s.zarr"
    result = CliRunner().invoke(fuse_main, [str(root), "--out", str(out)])
    assert result.exit_code == 2, result.output
    assert f"{root / name}: the name {why}" in result.output
    assert "rename the folder" in result.output and "Traceback" not in result.output
    assert not out.exists()


def test_an_unreadable_scan_is_skipped_under_on_error_skip_and_stops_the_job_under_fail(
    scans: Path, tmp_path: Path
):
    root = tmp_path / "scans"
    for name in ("room0", "room1"):
        shutil.copytree(scans / name, root / name)
    shutil.rmtree(root / "room0" / "intrinsic")  # a ScanNet export without its intrinsics
    out = tmp_path / "s.zarr"
    result = CliRunner().invoke(fuse_main, [str(root), "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "room0: skipped" in result.output and "1 unreadable: room0:" in result.output
    assert "(--on-error fail)" not in result.output
    assert Store.open(out).scenes() == ["room1"]
    result = CliRunner().invoke(
        fuse_main, [str(root), "--out", str(tmp_path / "f.zarr"), "--on-error", "fail"]
    )
    assert result.exit_code == 1 and "(--on-error fail)" in result.output, result.output
    # every scene that needed work unreadable: exit 1 (a script sees that nothing was fused) ...
    shutil.rmtree(root / "room1" / "intrinsic")
    result = CliRunner().invoke(fuse_main, [str(root), "--out", str(tmp_path / "none.zarr")])
    assert result.exit_code == 1, result.output
    assert "fused 0 scene(s) (0 already done, 0 locked elsewhere, 2 unreadable: room0:" in result.output
    # ... while a rerun with nothing left to do is a success
    result = CliRunner().invoke(fuse_main, [str(scans), "--out", str(out)])
    assert result.exit_code == 0 and "1 already done" in result.output, result.output


def test_the_odd_sized_frame_fails_on_every_run_whichever_thread_decodes_first(scans: Path, tmp_path: Path):
    """The reference size is the scan's first readable frame in record order, not the frame a decoding
    thread finished first: the same frame is the odd one on every run, and only it fails."""
    import cv2

    from liftgs.labeler.scans import FrameError, open_scan

    scan = tmp_path / "odd"
    shutil.copytree(scans / "room0", scan)
    (scan / "color" / "0.jpg").write_bytes(b"not a jpeg")  # frame 0 unreadable: frame 1 is the reference
    image = cv2.imread(str(scan / "color" / "2.jpg"))
    cv2.imwrite(str(scan / "color" / "2.jpg"), cv2.resize(image, (64, 48)))
    for order in ([2, 1, 0], [0, 1, 2], [2, 0, 1]):
        reader = open_scan(scan)  # a fresh reader, frames decoded in another order
        outcome = {}
        for i in order:
            try:
                reader.load(reader.records[i])
                outcome[i] = "ok"
            except FrameError as exc:
                outcome[i] = str(exc)
        assert outcome[1] == "ok", (order, outcome)
        assert "not a JPEG" in outcome[0]
        assert outcome[2].endswith(
            f"color/2.jpg: colour image is 64x48, the scan's first readable frame (1) is "
            f"{OPTS.width}x{OPTS.height}"
        ), outcome[2]


def test_an_encoder_exported_for_another_size_is_refused_when_the_bundle_opens(stub_bundles, tmp_path: Path):
    import json

    from liftgs.labeler.bundles import SamBundle
    from liftgs.schemas.bundles import BundleError

    sam = tmp_path / "sam"
    shutil.copytree(stub_bundles["sam"], sam)
    spec = json.loads((sam / "bundle.json").read_text())
    spec["image_size"] = 512  # the encoder was exported for 1024
    (sam / "bundle.json").write_text(json.dumps(spec))
    with pytest.raises(BundleError) as err:
        SamBundle(sam)
    message = str(err.value)
    assert str(sam / "encoder.onnx") in message and "axis 2 is 1024, expected 512" in message, message
    assert f"set image_size in {sam / 'bundle.json'}" in message
