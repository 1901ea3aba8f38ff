"""Full disks for real: training, labeling (with and without captions) and fusion write onto a small tmpfs
(`mount -t tmpfs -o size=...`, root needed; skipped otherwise) that fills up mid-job. Each must stop with a
one-line message naming the path and the fix, leave what was committed (the previous checkpoint, the
committed parts) intact and no temporary behind, and resume once space is freed (the tmpfs remounted
larger) to exactly what an uninterrupted run writes. `make test-faults` runs these."""

from __future__ import annotations

import contextlib
import json
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from faults import store_digest

from liftgs.labeler.stubs.vlm_server import StubVlmServer
from liftgs.labeler.synth.scan import SynthOptions, write_synthetic_scan

pytestmark = pytest.mark.slow
BIN = Path(sys.executable).parent
FAST = ["--set", "amg.points_per_side=8", "--set", "min_segment_pixels=30"]


@contextlib.contextmanager
def tmpfs(path: Path, size: int) -> Iterator[Path]:
    """A tmpfs of `size` bytes mounted at `path` (made here), unmounted after."""
    path.mkdir(parents=True)
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True
    )
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (root needed): {mounted.stderr.decode().strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def grow(path: Path, size: int) -> None:
    """Free space: remount the tmpfs at `path` with room for `size` bytes."""
    subprocess.run(["mount", "-o", f"remount,size={size}", str(path)], check=True)


def used_bytes(path: Path) -> int:
    return shutil.disk_usage(path).used


def run(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(a) for a in argv], capture_output=True, text=True, timeout=600)


def _one_line_error(result: subprocess.CompletedProcess[str], tool: str) -> str:
    lines = [line for line in result.stderr.splitlines() if line.startswith(f"{tool}: ")]
    assert "Traceback" not in result.stderr + result.stdout, result.stderr
    assert len(lines) == 1, result.stderr
    return lines[0]


def _no_temporaries(root: Path) -> None:
    leftovers = [p for p in root.rglob("*") if p.name.endswith(".tmp") or ".staging" in p.parts[-2:-1]]
    assert not leftovers, leftovers


