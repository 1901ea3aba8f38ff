"""Fencing: a writer that lost its scene's lock (paused past the stale limit, its lock broken and taken by
another writer) can never change committed data, and a holder is judged dead by its pid only from its own
host *and* PID namespace. Real processes throughout: SIGSTOP / SIGCONT, `unshare --pid`."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from store_fixtures import fill_points, write_labels

from liftgs.labeler.synth.scan import SynthOptions, write_synthetic_scan
from liftgs.schemas.locks import LockHeldError, exclusive_lock, stale_reason
from liftgs.schemas.store import Store, StoreError
from liftgs.schemas.validate import validate_store

STALE_S = 2.0  # the stale limit every process of these tests uses (LIFTGS_LOCK_STALE_S)
BIN = Path(sys.executable).parent


def tree_digest(root: Path) -> dict[str, str]:
    """sha256 of every file under a store (lock files aside: they come and go with their holders)."""
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file() and ".locks" not in p.relative_to(root).parts
    }


def _wait_for(predicate, timeout: float = 120.0, what: str = "") -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def _staged(store: Path, scene: str) -> bool:
    return bool(list((store / ".staging").glob(f"{scene}~labels~*/labels/frames/color")))


@dataclass
class Paused:
    proc: subprocess.Popen
    output: str = ""


@contextlib.contextmanager
def paused_writer(argv: list[str], env: dict[str, str], store: Path, scene: str) -> Iterator[Paused]:
    """Start writer A, wait until it staged frames of `scene`, SIGSTOP it past the stale limit (its
    heartbeat stops with it) and yield while it is paused; on exit it is resumed and run to its end."""
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    a = Paused(proc)
    try:
        _wait_for(lambda: _staged(store, scene), what="A to stage its first frames")
        time.sleep(0.3)
        proc.send_signal(signal.SIGSTOP)
        time.sleep(STALE_S + 1.0)
        yield a
        proc.send_signal(signal.SIGCONT)
        a.output, _ = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGCONT)
            proc.kill()


@pytest.fixture()
def short_stale(monkeypatch) -> dict[str, str]:
    monkeypatch.setenv("LIFTGS_LOCK_STALE_S", str(STALE_S))
    return {**os.environ, "LIFTGS_LOCK_STALE_S": str(STALE_S)}


@pytest.mark.slow  # 16 s, two liftgs-label runs (make test-faults); the store-API test is in the default run
def test_a_paused_labeler_whose_lock_was_taken_commits_nothing_and_exits_non_zero(
    stub_bundles, short_stale, tmp_path: Path
):
    """liftgs-label A is paused early in its frames, past the stale limit; B (other settings) breaks the
    lock, labels and commits; A resumes: the store stays B's, byte for byte, and A says which scene it lost
    and why."""
    opts = SynthOptions(frames=8, width=160, height=120, depth_width=160, depth_height=120, objects=4)
    scan = write_synthetic_scan(tmp_path / "scans" / "room0", 3, opts)
    out = tmp_path / "store.zarr"
    label = [str(BIN / "liftgs-label"), str(scan), "--sam", str(stub_bundles["sam"])]
    label += ["--clip", str(stub_bundles["clip"]), "--out", str(out), "--set", "min_segment_pixels=30"]
    with paused_writer([*label, "--set", "amg.points_per_side=8"], short_stale, out, "room0") as a:
        b = subprocess.run(
            [*label, "--set", "amg.points_per_side=4"], env=short_stale, capture_output=True, text=True
        )
        assert b.returncode == 0 and "labeled 1 scene(s)" in b.stdout, b.stdout + b.stderr
        after_b = tree_digest(out)
    assert a.proc.returncode == 1, a.output
    assert "room0" in a.output and "lost the scene's lock" in a.output, a.output
    assert "broken and taken over" in a.output and "Traceback" not in a.output, a.output
    assert tree_digest(out) == after_b  # B's output, byte for byte
    store = Store.open(out)
    assert store.scene("room0").part_attrs("labels")["provenance"]["config"]["amg"]["points_per_side"] == 4
    assert not list((out / ".staging").iterdir()) and not list((out / ".locks").iterdir())
    assert validate_store(store) == [] and store.scene_table_problem() is None


def test_a_paused_store_writer_whose_lock_was_taken_cannot_commit_a_part(short_stale, tmp_path: Path):
    """The same race through the store API: A staged some frames, paused; B committed; A resumed. Before
    fencing, B's recovery deleted A's staging, zarr re-created its folders on A's next writes and A
    committed a part without the arrays it had staged before the pause."""
    path = tmp_path / "store.zarr"
    store = Store.create(path)
    helper = Path(__file__).with_name("store_fixtures.py")
    env = {**short_stale, "PYTHONPATH": os.pathsep.join([str(helper.parent), str(Path.cwd())])}
    with paused_writer([sys.executable, str(helper), str(path), "scene0", "0.3"], env, path, "scene0") as a:
        expected = write_labels(store, "scene0", seed=1)  # B, in this process
        after_b = tree_digest(path)
    assert a.proc.returncode != 0 and "SceneLockLostError" in a.output and "scene0" in a.output, a.output
    assert tree_digest(path) == after_b
    scene = store.scene("scene0")
    assert scene.part_attrs("labels")["provenance"] == {"stage": "test", "seed": 1}
    np.testing.assert_array_equal(scene.frame(2).color, expected["frames/color"][2])
    assert not list((path / ".staging").iterdir())
    assert validate_store(store) == []


def test_a_write_that_finds_its_staging_revoked_mid_write_says_the_lock_was_lost(tmp_path: Path, monkeypatch):
    """The race a loaded CI machine hit once: the next lock holder renamed the staging folder away between
    zarr making a file's parent and opening the file, so zarr raised FileNotFoundError inside an append.
    The writer says it lost the scene's lock (SceneLockLostError, naming the scene), not a raw traceback."""
    import zarr

    from liftgs.schemas.errors import SceneLockLostError

    store = Store.create(tmp_path / "store.zarr")
    original = zarr.Array.resize
    revoked = []

    def revoke_then_fail(self, shape):
        if not revoked:
            (folder,) = (tmp_path / "store.zarr" / ".staging").iterdir()
            folder.rename(folder.with_name(folder.name + ".revoked"))  # as the next holder revokes it
            revoked.append(folder)
            raise FileNotFoundError(2, "No such file or directory", str(folder))
        return original(self, shape)

    monkeypatch.setattr(zarr.Array, "resize", revoke_then_fail)
    with pytest.raises(
        SceneLockLostError, match=r"scene 'scene0': this writer lost the scene's lock.*revoked"
    ):
        write_labels(store, "scene0")
    assert revoked and not store.scene_table().num_rows


