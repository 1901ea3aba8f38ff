"""Busy neighbours for the benchmarks' loaded rows: pure-Python processes that spin a core each, started
and stopped by the benchmark itself, and the time of a piece of work alone against its time beside them.

A fair share of 2 cores beside two such processes is about 2x the time alone (#43: <= 2.5x)."""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from liftgs.schemas.cpu import available_cores


@contextmanager
def busy_neighbours(count: int) -> Iterator[list[subprocess.Popen]]:
    """`count` processes that spin a core each (pure Python) while the block runs; killed after it."""
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(count)]
    try:
        yield procs
    finally:
        for proc in procs:
            proc.kill()
            proc.wait()


def alone_and_loaded(work: Callable[[], object]) -> tuple[float, float, int]:
    """(seconds of `work` alone, seconds beside one busy process per available core, that count),
    measured one after the other."""
    t0 = time.perf_counter()
    work()
    alone = time.perf_counter() - t0
    count = available_cores()
    with busy_neighbours(count):
        t0 = time.perf_counter()
        work()
        loaded = time.perf_counter() - t0
    return alone, loaded, count


def loaded_line(what: str, alone: float, loaded: float, count: int) -> str:
    return (
        f"  {what} beside {count} busy processes (one per core): {loaded:.2f} s vs {alone:.2f} s alone -> "
        f"{loaded / alone:.2f}x the time (fair share about 2x, target <= 2.5x)"
    )
