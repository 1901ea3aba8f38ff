"""The house rules of docs/DESIGN.md ("Packages and import rules"), checked over the source tree with an
AST walk: every import, at module level or inside a function, counts. And every pointer into
docs/DESIGN.md names a section it has."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# the repository's folders; installed, each is a subpackage of the one `liftgs` namespace (pyproject.toml)
PACKAGES = ("schemas", "labeler", "trainer", "inference", "evaluation", "viewer", "pipelines")
# package -> the project packages it may import (besides itself); "liftgs" is the namespace's own API
ALLOWED = {
    "liftgs": {"inference"},
    "schemas": set(),
    "labeler": {"schemas"},
    "trainer": {"schemas"},
    "inference": {"schemas", "trainer"},
    "evaluation": {"schemas", "trainer", "inference"},
    "viewer": {"schemas", "trainer", "inference"},
    "pipelines": {"schemas", "labeler", "trainer", "inference", "evaluation"},
    "benchmarks": {"schemas", "labeler", "trainer", "inference", "evaluation"},
    "scripts": {"schemas", "labeler", "trainer", "inference", "evaluation"},
}
ONNXRUNTIME_OUTSIDE_LABELER = {"liftgs.schemas.onnx_runtime"}  # the session helper both towers share


def module_name(path: Path) -> str:
    """The importable name: `liftgs.<folder>...` for the packages, the plain path for benchmarks/tests."""
    parts = path.relative_to(ROOT).with_suffix("").parts
    parts = parts[:-1] if parts[-1] == "__init__" else parts
    return ".".join(("liftgs", *parts) if parts[0] in PACKAGES else parts)


def package_of(name: str) -> str:
    """`liftgs.trainer.train` -> `trainer`; `liftgs` -> `liftgs`; `bench_train` -> `bench_train`."""
    parts = name.split(".")
    return parts[1] if parts[0] == "liftgs" and len(parts) > 1 else parts[0]


def source_files(folders: tuple[str, ...] = (*PACKAGES, "liftgs")) -> dict[str, Path]:
    return {module_name(p): p for folder in folders for p in sorted((ROOT / folder).rglob("*.py"))}


def imports_of(path: Path, modules: set[str]) -> set[str]:
    return imports_in(path.read_text(), module_name(path), path.name == "__init__.py", modules)


def imports_in(source: str, name: str, is_package: bool, modules: set[str]) -> set[str]:
    """Every module the source of module `name` imports: project modules by full name (`from pkg import
    submodule` counts as the submodule), other packages by their top-level name."""
    tree = ast.parse(source, name)
    package = name if is_package else name.rpartition(".")[0]
    found: set[str] = set()
    typing_only = {  # `if TYPE_CHECKING:` imports never run: annotations only
        id(inner)
        for node in ast.walk(tree)
        if isinstance(node, ast.If)
        and getattr(node.test, "id", getattr(node.test, "attr", "")) == "TYPE_CHECKING"
        for stmt in node.body
        for inner in ast.walk(stmt)
    }
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if dynamic := dynamic_import(node):  # importlib.import_module("x.y") / __import__("x.y")
            found.add(dynamic if dynamic in modules else dynamic.split(".")[0])
        elif isinstance(node, ast.Import):
            found |= {
                alias.name if alias.name in modules else alias.name.split(".")[0] for alias in node.names
            }
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join([*base, node.module] if node.module else base)
            else:
                target = node.module or ""
            if target not in modules:
                found.add(target.split(".")[0])
                continue
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                found.add(sub if sub in modules else target)
    found.discard(name)
    return found


def dynamic_import(node: ast.AST) -> str | None:
    """The module a call `importlib.import_module("name")`, `import_module("name")` or
    `__import__("name")` with a constant name imports; None for any other node."""
    if not (isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant)):
        return None
    func = node.func
    called = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", None)
    name = node.args[0].value
    return name if called in ("import_module", "__import__") and isinstance(name, str) else None


def graph(folders: tuple[str, ...] = PACKAGES) -> dict[str, set[str]]:
    files = source_files(folders)
    modules = set(files) | set(source_files())
    return {name: imports_of(path, modules) for name, path in files.items()}


def test_packages_import_only_what_the_rules_allow():
    problems = []
    for name, deps in graph((*PACKAGES, "liftgs", "benchmarks", "scripts")).items():
        top = package_of(name)
        for dep in deps:
            other = package_of(dep)
            if other in ALLOWED and other != top and other not in ALLOWED[top]:
                problems.append(f"{name} imports {dep}")
    assert not problems, problems


def test_only_the_labeler_and_the_text_tower_import_onnxruntime():
    offenders = [
        name
        for name, deps in graph().items()
        if "onnxruntime" in deps
        and not name.startswith("liftgs.labeler")
        and name not in ONNXRUNTIME_OUTSIDE_LABELER
    ]
    assert not offenders, offenders


def test_nothing_imports_a_cli():
    deps = graph((*PACKAGES, "benchmarks"))
    clis = {n for n in deps if n.endswith(".cli") or n.endswith("_cli")}
    expected = ("labeler.cli", "trainer.cli", "inference.cli", "evaluation.cli", "schemas.inspect_cli")
    assert {f"liftgs.{c}" for c in expected} <= clis
    offenders = [f"{name} imports {d}" for name, ds in deps.items() for d in ds if d in clis]
    assert not offenders, offenders


def with_package_inits(deps: dict[str, set[str]]) -> dict[str, set[str]]:
    """Importing `a.b.c` first runs the `__init__` of `a` and of `a.b`: each import also depends on the
    packages above its target, except the importer's own (they are already being initialised)."""

    def ancestors(name: str) -> set[str]:
        parts = name.split(".")
        return {".".join(parts[:k]) for k in range(1, len(parts))}

    return {
        name: {a for d in ds for a in {d, *ancestors(d)} if a in deps} - ancestors(name) - {name}
        for name, ds in deps.items()
    }


