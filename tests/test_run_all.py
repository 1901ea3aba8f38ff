"""benchmarks/run_all.py (`make bench`): every script runs even after one fails, each one's time and
status in the closing summary, and the exit status says whether any failed."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import run_all  # noqa: E402


def test_a_failing_script_does_not_stop_the_others_and_the_summary_names_it(capsys):
    ran = run_all.run(
        [
            ("fails", [sys.executable, "-c", "raise SystemExit(3)"]),
            ("sleeps", [sys.executable, "-c", "import time; time.sleep(0.3)"]),
        ]
    )
    assert [(r.name, r.returncode) for r in ran] == [("fails", 3), ("sleeps", 0)]
    assert ran[1].seconds >= 0.3
    lines = run_all.summary(ran, budget_s=60)
    assert lines[2].startswith("| fails |") and lines[2].endswith("| exit 3 |")
    assert lines[3].endswith("| ok |")
    assert lines[-1].startswith("| total |") and "of the 1-minute budget" in lines[-1]


def test_make_bench_runs_every_benchmark_script():
    """Every benchmarks/bench_*.py but the GPU one and the learning benchmark (their own targets) is in
    the list, and each listed script exists."""
    scripts = {p.stem for p in (ROOT / "benchmarks").glob("bench_*.py")} - {"bench_gpu", "bench_learning"}
    assert {name for name, _ in run_all.BENCHMARKS} == scripts
    out = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "run_all.py"), "--help"], capture_output=True, text=True
    )
    assert out.returncode == 0 and "--only" in out.stdout
