"""The store's lock files (schemas.locks): exclusive across processes, free at once when the holder dies on
this host, free after the stale limit when its host went away, never stolen from a live holder, and the
file-system check that refuses object-storage mounts."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from liftgs.schemas.locks import LockHeldError, exclusive_lock, file_system_problem, mount_of, stale_reason
from liftgs.schemas.store import SceneLockedError, Store, StoreError

HOLD = (
    "import sys, time; sys.path.insert(0, '.')\n"
    "from pathlib import Path\n"
    "from schemas.locks import exclusive_lock\n"
    "with exclusive_lock(Path(sys.argv[1])):\n"
    "    print('HELD', flush=True)\n"
    "    time.sleep(60)\n"
)


def _holder_process(path: Path) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(path)], stdout=subprocess.PIPE, text=True, cwd=Path.cwd()
    )
    assert proc.stdout is not None and proc.stdout.readline().strip() == "HELD"
    return proc


def _fake_lock(
    path: Path, host: str, pid: int, start: str = "", age_s: float = 0.0, namespace: bool = True
) -> None:
    """A lock file naming `host`/`pid`; `namespace`: with this process's boot id and PID namespace (as a
    holder in this namespace writes them), else without (as an older liftgs or another namespace)."""
    info = {"host": host, "pid": pid, "start": start, "token": "x" * 32}
    if namespace:
        info |= {"boot": Path("/proc/sys/kernel/random/boot_id").read_text().strip()}
        info |= {"pidns": os.readlink("/proc/self/ns/pid")}
    path.write_text(json.dumps(info))
    if age_s:
        then = time.time() - age_s
        os.utime(path, (then, then))


def test_a_live_holder_in_another_process_keeps_the_lock_and_its_death_frees_it(tmp_path: Path):
    path = tmp_path / "scene.lock"
    proc = _holder_process(path)
    try:
        held = pytest.raises(LockHeldError, match=f"pid {proc.pid} on {socket.gethostname()}")
        with held, exclusive_lock(path):
            pass
        assert stale_reason(path) is None
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert path.exists()  # a killed holder leaves its file ...
    assert "no longer running" in (stale_reason(path) or "")
    with exclusive_lock(path) as me:  # ... which the next process breaks at once
        assert json.loads(path.read_text())["token"] == me.token
    assert not path.exists()


def test_a_second_lock_in_the_same_process_is_refused(tmp_path: Path):
    path = tmp_path / "scene.lock"
    with exclusive_lock(path), pytest.raises(LockHeldError), exclusive_lock(path):
        pass


def test_a_lock_of_another_host_is_held_until_its_heartbeat_is_older_than_the_limit(tmp_path: Path):
    path = tmp_path / "scene.lock"
    _fake_lock(path, "some-other-node", 1)
    with pytest.raises(LockHeldError, match="pid 1 on some-other-node"), exclusive_lock(path):
        pass
    _fake_lock(path, "some-other-node", 1, age_s=300)
    assert "has not refreshed it for 3" in (stale_reason(path) or "")
    with exclusive_lock(path, stale_after=120):
        assert json.loads(path.read_text())["host"] == socket.gethostname()


def test_a_reused_pid_does_not_keep_a_dead_holders_lock(tmp_path: Path):
    """The lock names pid and start time: this test's own pid with another start time is a dead holder."""
    path = tmp_path / "scene.lock"
    _fake_lock(path, socket.gethostname(), os.getpid(), start="1")
    assert "no longer running" in (stale_reason(path) or "")
    with exclusive_lock(path):
        pass


def test_a_holder_that_names_no_pid_namespace_is_judged_by_its_heartbeat_only(tmp_path: Path):
    """A lock of this host name without boot id and PID namespace (an older liftgs, or /proc hidden): its
    pid may belong to another namespace, so a dead-looking pid does not free it before the limit."""
    path = tmp_path / "scene.lock"
    _fake_lock(path, socket.gethostname(), 2**22 - 7, namespace=False)
    assert stale_reason(path) is None
    with pytest.raises(LockHeldError), exclusive_lock(path):
        pass
    _fake_lock(path, socket.gethostname(), 2**22 - 7, namespace=False, age_s=300)
    assert "has not refreshed it" in (stale_reason(path) or "")


def test_the_holder_refreshes_its_heartbeat(tmp_path: Path):
    path = tmp_path / "scene.lock"
    with exclusive_lock(path, heartbeat=0.05):
        then = time.time() - 1000
        os.utime(path, (then, then))
        time.sleep(0.3)
        assert time.time() - path.stat().st_mtime < 10


def test_release_never_removes_a_lock_another_process_took(tmp_path: Path):
    path = tmp_path / "scene.lock"
    with exclusive_lock(path):
        _fake_lock(path, "some-other-node", 7)  # as if ours had been broken and taken meanwhile
    assert json.loads(path.read_text())["host"] == "some-other-node"


