"""The index of benchmarks/results/ (its README.md): one row per result file, with the settings it was
made with (read from the file's own `args`) and the benchmarks/RESULTS.md entries that report it.

    .venv/bin/python benchmarks/index_results.py          # rewrite benchmarks/results/README.md
    .venv/bin/python benchmarks/index_results.py --check  # exit 1 when the index is not up to date

Run it after adding a result; tests/test_docs.py checks the committed index is what this writes."""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
INDEX = RESULTS / "README.md"
LOG = ROOT / "benchmarks" / "RESULTS.md"
HISTORY = "the README's learning-benchmark history, moved here"  # an entry that only re-lists old tables

HEADER = """# Benchmark results

Every result file a benchmark wrote that the project keeps, one row each: the settings it was run with
(from the file's `args`) and the dated entries of `benchmarks/RESULTS.md` that report and discuss it
(the command that made it is given there). Written by `benchmarks/index_results.py`; do not edit by hand.
`benchmarks/combine_learning.py` folds several learning results into one table.

| file | style | seeds (first) | train / held-out rooms | step cap | fine-tuning | seconds | in RESULTS.md |
|---|---|---|---|---|---|---|---|
"""


def entries(log: str) -> list[tuple[str, str]]:
    """RESULTS.md -> (heading, body) per dated entry."""
    return [(s.splitlines()[0][3:].strip(), s) for s in re.split(r"\n(?=## )", log) if s.startswith("## ")]


def reported_in(name: str, sections: list[tuple[str, str]]) -> list[str]:
    """The dates of the entries naming the file: in full, in a brace family (`a-{x,y}.json`), or by the
    `-suffix.json` the learning entries shorten a name to after giving it once; the entry re-listing the
    README's history only when no other names it."""
    dates, history = [], []
    for heading, body in sections:
        named = {n for token in re.findall(r"`([^`]+)`", body) for n in expand_braces(token.split("/")[-1])}
        if name in body or name in named or any(t.startswith("-") and name.endswith(t) for t in named):
            (history if HISTORY in heading else dates).append(heading.split(" — ")[0])
    return dates or [f"{d} (the README's history)" for d in history]


def expand_braces(token: str) -> list[str]:
    """`a-{x,y}.json` -> a-x.json, a-y.json (one brace group, as the entries write file families)."""
    match = re.search(r"\{([^{}]+)\}", token)
    if not match:
        return [token]
    return [token[: match.start()] + part + token[match.end() :] for part in match.group(1).split(",")]


def row(path: Path, sections: list[tuple[str, str]]) -> str:
    data = json.loads(path.read_text())
    args = data.get("args", {})
    seeds = f"{args.get('seeds', '-')} ({args.get('first_seed') or 0})"
    rooms = f"{args.get('train_rooms', '-')} / {args.get('heldout_rooms', '-')}"
    ratios = args.get("ratios") or "none"
    dates = "; ".join(reported_in(path.name, sections)) or "not named there"
    style, cap, seconds = args.get("style") or "basic", args.get("max_steps", "-"), data.get("seconds", "-")
    return f"| `{path.name}` | {style} | {seeds} | {rooms} | {cap} | {ratios} | {seconds} | {dates} |"


def index_text() -> str:
    sections = entries(LOG.read_text())
    return HEADER + "\n".join(row(p, sections) for p in sorted(RESULTS.glob("*.json"))) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--check", action="store_true", help="Exit 1 if the index is out of date.")
    args = parser.parse_args()
    text = index_text()
    if args.check:
        sys.exit(0 if INDEX.is_file() and INDEX.read_text() == text else 1)
    INDEX.write_text(text)
    print(f"wrote {INDEX} ({text.count('| `')} results)")


if __name__ == "__main__":
    main()