def test_a_commit_never_replaces_a_part_committed_meanwhile_unless_overwriting(tmp_path: Path):
    """Two writers staged under one lock: the second commit of a part finds the first one's and refuses
    (the install is a rename onto no part at all), unless it was opened with overwrite."""
    store = Store.create(tmp_path / "s.zarr")
    write_labels(store, "a")
    with (
        store.lock_scene("b") as lock,
        store.write_part("b", "points", lock=lock) as first,
        store.write_part("b", "points", lock=lock) as second,
    ):
        fill_points(first, seed=1)
        fill_points(second, seed=2)
        second.commit({"seed": 2})
        with pytest.raises(StoreError, match="another writer committed its 'points' part meanwhile"):
            first.commit({"seed": 1})
    assert store.scene("b").part_attrs("points")["provenance"] == {"seed": 2}
    assert not list((store.root / ".staging").iterdir())
    frame_tables = sorted(p.name for p in (store.root / "manifests" / "frames").iterdir())
    assert frame_tables == [
        f"a.labels.{store.part_commit('a', 'labels')}.parquet",
        f"b.points.{store.part_commit('b', 'points')}.parquet",
    ]  # the refused commit's table is gone
    with store.lock_scene("b") as lock, store.write_part("b", "points", lock=lock, overwrite=True) as w:
        fill_points(w, seed=3)
        w.commit({"seed": 3})
    assert store.scene("b").part_attrs("points")["provenance"] == {"seed": 3}


