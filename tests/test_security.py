"""Files users hand us are untrusted: checkpoints cannot run code, the store never deletes or writes
through links or outside itself, symlinks inside scans are followed on purpose (read only), and no
command makes network calls (onnxruntime's telemetry is off)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from liftgs.evaluation.cli import main as eval_main
from liftgs.inference.cli import main as query_main
from liftgs.labeler.scans import open_scan
from liftgs.schemas.store import Store, StoreError
from liftgs.trainer.cli import main as train_main


class _Payload:
    """Unpickling this creates a folder: what a malicious checkpoint would do instead."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.makedirs, (str(self.marker),))


def _malicious_run(trained_run: Path, folder: Path) -> tuple[Path, Path]:
    """A copy of a real run whose checkpoint also carries the payload (run folder, marker path)."""
    shutil.copytree(trained_run, folder)
    marker = folder.parent / f"{folder.name}-PWNED"
    state = torch.load(folder / "checkpoint.pt", weights_only=True)
    state["extra"] = _Payload(marker)
    torch.save(state, folder / "checkpoint.pt")
    return folder, marker


def test_a_malicious_checkpoint_is_refused_by_every_command_before_it_acts(
    trained_run, stub_bundles, labeled_store, tmp_path: Path
):
    clip, store = str(stub_bundles["clip"]), str(labeled_store.root)
    model_args = ["--clip", clip, "--store", store, "--out", str(tmp_path / "out")]
    scene = labeled_store.scenes()[0]
    commands = {
        "query": (query_main, lambda run: ["--ckpt", str(run), *model_args, "--scene", scene, "the red box"]),
        "eval": (eval_main, lambda run: ["--ckpt", str(run), *model_args, "--task", "instseg"]),
        "resume": (train_main, lambda run: ["--store", store, "--out", str(run), "--resume", "--steps", "4"]),
        "init": (
            train_main,
            lambda run: (
                [
                    "--store",
                    store,
                    "--out",
                    str(tmp_path / "ft"),
                    "--finetune",
                    "--init",
                    str(run),
                    "--clip",
                    clip,
                    "--steps",
                    "1",
                ]
            ),
        ),
    }
    for name, (command, args) in commands.items():
        run, marker = _malicious_run(trained_run, tmp_path / f"run-{name}")
        result = CliRunner().invoke(command, args(run))
        assert result.exit_code == 2, (name, result.output)
        assert "checkpoint.pt: refused" in result.output and "could run code" in result.output, name
        assert not marker.exists(), f"{name}: the checkpoint's pickle ran"
    # the benign checkpoint it was made from still loads everywhere
    assert torch.load(trained_run / "checkpoint.pt", weights_only=True)["step"] == 20


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"", "not a readable checkpoint (empty, truncated"),
        (b"PK\x03\x04 not really a zip", "not a readable checkpoint"),
        ("wrong-keys", "not a liftgs-train checkpoint: missing ['model', 'config', 'text_dim', 'step'"),
        ("truncated", "not a readable checkpoint"),
    ],
)
def test_damaged_checkpoints_are_clear_errors(
    trained_run, run_args, labeled_store, tmp_path, content, message
):
    run = tmp_path / "run"
    run.mkdir()
    path = run / "checkpoint.pt"
    if content == "wrong-keys":
        torch.save({"weights": torch.zeros(2)}, path)
    elif content == "truncated":
        data = (trained_run / "checkpoint.pt").read_bytes()
        path.write_bytes(data[: len(data) // 2])
    else:
        path.write_bytes(content)
    args = [
        *run_args[2:],
        "--ckpt",
        str(run),
        "--scene",
        labeled_store.scenes()[0],
        "--out",
        str(tmp_path / "q"),
    ]
    result = CliRunner().invoke(query_main, [*args, "the red box"])
    assert result.exit_code == 2 and str(path) in result.output and message in result.output, result.output
    result = CliRunner().invoke(
        train_main, ["--store", str(labeled_store.root), "--out", str(run), "--resume"]
    )
    assert result.exit_code == 2 and str(path) in result.output and message in result.output, result.output


def test_the_store_refuses_a_symlinked_scenes_folder_and_deletes_nothing(tmp_path: Path):
    store = Store.create(tmp_path / "s.zarr")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "precious").mkdir()
    (elsewhere / "precious" / "data.txt").write_text("keep me")
    shutil.rmtree(store.root / "scenes")
    (store.root / "scenes").symlink_to(elsewhere)
    with pytest.raises(StoreError, match=r"scenes: is a symlink"):
        Store.open(store.root)
    assert (elsewhere / "precious" / "data.txt").read_text() == "keep me"


def test_the_store_never_deletes_a_scene_folder_it_did_not_create(tmp_path: Path):
    store = Store.create(tmp_path / "s.zarr")
    foreign = store.root / "scenes" / "scene0000_00"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with (
        pytest.raises(StoreError, match=r"not a liftgs scene group .* will not delete it"),
        store.write_part("scene0000_00", "points") as writer,
    ):
        writer.write("xyz", np.zeros((1, 3), np.float32))
    assert (foreign / "notes.txt").read_text() == "mine"
    link = store.root / "scenes" / "scene0001_00"
    link.symlink_to(tmp_path)
    with pytest.raises(StoreError, match="is a symlink"), store.write_part("scene0001_00", "points"):
        pass
    assert link.is_symlink() and (tmp_path / "s.zarr").exists()


def test_symlinks_inside_a_scan_are_followed(synth_scan: Path, tmp_path: Path):
    """Scan folders are often symlink farms into a dataset tree: liftgs reads through links (and never
    writes into a scan), so a linked frame reads exactly as the file it points to."""
    farm = tmp_path / synth_scan.name
    farm.mkdir()
    for entry in synth_scan.iterdir():
        (farm / entry.name).symlink_to(entry.resolve(), target_is_directory=entry.is_dir())
    color = farm / "color"
    color.unlink()
    color.mkdir()
    for image in (synth_scan / "color").iterdir():
        (color / image.name).symlink_to(image.resolve())
    ours, theirs = open_scan(farm), open_scan(synth_scan)
    assert [r.frame_id for r in ours.records] == [r.frame_id for r in theirs.records]
    a, b = ours.load(ours.records[1]), theirs.load(theirs.records[1])
    np.testing.assert_array_equal(a.color, b.color)
    np.testing.assert_array_equal(a.depth, b.depth)


@pytest.mark.skipif(shutil.which("strace") is None, reason="strace is needed to watch system calls")
def test_a_query_makes_no_network_calls(run_args, labeled_store, tmp_path: Path):
    """onnxruntime 1.32 looks up a telemetry host unless told not to; liftgs turns it off in every
    process that loads onnxruntime. strace sees every socket the query opens."""
    trace = tmp_path / "trace.txt"
    query = [sys.executable, "-m", "liftgs.inference.cli", *run_args, "--scene", labeled_store.scenes()[0]]
    env = {k: v for k, v in os.environ.items() if k != "ORT_DISABLE_TELEMETRY"}
    subprocess.run(
        ["strace", "-f", "-e", "trace=connect,sendto,sendmsg,sendmmsg", "-o", str(trace),
         *query, "--out", str(tmp_path / "q"), "--device", "cpu", "the red box"],
        check=True, capture_output=True, env=env, cwd=Path(__file__).resolve().parents[1],
    )  # fmt: skip
    calls = [line for line in trace.read_text().splitlines() if "AF_INET" in line or "microsoft" in line]
    assert not calls, calls[:5]
    assert (tmp_path / "q" / "answers.json").exists()
