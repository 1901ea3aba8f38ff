"""Exclusive lock files that work on local disks and on shared file systems (NFS, Lustre, GPFS, CephFS).

`flock` is not used: on NFS it is emulated with byte-range locks or not at all depending on the client's
mount options and the server, and on several FUSE file systems it is silently local to one host. What every
POSIX file system that can hold a store gives, NFSv3+ included, is an atomic exclusive create
(`open(O_CREAT | O_EXCL)`) and an atomic rename, so a lock is a file created with O_EXCL that names its
holder (host, pid, the process's start time) and whose mtime the holder refreshes every few seconds (a
heartbeat thread). A lock file is stale, and is broken by the next process that wants it, when

- its holder ran on this host and that process (pid *and* start time, so a reused pid does not count) is
  gone: a killed writer's lock is free at once; or
- its heartbeat is older than `stale_after` seconds, measured against the file system's own clock (the
  mtime of a file touched just now), so clocks of different hosts never meet: a lock of a dead host is free
  after `stale_after`.

Breaking renames the stale file to a unique name first (of two breakers, one rename wins) and re-checks
that what it moved is still stale, so a lock taken in between is put back rather than lost. (Should a
fourth process take the lock in the instant before the put-back, two holders would write the scene; each
still commits a complete part by one rename, so the store stays valid. One driver handing out scenes
never makes four processes race for one scene.)
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import threading
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

STALE_AFTER_S = 120.0  # a lock whose heartbeat is older than this (holder on another host) is stale
HEARTBEAT_S = 10.0  # how often a holder refreshes its lock file's mtime


class LockHeldError(Exception):
    """Another live process holds the lock; the message names it."""


@dataclass(frozen=True)
class Holder:
    """Who holds a lock file: host name, pid, the process's start time (Linux clock ticks since boot, ""
    where /proc is missing) and a token unique to this acquisition."""

    host: str
    pid: int
    start: str
    token: str

    def text(self) -> str:
        return f"pid {self.pid} on {self.host}"


def _process_start(pid: int) -> str:
    """Field 22 of /proc/<pid>/stat (start time in clock ticks since boot), "" when unknown."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return ""
    return stat.rsplit(")", 1)[1].split()[19]


def _this_process(token: str) -> Holder:
    pid = os.getpid()
    return Holder(socket.gethostname(), pid, _process_start(pid), token)