def test_the_heartbeat_flags_a_lost_lock_and_writing_stops(short_stale, tmp_path: Path):
    store = Store.create(tmp_path / "s.zarr")
    lock_file = store.root / ".locks" / "a.lock"
    with store.write_part("a", "labels") as writer:
        info = json.loads(lock_file.read_text())
        lock_file.write_text(json.dumps({**info, "token": "f" * 32, "pid": 1}))  # as if broken and taken
        _wait_for(lambda: writer.lease.lost() is not None, timeout=30, what="the heartbeat")
        assert "pid 1 on" in (writer.lease.lost() or "")
        with pytest.raises(StoreError, match="lost the scene's lock"):
            writer.record_frame(0, "0", "ok")
        with pytest.raises(StoreError, match="lost the scene's lock"):
            writer.commit({})
    assert json.loads(lock_file.read_text())["token"] == "f" * 32  # the new holder's lock is left alone
    assert store.scenes() == []


# ---- liveness across PID namespaces ---------------------------------------------------------------

HOLD = (
    "import sys, time; sys.path.insert(0, sys.argv[2])\n"
    "from pathlib import Path\n"
    "from schemas.locks import exclusive_lock\n"
    "with exclusive_lock(Path(sys.argv[1]), heartbeat=0.2):\n"
    "    print('HELD', flush=True)\n"
    "    time.sleep(120)\n"
)
TRY = (
    "import sys; sys.path.insert(0, sys.argv[2])\n"
    "from pathlib import Path\n"
    "from schemas.locks import LockHeldError, exclusive_lock\n"
    "try:\n"
    "    with exclusive_lock(Path(sys.argv[1])):\n"
    "        print('TOOK IT')\n"
    "except LockHeldError as exc:\n"
    "    print('HELD:', exc)\n"
)


def _unshare() -> list[str]:
    unshare = shutil.which("unshare")
    if unshare is None:
        pytest.skip("no unshare(1) here")
    probe = subprocess.run([unshare, "--pid", "--fork", "--mount-proc", "true"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip(f"cannot make a PID namespace here (root needed): {probe.stderr.decode().strip()}")
    return [unshare, "--pid", "--fork", "--mount-proc", "--kill-child"]


def test_a_live_holder_in_another_pid_namespace_keeps_its_lock(tmp_path: Path):
    """Same host name, other PID namespace (docker --network host, Kubernetes hostNetwork): its pid means
    nothing here, so only its heartbeat counts: held while it beats, stale after the limit once it stops."""
    path = tmp_path / "scene.lock"
    holder = subprocess.Popen(
        [*_unshare(), sys.executable, "-c", HOLD, str(path), str(Path.cwd())],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "HELD"
        info = json.loads(path.read_text())
        assert info["pidns"] and info["pidns"] != os.readlink("/proc/self/ns/pid")
        assert info["pid"] <= 3  # its pid inside the namespace: here it would name another process
        with pytest.raises(LockHeldError), exclusive_lock(path):
            pass
        assert stale_reason(path) is None
    finally:
        holder.kill()
        holder.wait()
    assert path.exists()
    assert stale_reason(path, stale_after=60) is None  # dead, but that is not provable from here ...
    time.sleep(1.2)
    assert "has not refreshed it" in (stale_reason(path, stale_after=1.0) or "")  # ... until the limit


def test_a_process_in_another_pid_namespace_does_not_break_a_live_lock_from_outside(tmp_path: Path):
    path = tmp_path / "scene.lock"
    command = [*_unshare(), sys.executable, "-c", TRY, str(path), str(Path.cwd())]
    with exclusive_lock(path):
        inside = subprocess.run(command, capture_output=True, text=True, timeout=60)
        assert inside.stdout.startswith("HELD:"), inside.stdout + inside.stderr
    inside = subprocess.run(command, capture_output=True, text=True, timeout=60)
    assert inside.stdout.strip() == "TOOK IT", inside.stdout + inside.stderr
