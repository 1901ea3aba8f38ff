"""What `pip install liftgs` puts on a machine: one top-level module, `liftgs`, whose subpackages are the
repository's folders; every entry point and every module importable from the installed wheel alone."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("schemas", "labeler", "trainer", "inference", "evaluation", "viewer", "pipelines")


def test_every_package_folder_is_listed_in_pyproject():
    """setuptools installs only the packages pyproject lists; a new folder left out would be missing from
    the wheel while the editable install (and so every other test) still finds it."""
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    folders = {
        "liftgs." + ".".join(p.parent.relative_to(ROOT).parts)
        for top in FOLDERS
        for p in (ROOT / top).rglob("__init__.py")
    }
    assert set(config["packages"]) == folders | {"liftgs"}
    assert config["package-dir"] == {"liftgs": "liftgs", **{f"liftgs.{f}": f for f in FOLDERS}}


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> tuple[Path, set[str]]:
    """The wheel built from this checkout, installed without dependencies into a fresh virtualenv:
    (its python, the names the install added to site-packages)."""
    work = tmp_path_factory.mktemp("wheel")
    # built from a copy of what the wheel is made of: setuptools' build/ folder in the checkout could
    # hold modules deleted since, and would put them into the wheel
    source = work / "source"
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        (source / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / name, source / name)
    for folder in ("liftgs", *FOLDERS):
        shutil.copytree(ROOT / folder, source / folder, ignore=shutil.ignore_patterns("__pycache__"))
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", work, source],
        check=True,
        capture_output=True,
    )
    (wheel,) = work.glob("liftgs-*.whl")
    env_dir = work / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", env_dir], check=True)
    python = env_dir / "bin" / "python"
    site = Path(
        subprocess.run(
            [python, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
            check=True,
            capture_output=True,
            text=True,
        ).stdout.strip()
    )
    before = set(os.listdir(site))
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", python, "install", "-q", "--no-deps", "--no-index", wheel],
        check=True,
        capture_output=True,
    )
    added = set(os.listdir(site)) - before
    # the dependencies (torch, zarr, ...) from this test's environment, appended after the fresh site: a
    # plain path line in a .pth file is not a site dir, so this checkout's editable finder is not loaded
    (site / "zz-dependencies.pth").write_text(sysconfig.get_path("purelib") + "\n")
    return python, added


def test_the_wheel_adds_one_top_level_module(installed):
    _, added = installed
    assert {a for a in added if not a.endswith(".dist-info")} == {"liftgs"}, added


def test_every_module_imports_from_the_installed_wheel(installed, tmp_path):
    """From a folder outside the checkout, every module of the wheel imports, and from the wheel (no old
    top-level name such as `schemas` or `trainer` is left in an import: it would fail here)."""
    python, _ = installed
    code = (
        "import importlib, pkgutil, liftgs\n"
        "names = [m.name for m in pkgutil.walk_packages(liftgs.__path__, 'liftgs.')]\n"
        "for name in names:\n"
        "    module = importlib.import_module(name)\n"
        "    assert '/venv/' in module.__file__, (name, module.__file__)\n"
        "print(len(names))\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run([python, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-3000:]
    assert int(out.stdout.split()[-1]) > 100


def test_the_installed_entry_points_start(installed, tmp_path):
    python, _ = installed
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    for name in ("liftgs-train", "liftgs-query", "liftgs-label"):
        assert scripts[name].startswith("liftgs.")
        out = subprocess.run(
            [python.parent / name, "--help"], cwd=tmp_path, capture_output=True, text=True, check=False
        )
        assert out.returncode == 0 and "Usage:" in out.stdout, (name, out.stderr[-2000:])
