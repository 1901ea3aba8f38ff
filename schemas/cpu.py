"""The process's share of the CPU, for every stage's thread pools (torch, onnxruntime): how many cores it
may run on (its affinity, capped by a cgroup CPU quota), how many of them other processes are using right
now, and the allocator setting that keeps freed tensor memory for reuse. Standard library only; nothing
runs at import.

Overrides: LIFTGS_THREADS=N fixes the thread count (no following the load: a CPU run then repeats bit
for bit whatever the machine's load, as the last digits of reductions depend on the thread count);
LIFTGS_MALLOC=system leaves glibc's malloc settings alone.
"""

from __future__ import annotations

import ctypes
import math
import os
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

THREADS_ENV = "LIFTGS_THREADS"
MALLOC_ENV = "LIFTGS_MALLOC"
# glibc mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_KEEP_BYTES = 2**31 - 1  # the largest value mallopt takes (an int)


def cgroup_quota(root: Path = Path("/sys/fs/cgroup")) -> float | None:
    """CPUs the process's cgroup may use (quota / period), None without a quota. cgroup v2's cpu.max
    ("max 100000" or "200000 100000") or v1's cpu.cfs_quota_us / cpu.cfs_period_us (-1: none)."""
    try:
        quota, period = (root / "cpu.max").read_text().split()[:2]
        return None if quota == "max" else int(quota) / int(period)
    except (OSError, ValueError):
        pass
    try:
        quota = int((root / "cpu" / "cpu.cfs_quota_us").read_text())
        period = int((root / "cpu" / "cpu.cfs_period_us").read_text())
        return None if quota <= 0 or period <= 0 else quota / period
    except (OSError, ValueError):
        return None


def available_cores() -> int:
    """Cores this process may run on: its CPU affinity, capped by its cgroup's quota (rounded up), >= 1."""
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        cores = os.cpu_count() or 1
    quota = cgroup_quota()
    if quota is not None:
        cores = min(cores, math.ceil(quota))
    return max(1, cores)


def thread_limit() -> int:
    """Threads a pool of this process should have at most: LIFTGS_THREADS when set, else available_cores().
    A LIFTGS_THREADS that is not a whole number >= 1 is a ValueError naming it."""
    value = os.environ.get(THREADS_ENV, "").strip()
    if not value:
        return available_cores()
    if not value.isdigit() or int(value) < 1:
        raise ValueError(f"{THREADS_ENV}={value!r}: expected a whole number of threads >= 1")
    return int(value)


def _runnable_tasks() -> int:
    """Runnable threads on the whole machine now (/proc/stat procs_running), 0 where unknown."""
    try:
        for line in Path("/proc/stat").read_text().splitlines():
            if line.startswith("procs_running"):
                return int(line.split()[1])
    except (OSError, ValueError):
        pass
    return 0


def _own_runnable() -> int:
    """This process's threads that are running or runnable now (state R in /proc/self/task/*/stat)."""
    count = 0
    try:
        tasks = os.listdir("/proc/self/task")
    except OSError:
        return 1
    for task in tasks:
        try:
            stat = Path(f"/proc/self/task/{task}/stat").read_text()
        except OSError:
            continue
        count += stat[stat.rindex(")") + 2] == "R"
    return count


def others_running(cores: int) -> int:
    """Other processes' runnable threads on the `cores` cores this process may use: the machine's count
    minus this process's own, scaled by cores / the machine's cores where the process has fewer."""
    others = max(0, _runnable_tasks() - _own_runnable())
    machine = os.cpu_count() or cores
    return others if machine <= cores else round(others * cores / machine)


class FairShare:
    """Threads for a compute pool that leave other processes' running threads their cores: the limit
    minus the other threads seen in each of the last `window` samples (a sustained load, not a passing
    process), at least 1. With a fixed LIFTGS_THREADS it always answers that.

    Why: an OpenMP pool with as many spinning threads as cores, beside two busy processes on 2 cores,
    ran a training step 19.5x slower than alone; one thread per free core keeps about the fair 2x
    (benchmarks/bench_train.py's loaded row)."""

    def __init__(self, window: int = 3, share_of: int = 1):
        """share_of: processes splitting this machine's cores evenly (ranks of one CPU job)."""
        self.limit = max(1, thread_limit() // share_of)
        self.fixed = bool(os.environ.get(THREADS_ENV, "").strip())
        self.seen: deque[int] = deque(maxlen=window)

    def threads(self) -> int:
        if self.fixed:
            return self.limit
        self.seen.append(others_running(self.limit))
        busy = min(self.seen) if len(self.seen) == self.seen.maxlen else 0
        return max(1, self.limit - busy)

    def follow_torch(self) -> None:
        """torch's intra-op CPU threads := threads() (no call when unchanged); once per step of a loop."""
        import torch  # here, not at import: the floor every package imports loads no torch

        if (threads := self.threads()) != torch.get_num_threads():
            torch.set_num_threads(threads)


@contextmanager
def torch_fair_share(share_of: int = 1) -> Iterator[FairShare]:
    """A FairShare for a torch CPU loop (call follow_torch() each step); torch's thread count is put
    back on exit."""
    import torch

    before = torch.get_num_threads()
    try:
        yield FairShare(share_of=share_of)
    finally:
        torch.set_num_threads(before)


def keep_freed_memory() -> bool:
    """glibc only: serve every allocation from the heap and never hand freed memory back to the kernel
    (mallopt's mmap and trim thresholds at their maximum). By default glibc maps each allocation over
    32 MiB afresh and unmaps it when freed, so every large tensor of every step page-faults its memory in
    again: on the CPU trainer that was about a third of a step. The cost: the process keeps its peak
    memory until it exits. Skipped (False) with LIFTGS_MALLOC=system, where the user set glibc's own
    MALLOC_MMAP_THRESHOLD_ / MALLOC_TRIM_THRESHOLD_, or without glibc."""
    if os.environ.get(MALLOC_ENV, "").strip() == "system":
        return False
    if any(name in os.environ for name in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, _KEEP_BYTES)) and bool(mallopt(_M_TRIM_THRESHOLD, _KEEP_BYTES))
