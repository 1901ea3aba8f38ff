"""benchmarks/bench_api.py runs (a small cloud, one repeat): the benchmark builds the API's Model the way
liftgs.load does, so a change of that seam breaks here rather than in `make bench`."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_bench_api_runs_on_a_small_cloud():
    out = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "bench_api.py"), "--points", "3000", "--repeats", "1"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    rows = [
        line for line in out.stdout.splitlines() if line.startswith("| small") or line.startswith("| paper")
    ]
    assert len(rows) == 2 and all(row.count("|") == 7 for row in rows)