def find_cycles(deps: dict[str, set[str]]) -> list[list[str]]:
    cycles: list[list[str]] = []
    state: dict[str, str] = {}

    def visit(node: str, stack: list[str]) -> None:
        state[node] = "open"
        for dep in sorted(deps.get(node, ())):
            if state.get(dep) == "open":
                cycles.append([*stack[stack.index(dep) :], dep])
            elif dep not in state:
                visit(dep, [*stack, dep])
        state[node] = "done"

    for node in sorted(deps):
        if node not in state:
            visit(node, [node])
    return cycles


def test_no_import_cycles():
    """No cycle among the modules, counting the package `__init__`s every import runs first."""
    deps = {name: {d for d in ds if d.split(".")[0] == "liftgs"} for name, ds in graph().items()}
    cycles = find_cycles(with_package_inits(deps))
    assert not cycles, cycles


def test_the_cycle_check_sees_a_cycle_through_a_package_init():
    """a.x imports b.y; b/__init__ imports b.z, which imports a.x: a cycle only through b's __init__."""
    deps = {"a": set(), "a.x": {"b.y"}, "b": {"b.z"}, "b.y": set(), "b.z": {"a.x"}}
    assert find_cycles(deps) == []
    assert find_cycles(with_package_inits(deps))


@pytest.mark.parametrize(
    ("source", "expected"),
    [
        ("from liftgs.schemas.store import Store\n", {"liftgs.schemas.store"}),
        ("from liftgs.trainer.sparse import spconv_backend\n", {"liftgs.trainer.sparse.spconv_backend"}),
        ("def f():\n    from liftgs.labeler.scans import open_scan\n", {"liftgs.labeler.scans"}),
        ("import onnxruntime as ort\n", {"onnxruntime"}),
        ("from .query import load_model\n", {"liftgs.inference.query"}),
        (
            "import importlib\nimportlib.import_module('liftgs.labeler.label')\n",
            {"importlib", "liftgs.labeler.label"},
        ),
        ("m = __import__('onnxruntime')\n", {"onnxruntime"}),
        ("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import torch\n", {"typing"}),
    ],
)
def test_the_walk_sees_every_kind_of_import(source: str, expected: set[str]):
    """The checker itself: module-level, function-level, submodule and relative imports are all seen."""
    assert imports_in(source, "liftgs.inference.probe", False, set(source_files())) == expected


