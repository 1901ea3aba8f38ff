"""Exclusive lock files that work on local disks and on shared file systems (NFS, Lustre, GPFS, CephFS).

`flock` is not used: on NFS it is emulated with byte-range locks or not at all depending on the client's
mount options and the server, and on several FUSE file systems it is silently local to one host. What every
POSIX file system that can hold a store gives, NFSv3+ included, is an atomic exclusive create
(`open(O_CREAT | O_EXCL)`) and an atomic rename, so a lock is a file created with O_EXCL that names its
holder and whose mtime the holder refreshes every few seconds (a heartbeat thread). The holder is named by
host name, pid, the process's start time, the kernel's boot id and the holder's PID namespace, plus a token
unique to the acquisition. A lock file is stale, and is broken by the next process that wants it, when

- its holder is provably a process this process can see (same host name, same boot id, same PID
  namespace: a container that shares the host name but not the PID namespace cannot see the holder's pid,
  so it never judges by it) and that process (pid *and* start time, so a reused pid does not count) is
  gone: a killed writer's lock is free at once; or
- its heartbeat is older than the stale limit (`stale_after_s()`: `LIFTGS_LOCK_STALE_S`, default
  `STALE_AFTER_S`; every writer of a store must use the same limit), measured against the file system's own
  clock (the mtime of a file touched just now), so clocks of different hosts never meet.

Breaking renames the stale file to a unique name first (of two breakers, one rename wins) and re-checks
that what it moved is still stale, so a lock taken in between is put back rather than lost.

A holder can lose its lock without knowing it: paused longer than the stale limit (SIGSTOP, a suspended
VM, an NFS hard-mount stall, a swap storm), its lock is broken and taken. The holder's `Lease` finds out:
its heartbeat re-reads the lock file before every refresh and flags the loss when the file is gone or
carries another token, and `Lease.check()` re-reads it on demand. A flag is not a fence (the holder may
be paused between its check and its next write); the store's commits are fenced on their own (schemas.store).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import socket
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path

STALE_AFTER_S = 120.0  # default stale limit: a lock whose heartbeat is older than this is stale
HEARTBEAT_S = 10.0  # how often a holder refreshes its lock file's mtime (at most a quarter of the limit)
STALE_ENV = "LIFTGS_LOCK_STALE_S"


class LockHeldError(Exception):
    """Another live process holds the lock; the message names it."""


class LockLostError(Exception):
    """This process's lock was broken and taken by another process (or its file vanished); the message says
    who holds it now and how long ours went unrefreshed."""


def stale_after_s() -> float:
    """The stale limit in seconds: $LIFTGS_LOCK_STALE_S when set (a positive number), else STALE_AFTER_S.
    Tests shorten it; a cluster whose pauses can be long (suspended VMs, NFS stalls) may lengthen it."""
    text = os.environ.get(STALE_ENV, "").strip()
    if not text:
        return STALE_AFTER_S
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not value > 0:
        raise ValueError(f"${STALE_ENV}={text!r}: expected a positive number of seconds")
    return value


@cache
def _boot_id() -> str:
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return ""


def _pid_namespace() -> str:
    """This process's PID namespace ("pid:[4026531836]"), "" where /proc does not tell."""
    try:
        return os.readlink("/proc/self/ns/pid")
    except OSError:
        return ""


def namespace_id() -> str:
    """12 hex digits naming (boot, PID namespace): two processes with the same host name and namespace_id
    see each other's pids. "" when either is unknown (then no pid can be judged from outside)."""
    boot, pidns = _boot_id(), _pid_namespace()
    if not boot or not pidns:
        return ""
    return hashlib.sha1(f"{boot}/{pidns}".encode()).hexdigest()[:12]


@dataclass(frozen=True)
class Holder:
    """Who holds a lock file: host name, pid, the process's start time (Linux clock ticks since boot, ""
    where /proc is missing), a token unique to this acquisition, the boot id and the PID namespace ("" when
    unknown, or in a lock file of an older liftgs)."""

    host: str
    pid: int
    start: str
    token: str
    boot: str = ""
    pidns: str = ""

    def text(self) -> str:
        return f"pid {self.pid} on {self.host}"

    def visible_here(self) -> bool:
        """Whether this process can judge the holder by its pid: same host, boot and PID namespace."""
        return (
            self.host == socket.gethostname()
            and bool(self.boot and self.pidns)
            and (self.boot, self.pidns) == (_boot_id(), _pid_namespace())
        )


def _process_start(pid: int) -> str:
    """Field 22 of /proc/<pid>/stat (start time in clock ticks since boot), "" when unknown."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return ""
    return stat.rsplit(")", 1)[1].split()[19]


def _this_process(token: str) -> Holder:
    pid = os.getpid()
    return Holder(socket.gethostname(), pid, _process_start(pid), token, _boot_id(), _pid_namespace())


def pid_alive(pid: int, start: str = "") -> bool:
    """Whether process `pid` of this PID namespace runs (and, given `start`, is the one that started then)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # runs, as another user
    return not start or _process_start(pid) in ("", start)


def _read_holder(path: Path) -> Holder | None:
    """The holder a lock file names; None for a file being written (empty) or not a liftgs lock."""
    try:
        return _holder_from_text(path.read_text())
    except OSError:
        return None


def _file_system_now(folder: Path) -> float:
    """The file system's clock: the mtime of a file touched now in `folder` (on NFS the server's time)."""
    probe = folder / f".clock~{socket.gethostname()}~{os.getpid()}~{uuid.uuid4().hex[:8]}"
    with open(probe, "a"):
        os.utime(probe)
    try:
        return probe.stat().st_mtime
    finally:
        probe.unlink(missing_ok=True)


