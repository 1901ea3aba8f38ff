"""`make bench`: every throughput benchmark, one after another, each one's wall time, and a summary at the
end (each script's time and exit status, the total against the 20-minute budget). A script that fails
does not stop the others; the run exits 1 when any failed.

    .venv/bin/python benchmarks/run_all.py [--only bench_fuse bench_api]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

HERE = Path(__file__).resolve().parent
BUDGET_S = 20 * 60  # issue #43: make bench stays under 20 minutes
# (script, arguments): the README's rows of each (bench_ray: the real-signature rows only)
BENCHMARKS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("bench_fuse", ()),
    ("bench_label", ()),
    ("bench_captioner", ()),
    ("bench_ray", ("--skip-stubs",)),
    ("bench_store", ()),
    ("bench_render", ()),
    ("bench_sparse", ()),
    ("bench_train", ()),
    ("bench_api", ()),
)


@dataclass(frozen=True)
class Ran:
    name: str
    seconds: float
    returncode: int


def run(commands: list[tuple[str, list[str]]]) -> list[Ran]:
    """Each (name, argv) in turn, its output streamed through; its wall time and exit status."""
    ran = []
    for name, argv in commands:
        print(f"\n=== {name}: {' '.join(argv[1:])}", flush=True)
        start = time.perf_counter()
        code = subprocess.run(argv, check=False).returncode
        ran.append(Ran(name, time.perf_counter() - start, code))
        print(f"=== {name}: {ran[-1].seconds:.0f} s" + ("" if code == 0 else f", exit {code}"), flush=True)
    return ran


def summary(ran: list[Ran], budget_s: float = BUDGET_S) -> list[str]:
    """The end-of-run table: one row per script, then the total and its share of the budget."""
    total = sum(r.seconds for r in ran)
    lines = ["| benchmark | seconds | status |", "|---|---|---|"]
    for r in ran:
        status = "ok" if r.returncode == 0 else f"exit {r.returncode}"
        lines.append(f"| {r.name} | {r.seconds:.0f} | {status} |")
    lines.append(f"| total | {total:.0f} | {total / budget_s:.0%} of the {budget_s / 60:.0f}-minute budget |")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    names = [name for name, _ in BENCHMARKS]
    parser.add_argument("--only", nargs="+", choices=names, help="Run these benchmarks alone.")
    args = parser.parse_args()
    chosen = [(n, a) for n, a in BENCHMARKS if not args.only or n in args.only]
    ran = run([(n, [sys.executable, str(HERE / f"{n}.py"), *a]) for n, a in chosen])
    print("\n" + "\n".join(summary(ran)))
    sys.exit(1 if any(r.returncode for r in ran) else 0)


if __name__ == "__main__":
    main()