RACE = (
    "import os, sys, time; sys.path.insert(0, '.')\n"
    "from pathlib import Path\n"
    "from schemas.locks import LockHeldError, exclusive_lock\n"
    "lock, marker = Path(sys.argv[1]), Path(sys.argv[2])\n"
    "got = 0\n"
    "for _ in range(60):\n"
    "    try:\n"
    "        with exclusive_lock(lock):\n"
    "            fd = os.open(marker, os.O_CREAT | os.O_EXCL)  # fails if another holder is inside\n"
    "            os.close(fd); time.sleep(0.002); os.unlink(marker); got += 1\n"
    "    except LockHeldError:\n"
    "        time.sleep(0.001)\n"
    "print(got)\n"
)


def test_processes_racing_for_one_lock_never_hold_it_together(tmp_path: Path):
    lock, marker = tmp_path / "scene.lock", tmp_path / "inside"
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", RACE, str(lock), str(marker)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=Path.cwd(),
        )
        for _ in range(4)
    ]
    results = [p.communicate(timeout=120) for p in procs]
    assert all(p.returncode == 0 for p in procs), [err for _, err in results]
    assert sum(int(out) for out, _ in results) > 0
    assert not lock.exists() and not marker.exists()


def test_store_scene_lock_names_the_holder_and_is_free_after_a_kill(tmp_path: Path):
    store = Store.create(tmp_path / "s.zarr")
    proc = _holder_process(store.root / ".locks" / "a.lock")
    try:
        held = pytest.raises(SceneLockedError, match=f"scene 'a' is being written .*pid {proc.pid}")
        with held, store.lock_scene("a"):
            pass
    finally:
        proc.kill()
        proc.wait()
    with store.lock_scene("a"):
        pass


MOUNTS = (
    "/dev/nvme0n1p1 / ext4 rw 0 0\n"
    "nas:/export/scans /mnt/nfs nfs4 rw,vers=4.2 0 0\n"
    "s3fs /mnt/bucket fuse.s3fs rw 0 0\n"
    "gcsfuse /mnt/my\\040bucket fuse.gcsfuse rw 0 0\n"
)


def test_the_mount_of_a_path_is_the_longest_matching_mount_point():
    assert mount_of(Path("/mnt/nfs/store.zarr"), MOUNTS) == ("/mnt/nfs", "nfs4")
    assert mount_of(Path("/mnt/nfsother/x"), MOUNTS) == ("/", "ext4")
    assert mount_of(Path("/mnt/my bucket/x"), MOUNTS) == ("/mnt/my bucket", "fuse.gcsfuse")


def test_object_storage_mounts_are_refused_and_posix_ones_accepted(tmp_path: Path, monkeypatch):
    assert file_system_problem(Path("/mnt/nfs/store.zarr"), MOUNTS) is None
    problem = file_system_problem(Path("/mnt/bucket/store.zarr"), MOUNTS)
    assert problem and "fuse.s3fs" in problem and "atomic rename" in problem
    monkeypatch.setattr(
        "liftgs.schemas.store_files.file_system_problem", lambda path: f"{path}: on fuse.s3fs"
    )
    with pytest.raises(StoreError, match=r"fuse\.s3fs"):
        Store.create(tmp_path / "s.zarr")
    assert not (tmp_path / "s.zarr").exists()  # refused before anything is written


def test_a_lock_released_while_another_looked_is_not_moved_aside(tmp_path: Path, monkeypatch):
    """The race the 4-process test hit on a loaded machine: B's create failed, the holder released, B
    found the file gone, C took the lock, B renamed C's live lock aside to check it, D took the free path,
    and B's put-back failed: C and D held it together. Now a lock found gone is never renamed: C keeps it."""
    from liftgs.schemas import locks

    path = tmp_path / "scene.lock"
    real_reason, real_link = locks.stale_reason, os.link
    seen = iter([locks.GONE])  # what B saw a moment ago; later looks are real

    def d_takes_the_gap(src, dst, *args, **kwargs):  # D creates the lock while B puts C's back
        if not Path(dst).exists():
            Path(dst).write_text('{"host": "d", "pid": 1, "start": "", "token": "d"}')
        return real_link(src, dst, *args, **kwargs)

    with exclusive_lock(path) as c_lease:  # C holds the lock B looks at
        monkeypatch.setattr(locks, "stale_reason", lambda p, s=None: next(seen, None) or real_reason(p, s))
        monkeypatch.setattr(locks.os, "link", d_takes_the_gap)
        assert locks._break_stale(path, 120.0)  # "create it again": that create then finds C's lock
        monkeypatch.undo()
        c_lease.check()  # C still holds it: its token is at the path
