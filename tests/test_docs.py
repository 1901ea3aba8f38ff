"""docs/DESIGN.md and the README's Layout are held to the tree: every repository path and every
`package.module.name` they name exists, and every package folder and module is named in them."""

from __future__ import annotations

import importlib
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("schemas", "labeler", "trainer", "inference", "evaluation", "viewer", "pipelines", "liftgs")
TOP = (*PACKAGES, "benchmarks", "scripts", "tests", "docs", ".ci")
DESIGN = ROOT / "docs" / "DESIGN.md"
README = ROOT / "README.md"


def backticked(text: str) -> list[str]:
    return re.findall(r"`([^`\n]+)`", text)


def readme_layout() -> str:
    """The README's Layout section (its prose and the folder block)."""
    text = README.read_text()
    return text[text.index("## Layout") : text.index("\n## ", text.index("## Layout") + 1)]


def expand_braces(token: str) -> list[str]:
    """`bench_{fuse,label}.py` -> bench_fuse.py, bench_label.py (one brace group)."""
    match = re.search(r"\{([^{}]+)\}", token)
    if not match:
        return [token]
    return [token[: match.start()] + part + token[match.end() :] for part in match.group(1).split(",")]


def repo_paths(text: str) -> set[str]:
    """Backticked repository paths: a first component that is a top-level folder of the repository."""
    paths = set()
    for token in backticked(text):
        token = token.rstrip(":,.")
        if " " in token or "*" in token or "<" in token or "/" not in token:
            continue
        token = token.removeprefix("liftgs/") if token.startswith("liftgs/") and token != "liftgs/" else token
        if token.split("/")[0] in TOP:
            paths.update(expand_braces(token))
    return paths


def dotted_names(text: str) -> set[str]:
    """Backticked `package.module[.attr...]` names of the project (with or without the liftgs. prefix)."""
    names = set()
    for token in backticked(text):
        token = re.sub(r"\(.*$", "", token).removeprefix("liftgs.")
        if re.fullmatch(r"[a-z_]\w*(\.[A-Za-z_]\w*)+", token) and token.split(".")[0] in PACKAGES:
            names.add(token)
    return names


def resolves(name: str) -> bool:
    """Whether liftgs.<name> is a module, or an attribute chain of the longest module prefix."""
    parts = name.split(".")
    for cut in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module("liftgs." + ".".join(parts[:cut]))
        except ModuleNotFoundError:
            continue
        for attr in parts[cut:]:
            if not hasattr(obj, attr):
                return False
            obj = getattr(obj, attr)
        return True
    return False


@pytest.mark.parametrize("doc", [DESIGN, README], ids=lambda p: p.name)
def test_every_repository_path_named_exists(doc: Path):
    text = doc.read_text() if doc == DESIGN else readme_layout()
    missing = sorted(p for p in repo_paths(text) if not (ROOT / p).exists())
    assert not missing, f"{doc.name} names paths that do not exist: {missing}"


@pytest.mark.parametrize("doc", [DESIGN, README], ids=lambda p: p.name)
def test_every_module_and_function_named_exists(doc: Path):
    missing = sorted(n for n in dotted_names(doc.read_text()) if not resolves(n))
    assert not missing, f"{doc.name} names modules / functions that do not exist: {missing}"


def package_rows() -> dict[str, str]:
    """DESIGN's package table: package folder -> the text of its row."""
    rows = {}
    for line in DESIGN.read_text().splitlines():
        match = re.match(r"\| `(\w+)/` \|(.*)", line)
        if match:
            rows[match.group(1)] = match.group(2)
    return rows


def layout_blocks() -> dict[str, str]:
    """The README layout block: top-level folder -> the text of its entry (continuation lines included)."""
    block = readme_layout().split("```")[1]
    entries: dict[str, str] = {}
    current = None
    for line in block.splitlines():
        match = re.match(r"(\w+)/\s+(.*)", line)
        if match:
            current = match.group(1)
            entries[current] = match.group(2)
        elif current:
            entries[current] += " " + line.strip()
    return entries


def named_files(entry: str) -> set[str]:
    """File and folder names an entry names: frame.py, configs/label.json, scans/."""
    folder = r"(?<![/\w.])[a-z_][\w+-]*/(?:[\w.-]+\.\w+)?"  # lower-case: not P/R/F1 or I/N; not ../x/
    return set(re.findall(folder + r"|\b[\w-]+\.(?:py|json|sh|md|png|jpg)\b", entry))


@pytest.mark.parametrize("where", ["design", "readme"])
def test_the_package_entries_name_what_exists(where: str):
    entries = package_rows() if where == "design" else layout_blocks()
    missing = []
    for package, entry in entries.items():
        folder = ROOT / package
        for name in named_files(entry):
            found = (folder / name).exists() or any(folder.rglob(name.rstrip("/")))
            if not found and not (ROOT / name).exists():
                missing.append(f"{package}/: {name}")
    assert not missing, f"{where} names files that are not there: {missing}"


def package_folders() -> list[str]:
    return sorted(
        str(p.parent.relative_to(ROOT))
        for top in PACKAGES
        for p in (ROOT / top).rglob("__init__.py")
        if "__pycache__" not in p.parts
    )


@pytest.mark.parametrize("where", ["design", "readme"])
def test_every_package_folder_and_module_is_named(where: str):
    """Every package folder is named in its package's entry (subfolders as `sub/`), and so is every module
    directly in a top-level package (README's layout) or the package itself (DESIGN's table)."""
    entries = package_rows() if where == "design" else layout_blocks()
    unnamed = []
    for folder in package_folders():
        top, *rest = folder.split("/")
        if top not in entries:
            unnamed.append(f"{top}/")
        elif rest and f"{rest[-1]}/" not in entries[top]:
            unnamed.append(f"{folder}/")
    if where == "readme":
        for top in PACKAGES:
            for module in sorted((ROOT / top).glob("*.py")):
                if module.name != "__init__.py" and module.name not in entries.get(top, ""):
                    unnamed.append(f"{top}/{module.name}")
    assert not unnamed, f"{where} does not name: {unnamed}"


def test_benchmark_results_live_in_one_indexed_folder():
    """Every kept result file is in benchmarks/results/, and its README.md is the index
    benchmarks/index_results.py writes (rerun it after adding a result)."""
    loose = sorted(p.name for p in (ROOT / "benchmarks").glob("*.json"))
    assert not loose, f"result files outside benchmarks/results/: {loose}"
    check = [sys.executable, str(ROOT / "benchmarks" / "index_results.py"), "--check"]
    assert subprocess.run(check, cwd=ROOT).returncode == 0, "run benchmarks/index_results.py"