GONE = "gone"  # stale_reason of a lock file that is not there (released meanwhile): nothing to break


def stale_reason(path: Path, stale_after: float | None = None) -> str | None:
    """Why the lock file at `path` may be broken, or None while its holder may still be alive; GONE when
    there is no file."""
    limit = stale_after_s() if stale_after is None else stale_after
    try:
        mtime = path.stat().st_mtime
    except FileNotFoundError:
        return GONE
    holder = _read_holder(path)
    if holder is not None and holder.visible_here() and not pid_alive(holder.pid, holder.start):
        return f"its holder, {holder.text()}, is no longer running"
    age = _file_system_now(path.parent) - mtime
    if age > limit:
        who = holder.text() if holder else "an unfinished lock file"
        return f"its holder ({who}) has not refreshed it for {age:.0f} s (limit {limit:.0f} s)"
    return None


def _break_stale(path: Path, stale_after: float) -> bool:
    """Remove a stale lock file; True when the caller should try to create the lock again (broken, or
    released meanwhile), False when it is held. A lock released since the caller's create failed is not
    renamed aside: the rename could move a lock a third process has just taken, and while it was being put
    back a fourth could take the free path, two holders at once (seen with 4 processes on a loaded
    machine). The same gap remains when two processes break one truly stale lock at once and one of them
    re-takes it in between (rare); the loser's Lease finds the loss, and the store's commit fence
    refuses its commit."""
    reason = stale_reason(path, stale_after)
    if reason is None:
        return False
    if reason == GONE:
        return True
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


@dataclass
class Lease:
    """This process's hold on a lock file (what `exclusive_lock` yields). `lost()` is what the heartbeat
    found (no I/O); `check()` re-reads the lock file and raises LockLostError once another process
    holds it."""

    path: Path
    holder: Holder
    stale_after: float
    last_refresh: float = field(default_factory=time.time)  # wall clock of the last refresh of our mtime
    _lost: str | None = None

    @property
    def token(self) -> str:
        return self.holder.token

    def lost(self) -> str | None:
        """Why the lease is lost, as the heartbeat found; None while it holds as far as it knows."""
        return self._lost

    def check(self) -> None:
        """Raise LockLostError unless the lock file still carries this lease's token (read now)."""
        reason = self._lost or self._probe()
        if reason:
            self._lost = reason
            raise LockLostError(reason)

    def _probe(self) -> str | None:
        """Why the lock file shows the lease lost (read now); None while it carries our token or cannot be
        read for another reason (an I/O error is not proof of loss)."""
        try:
            text = self.path.read_text()
        except FileNotFoundError:
            now = None
        except OSError:
            return None
        else:
            now = _holder_from_text(text)
            if now is not None and now.token == self.token:
                return None
        gap = time.time() - self.last_refresh
        who = f"{now.text()} holds it now" if now else "its file is gone or being rewritten"
        return (
            f"the lock {self.path} was broken and taken over ({who}); this process had not refreshed it "
            f"for {gap:.0f} s (stale limit {self.stale_after:.0f} s): it was paused, suspended or stalled "
            "longer than the limit"
        )

    def refresh(self) -> bool:
        """One heartbeat: re-read the lock file, flag a loss, else touch its mtime. False once lost."""
        if self._lost:
            return False
        reason = self._probe()
        if reason:
            self._lost = reason
            return False
        with contextlib.suppress(OSError):
            os.utime(self.path)
            self.last_refresh = time.time()
        return True


def _holder_from_text(text: str) -> Holder | None:
    try:
        info = json.loads(text)
        return Holder(
            str(info["host"]),
            int(info["pid"]),
            str(info["start"]),
            str(info["token"]),
            str(info.get("boot", "")),
            str(info.get("pidns", "")),
        )
    except (ValueError, KeyError, TypeError, AttributeError):
        return None


class _Heartbeat(threading.Thread):
    def __init__(self, lease: Lease, period: float):
        super().__init__(daemon=True, name=f"liftgs-lock-heartbeat {lease.path.name}")
        self.lease, self.period = lease, period
        self.stopped = threading.Event()

    def run(self) -> None:
        while not self.stopped.wait(self.period) and self.lease.refresh():
            pass


@contextlib.contextmanager
def exclusive_lock(
    path: Path, *, stale_after: float | None = None, heartbeat: float | None = None
) -> Iterator[Lease]:
    """Hold the lock file `path` (non-blocking): raises LockHeldError naming the live holder. A stale lock
    (see the module docstring; `stale_after` defaults to `stale_after_s()`) is broken and taken. The
    heartbeat refreshes it every `heartbeat` seconds (default: HEARTBEAT_S, at most a quarter of the
    limit). Released, and its file removed if it still carries this acquisition's token, on exit."""
    limit = stale_after_s() if stale_after is None else stale_after
    period = min(HEARTBEAT_S, limit / 4) if heartbeat is None else heartbeat
    me = _this_process(uuid.uuid4().hex)
    info = {"host": me.host, "pid": me.pid, "start": me.start, "token": me.token}
    data = json.dumps({**info, "boot": me.boot, "pidns": me.pidns}).encode()
    for _attempt in range(3):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            if _break_stale(path, limit):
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
    lease = Lease(path, me, limit)
    beat = _Heartbeat(lease, period)
    beat.start()
    try:
        yield lease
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
