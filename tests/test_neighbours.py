"""benchmarks/neighbours.py, the busy processes of the loaded rows (bench_train, bench_fuse, bench_label):
they spin while the block runs and are gone after it, also when the block fails."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import neighbours  # noqa: E402


def test_neighbours_spin_during_the_block_and_are_killed_after_it_even_on_error():
    with pytest.raises(RuntimeError), neighbours.busy_neighbours(2) as procs:
        time.sleep(0.2)
        assert all(p.poll() is None for p in procs)  # still running
        raise RuntimeError("the benchmark failed")
    assert all(p.poll() is not None for p in procs)


def test_alone_and_loaded_runs_the_work_once_each_way():
    calls = []
    alone, loaded, count = neighbours.alone_and_loaded(lambda: calls.append(time.perf_counter()))
    assert len(calls) == 2 and count == neighbours.available_cores() and alone >= 0 and loaded >= 0
    assert f"beside {count} busy processes" in neighbours.loaded_line("work", alone, loaded, count)