@pytest.fixture(scope="module")
def scans(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("fullscans")
    opts = SynthOptions(frames=6, width=160, height=120, depth_width=160, depth_height=120, objects=4)
    for i in range(2):
        write_synthetic_scan(root / f"room{i}", i + 20, opts)
    return root


def test_training_on_a_full_disk_keeps_the_previous_checkpoint_and_resumes(labeled_store, tmp_path: Path):
    config = tmp_path / "config.json"
    config.write_text(
        json.dumps(
            {"model": "small", "steps": 4, "checkpoint_every": 2, "warmup": 1, "preview_every": 0,
             "data": {"width": 32, "height": 24, "min_pixels": 20}}
        )
    )  # fmt: skip
    train = [BIN / "liftgs-train", "--store", labeled_store.root, "--config", config]
    with tmpfs(tmp_path / "disk", 64 << 20) as disk:
        straight = disk / "straight"
        assert run(*train, "--out", straight).returncode == 0
        run_size = used_bytes(disk)  # one checkpoint and the run's other files
        checkpoint = (straight / "checkpoint.pt").stat().st_size
        expected = (straight / "scalars.csv").read_text()
        shutil.rmtree(straight)
        grow(disk, run_size + checkpoint // 2)  # the step-2 checkpoint fits, the step-4 one not beside it
        run_dir = disk / "run"
        full = run(*train, "--out", run_dir)
        assert full.returncode == 2, full.stderr
        message = _one_line_error(full, "liftgs-train")
        assert f"{run_dir / 'checkpoint.pt'}: writing the checkpoint failed" in message, message
        assert "free space on" in message and "rerun with --resume" in message, message
        previous = torch.load(run_dir / "checkpoint.pt", weights_only=True)  # intact, loadable
        assert previous["step"] == 2
        _no_temporaries(run_dir)
        grow(disk, 64 << 20)
        resumed = run(*train, "--out", run_dir, "--resume")
        assert resumed.returncode == 0, resumed.stderr
        state = torch.load(run_dir / "checkpoint.pt", weights_only=True)
        assert state["step"] == 4
        assert (run_dir / "scalars.csv").read_text() == expected  # as if the disk had never filled


def test_training_on_a_disk_full_from_the_start_says_so_in_one_line(labeled_store, tmp_path: Path):
    """The run's other files (scalars, TensorBoard events) meet the full disk before any checkpoint."""
    train = [BIN / "liftgs-train", "--store", labeled_store.root, "--steps", "2"]
    with tmpfs(tmp_path / "disk", 4096) as disk:
        full = run(*train, "--out", disk / "run", "--model", "small")
        assert full.returncode == 1, full.stderr
        message = _one_line_error(full, "liftgs-train")
        assert "No space left on device" in message and "free space and rerun with --resume" in message
        assert str(disk / "run") in message, message


def _label_or_fuse(
    tool: str, scans: Path, out: Path, stub_bundles, *extra: str
) -> subprocess.CompletedProcess[str]:
    if tool == "liftgs-fuse":
        return run(BIN / tool, scans, "--out", out, "--window", "2", *extra)
    sam, clip = stub_bundles["sam"], stub_bundles["clip"]
    return run(BIN / tool, scans, "--sam", sam, "--clip", clip, "--out", out, *FAST, *extra)


@pytest.mark.parametrize("tool", ["liftgs-label", "liftgs-fuse", "liftgs-label --captioner"])
def test_a_full_disk_mid_job_keeps_committed_scenes_and_a_rerun_resumes(
    tool: str, stub_bundles, scans: Path, tmp_path: Path
):
    tool, *rest = tool.split()
    with contextlib.ExitStack() as stack:
        extra: list[str] = []
        if rest:  # captions from the stub server: the answers are cached in the store as they arrive
            server = stack.enter_context(StubVlmServer(stub_bundles["captioner"]))
            extra = [*rest, server.url]
        disk = stack.enter_context(tmpfs(tmp_path / "disk", 256 << 20))
        empty = used_bytes(disk)
        out = disk / "store.zarr"
        assert _label_or_fuse(tool, scans / "room0", out, stub_bundles, *extra).returncode == 0
        room0 = used_bytes(disk) - empty
        shutil.rmtree(out)
        reference = disk / "reference.zarr"  # both scenes, uninterrupted
        assert _label_or_fuse(tool, scans, reference, stub_bundles, *extra).returncode == 0
        expected = store_digest(reference)
        room1 = used_bytes(disk) - empty - room0
        shutil.rmtree(reference)
        grow(disk, used_bytes(disk) + room0 + room1 // 2)  # room for room0 and half of room1
        full = _label_or_fuse(tool, scans, out, stub_bundles, *extra)
        assert full.returncode == 1, full.stderr
        message = _one_line_error(full, tool)
        assert f"writing room1 into {out} failed" in message and "No space left on device" in message, message
        assert "Committed scenes are intact; free space and rerun to resume" in message, message
        found = store_digest(out)
        assert found["scenes"] == {"room0": expected["scenes"]["room0"]}  # room0 committed, as uninterrupted
        assert found["staging_leftovers"] == []
        _no_temporaries(out)
        grow(disk, 256 << 20)
        resumed = _label_or_fuse(tool, scans, out, stub_bundles, *extra)
        assert resumed.returncode == 0 and "1 already done" in resumed.stdout, resumed.stderr
        found = store_digest(out)
        if rest:  # the answers cached before the disk filled were not asked again: provenance counts them
            cached = [
                d["scenes"]["room1"]["labels"]["attrs"]["provenance"]["captioner"] for d in (expected, found)
            ]
            assert cached[0]["cached"] == 0 and cached[1]["cached"] > 0, cached
            cached[1]["cached"] = 0
        assert found == expected