def test_every_pointer_to_the_design_names_one_of_its_sections():
    headings = [
        line[3:].strip()
        for line in (ROOT / "docs" / "DESIGN.md").read_text().splitlines()
        if line.startswith("## ")
    ]
    pointers = []
    for path in [*source_files((*PACKAGES, "benchmarks", "tests")).values(), ROOT / "README.md"]:
        text = " ".join(path.read_text().split())  # docstrings wrap
        for section in re.findall(r'docs/DESIGN\.md[,]? \(?"([^"]+)"', text):
            pointers.append((path.name, section))
    assert len(pointers) >= 9
    missing = [(f, s) for f, s in pointers if not any(h.startswith(s) for h in headings)]
    assert not missing, (missing, headings)


def test_importing_the_trainer_loads_neither_the_labeler_nor_onnxruntime():
    code = (
        "import sys, liftgs.trainer.train, liftgs.inference.query, liftgs.evaluation.evaluate\n"
        "print(sorted(m for m in sys.modules if m.startswith(('liftgs.labeler', 'onnxruntime'))))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert out.stdout.strip() == "[]", out.stdout


def test_every_torch_load_is_weights_only():
    """Checkpoints are untrusted files: torch.load must never unpickle arbitrary objects."""
    offenders = []
    for name, path in source_files((*PACKAGES, "benchmarks", "tests")).items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call) and getattr(node.func, "attr", None) == "load":
                owner = getattr(node.func.value, "id", None)
                safe = any(
                    k.arg == "weights_only" and isinstance(k.value, ast.Constant) and k.value.value is True
                    for k in node.keywords
                )
                if owner == "torch" and not safe:
                    offenders.append(f"{name}:{node.lineno}")
    assert not offenders, offenders


MAX_BODY_LINES = 60  # docs/DESIGN.md, "Functions a reader can hold"


def long_functions(source: str, limit: int = MAX_BODY_LINES) -> list[tuple[str, int]]:
    """(name, body lines) of every function in `source` whose body, after its docstring, is longer than
    `limit` lines (a nested function counts in its parent too)."""
    long = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            body = node.body
            if isinstance(body[0], ast.Expr) and isinstance(getattr(body[0], "value", None), ast.Constant):
                body = body[1:]
            lines = node.end_lineno - body[0].lineno + 1 if body else 0
            if lines > limit:
                long.append((node.name, lines))
    return long


def test_no_function_outside_the_tests_is_longer_than_a_reader_can_hold():
    """Function bodies (docstrings aside) stay within MAX_BODY_LINES in every package, the benchmarks and
    the scripts; ruff's C901 / PLR0912 / PLR0915 (pyproject.toml) hold complexity, branches, statements."""
    files = {**source_files((*PACKAGES, "liftgs", "scripts")), **source_files(("benchmarks",))}
    long = {f"{name}.{fn}": n for name, path in files.items() for fn, n in long_functions(path.read_text())}
    assert not long, f"functions over {MAX_BODY_LINES} lines: {long}"
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_BODY_LINES + 1))
    assert long_functions(f'def f():\n    """doc"""\n{body}\n') == [("f", MAX_BODY_LINES + 1)]


FIXTURES_AND_TOOLS = ("liftgs.labeler.synth", "liftgs.labeler.stubs", "liftgs.labeler.export")


def test_the_labeling_path_never_imports_the_fixtures_or_tools():
    """synth/, stubs/ and export/ are leaves of the labeler (docs/DESIGN.md, "Functions a reader can
    hold"): no other package or labeler module imports them; benchmarks, the demo and tests may."""
    deps = graph()

    def fixture(name: str) -> bool:
        return any(name == f or name.startswith(f + ".") for f in FIXTURES_AND_TOOLS)

    found = sorted(
        (m, d)
        for m, targets in deps.items()
        if not fixture(m) and package_of(m) != "pipelines"
        for d in targets
        if fixture(d)
    )
    assert not found, found