def _alive_here(holder: Holder) -> bool:
    """Whether a holder on this host still runs (False for a holder on another host: not decidable)."""
    try:
        os.kill(holder.pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # runs, as another user
    return not holder.start or _process_start(holder.pid) in ("", holder.start)


def _read_holder(path: Path) -> Holder | None:
    """The holder a lock file names; None for a file being written (empty) or not a liftgs lock."""
    try:
        info = json.loads(path.read_text())
        return Holder(str(info["host"]), int(info["pid"]), str(info["start"]), str(info["token"]))
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _file_system_now(folder: Path) -> float:
    """The file system's clock: the mtime of a file touched now in `folder` (on NFS the server's time)."""
    probe = folder / f".clock~{socket.gethostname()}~{os.getpid()}"
    with open(probe, "a"):
        os.utime(probe)
    try:
        return probe.stat().st_mtime
    finally:
        probe.unlink(missing_ok=True)


def stale_reason(path: Path, stale_after: float = STALE_AFTER_S) -> str | None:
    """Why the lock file at `path` may be broken, or None while its holder may still be alive."""
    try:
        mtime = path.stat().st_mtime
    except FileNotFoundError:
        return "gone"
    holder = _read_holder(path)
    if holder is not None and holder.host == socket.gethostname() and not _alive_here(holder):
        return f"its holder, {holder.text()}, is no longer running"
    age = _file_system_now(path.parent) - mtime
    if age > stale_after:
        who = holder.text() if holder else "an unfinished lock file"
        return f"its holder ({who}) has not refreshed it for {age:.0f} s (limit {stale_after:.0f} s)"
    return None


def _break_stale(path: Path, stale_after: float) -> bool:
    """Remove a stale lock file; False when it is not stale (or another process broke it first)."""
    if stale_reason(path, stale_after) is None:
        return False
    aside = path.with_name(f".{path.name}.broken.{uuid.uuid4().hex}")
    try:
        os.rename(path, aside)
    except FileNotFoundError:
        return True  # another process broke it first: try to take it
    if stale_reason(aside, stale_after) is None:  # a live lock was taken between the check and the rename
        with contextlib.suppress(OSError):
            os.link(aside, path)  # put it back (link never replaces a lock taken meanwhile)
        aside.unlink(missing_ok=True)
        return False
    aside.unlink(missing_ok=True)
    return True


class _Heartbeat(threading.Thread):
    def __init__(self, path: Path, period: float):
        super().__init__(daemon=True, name=f"liftgs-lock-heartbeat {path.name}")
        self.path, self.period = path, period
        self.stopped = threading.Event()

    def run(self) -> None:
        while not self.stopped.wait(self.period):
            with contextlib.suppress(OSError):
                os.utime(self.path)


@contextlib.contextmanager
def exclusive_lock(
    path: Path, *, stale_after: float = STALE_AFTER_S, heartbeat: float = HEARTBEAT_S
) -> Iterator[Holder]:
    """Hold the lock file `path` (non-blocking): raises LockHeldError naming the live holder. A stale lock
    (see the module docstring) is broken and taken. Released, and its file removed, on exit."""
    me = _this_process(uuid.uuid4().hex)
    data = json.dumps({"host": me.host, "pid": me.pid, "start": me.start, "token": me.token}).encode()
    for _attempt in range(3):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            if _break_stale(path, stale_after):
                continue
            holder = _read_holder(path)
            who = holder.text() if holder else "a process starting to write it"
            raise LockHeldError(f"held by {who}") from None
        try:
            os.write(fd, data)
            os.fsync(fd)
        finally:
            os.close(fd)
        break
    else:
        raise LockHeldError("contended: broken and retaken by other processes three times")
    beat = _Heartbeat(path, heartbeat)
    beat.start()
    try:
        yield me
    finally:
        beat.stopped.set()
        beat.join()
        holder = _read_holder(path)
        if holder is not None and holder.token == me.token:  # never remove a lock another process took
            path.unlink(missing_ok=True)


# Object-storage mounts: no atomic rename, no O_EXCL, no hard links (their FUSE drivers emulate rename by
# copy-and-delete), so neither the lock files nor the one-rename commits hold there.
OBJECT_STORE_FILE_SYSTEMS = frozenset(
    {
        "fuse.s3fs",
        "fuse.goofys",
        "fuse.gcsfuse",
        "fuse.rclone",
        "fuse.mountpoint-s3",
        "fuse.blobfuse2",
        "fuse.blobfuse",
        "fuse.juicefs-s3",
    }
)


def mount_of(path: Path, mounts: str | None = None) -> tuple[str, str]:
    """(mount point, file-system type) of the mount holding `path`, from /proc/mounts (or `mounts`, its
    text); ("", "") when unknown."""
    if mounts is None:
        try:
            mounts = Path("/proc/mounts").read_text()
        except OSError:
            return "", ""
    target = os.path.realpath(path)
    best = ("", "")
    for line in mounts.splitlines():
        fields = line.split()
        if len(fields) < 3:
            continue
        point = fields[1].replace("\\040", " ")
        inside = target == point or target.startswith(point.rstrip("/") + "/")
        if inside and len(point) >= len(best[0]):
            best = (point, fields[2])
    return best


def file_system_problem(path: Path, mounts: str | None = None) -> str | None:
    """Why a store at `path` cannot be written on its file system, or None. The store needs atomic
    `rename`, exclusive create (`O_EXCL`) and hard links: local disks, NFSv3+, Lustre, GPFS, CephFS and
    BeeGFS have them; object-storage mounts (s3fs, gcsfuse, mountpoint-s3, ...) do not."""
    point, kind = mount_of(path, mounts)
    if kind in OBJECT_STORE_FILE_SYSTEMS:
        return (
            f"{path} is on {point} ({kind}), an object-storage mount without atomic rename or exclusive "
            "create, so commits and locks would not be atomic there; write the store on a local disk or a "
            "shared POSIX file system (NFS, Lustre, GPFS, CephFS) and copy it to object storage when done"
        )
    return None
