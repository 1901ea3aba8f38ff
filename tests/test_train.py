"""The training loop on a stub-labeled synthetic store: the loss falls, resume continues exactly, a
non-finite loss stops with the step and scene named."""

from __future__ import annotations

import gc
import os
from dataclasses import replace
from pathlib import Path

import cv2
import pytest
import torch
from click.testing import CliRunner

from liftgs.trainer.data.dataset import DataConfig
from liftgs.trainer.train import TrainConfig, TrainingDivergedError, train

DATA = DataConfig(width=32, height=24, min_pixels=20)


@pytest.mark.slow  # 22 s (make test-slow); bit-exact resume is also held by the two tests below
def test_resume_continues_exactly(labeled_store, tmp_path: Path):
    # batches of two 2-view samples, loaded by a worker process, augmented
    config = TrainConfig(
        steps=4,
        checkpoint_every=2,
        warmup=2,
        lr=1e-3,
        batch_size=2,
        num_workers=1,
        data=replace(DATA, views=2),
    )
    straight = train([labeled_store], tmp_path / "a", config, progress=False)
    first = train([labeled_store], tmp_path / "b", replace(config, steps=2), progress=False)
    rest = train([labeled_store], tmp_path / "b", config, resume=True, progress=False)
    assert first + rest == straight  # bit for bit, step for step
    assert len(first + rest) == len(straight) == 4
    rows = (tmp_path / "b" / "scalars.csv").read_text().strip().splitlines()
    assert rows[0].startswith("step,lr,") and len(rows) == 5


def test_training_in_pieces_with_until_equals_one_run(labeled_store, tmp_path: Path):
    """Early stopping trains in pieces (`until`) on one schedule: the pieces equal one uninterrupted run."""
    config = TrainConfig(steps=4, checkpoint_every=4, warmup=1, lr=1e-3, data=DATA)
    straight = train([labeled_store], tmp_path / "a", config, progress=False)
    first = train([labeled_store], tmp_path / "b", config, progress=False, until=2)
    assert torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)["step"] == 2
    rest = train([labeled_store], tmp_path / "b", config, resume=True, progress=False, until=10)
    assert first + rest == straight


def test_resume_after_a_kill_between_checkpoints_writes_each_step_once(labeled_store, tmp_path: Path):
    """A run killed after logging steps its last checkpoint does not hold: the resume drops those rows."""
    config = TrainConfig(steps=4, checkpoint_every=2, warmup=1, lr=1e-3, data=DATA, preview_every=0)
    train([labeled_store], tmp_path / "straight", config, progress=False)
    expected = (tmp_path / "straight" / "scalars.csv").read_bytes()
    train([labeled_store], tmp_path / "run", config, progress=False, until=2)
    scalars = tmp_path / "run" / "scalars.csv"
    with open(scalars, "ab") as f:  # step 3 logged, then killed; then a row cut mid-write
        f.write(b"3," + b",".join([b"0.5"] * 7) + b"\r\n" + b"1")
    train([labeled_store], tmp_path / "run", config, resume=True, progress=False)
    assert scalars.read_bytes() == expected  # each step once, as written (csv's \r\n line ends kept)
    # killed before the first row (the file exists, without its header) and before any checkpoint
    (tmp_path / "early").mkdir()
    (tmp_path / "early" / "scalars.csv").write_bytes(b"")
    train([labeled_store], tmp_path / "early", config, resume=True, progress=False)
    assert (tmp_path / "early" / "scalars.csv").read_bytes() == expected


def test_a_full_disk_during_a_checkpoint_is_a_message_and_leaves_nothing(
    labeled_store, tmp_path, monkeypatch
):
    import errno

    import liftgs.trainer.checkpoint
    from liftgs.trainer.checkpoint import CheckpointError

    run = tmp_path / "run"
    run.mkdir()
    (run / ".checkpoint.pt.999.tmp").write_bytes(b"left by a killed save")

    def full(state, path):
        Path(path).write_bytes(b"partial")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(liftgs.trainer.checkpoint.torch, "save", full)
    config = TrainConfig(steps=1, checkpoint_every=1, warmup=1, data=DATA, preview_every=0)
    with pytest.raises(
        CheckpointError, match=r"checkpoint.pt: writing the checkpoint failed .*No space left"
    ):
        train([labeled_store], run, config, progress=False)
    assert not list(run.glob(".checkpoint.pt.*")) and not (run / "checkpoint.pt").exists()


def test_training_refuses_an_invalid_store_before_the_first_step(labeled_store, tmp_path: Path):
    import shutil

    import zarr

    from liftgs.schemas.store import Store, StoreError

    copy = tmp_path / "store.zarr"
    shutil.copytree(labeled_store.root, copy)
    group = zarr.open_group(str(copy / "scenes" / "synth0000_00" / "labels"), mode="a")
    area = group["segments/area"][:]
    del group["segments/area"]
    group.create_array("segments/area", data=area.astype("float32"))
    with pytest.raises(StoreError, match=r"not a valid store: .*area.*dtype float32, expected int64"):
        train([Store.open(copy)], tmp_path / "run", TrainConfig(steps=1, data=DATA), progress=False)
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


@pytest.mark.slow  # about 2 minutes on 2 cores
def test_loss_falls(labeled_store, tmp_path: Path):
    config = TrainConfig(steps=30, checkpoint_every=30, warmup=3, lr=1e-3, data=DATA)
    losses = train([labeled_store], tmp_path / "run", config, progress=False)
    assert sum(losses[-5:]) / 5 < 0.8 * sum(losses[:5]) / 5
    assert (tmp_path / "run" / "checkpoint.pt").exists()


def test_non_finite_loss_names_step_and_scene(labeled_store, tmp_path: Path, monkeypatch):
    import liftgs.trainer.pretrain as pretrain_module

    real = pretrain_module.sample_loss

    def poisoned(*args, **kwargs):
        terms = real(*args, **kwargs)
        terms["total"] = terms["total"] * float("nan")
        return terms

    monkeypatch.setattr(pretrain_module, "sample_loss", poisoned)
    with pytest.raises(
        TrainingDivergedError, match=r"step 0 on scene synth0000_00.*last good checkpoint: none yet"
    ):
        train([labeled_store], tmp_path / "nan", TrainConfig(steps=2, data=DATA), progress=False)


def test_device_cuda_means_this_processs_gpu(monkeypatch):
    """--device cuda used to reach torch.cuda.set_device without an index, which refuses it."""
    from liftgs.trainer.train import setup_ranks

    chosen = []
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.setattr(torch.cuda, "set_device", chosen.append)
    monkeypatch.setenv("LOCAL_RANK", "1")
    assert setup_ranks("cuda").device == torch.device("cuda:1") and chosen == [torch.device("cuda:1")]
    with pytest.raises(ValueError, match="'cuda:2': 2 CUDA device"):
        setup_ranks("cuda:2")


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the machine without CUDA")
def test_cuda_device_without_cuda_is_a_clear_error(labeled_store, tmp_path: Path):
    from liftgs.trainer.cli import main as train_main

    args = ["--store", str(labeled_store.root), "--out", str(tmp_path / "run"), "--device", "cuda"]
    result = CliRunner().invoke(train_main, args)
    assert result.exit_code == 2 and "0 CUDA device(s) visible" in result.output, result.output
    assert "--device cpu" in result.output and not (tmp_path / "run" / "checkpoint.pt").exists()


class _Finalised:
    """Garbage in a reference cycle that records, when finalised, the process that finalised it."""

    def __init__(self, record: Path):
        self.record, self.me = record, self

    def __del__(self) -> None:
        with open(self.record, "a") as f:
            f.write(f"{os.getpid()}\n")


def test_workers_never_finalise_what_they_inherit(labeled_store, tmp_path: Path, monkeypatch):
    """A DataLoader worker that collects garbage it inherited runs that object's destructor in the fork;
    for an ONNX Runtime session left over from earlier work that hung the worker for good (seen in CI).
    Garbage is now freed before the fork, and the workers never collect what they inherited."""
    import liftgs.trainer.data.stream as stream

    real_iter = stream.SeededStream.__iter__

    def collecting_iter(self):
        gc.collect()  # what a worker's own allocations trigger sooner or later
        yield from real_iter(self)

    monkeypatch.setattr(stream.SeededStream, "__iter__", collecting_iter)
    record = tmp_path / "finalised.txt"
    held = _Finalised(record)
    gc.collect(1)  # out of the young generations, as long-lived objects are
    gc.disable()  # nothing frees it before the workers start but the trainer itself
    del held  # garbage now, in a cycle
    try:
        config = TrainConfig(steps=2, warmup=1, preview_every=0, num_workers=2, data=DATA)
        train([labeled_store], tmp_path / "run", config, progress=False)
    finally:
        gc.enable()
    assert record.read_text().split() == [str(os.getpid())]


def test_train_cli(labeled_store, tmp_path: Path):
    from liftgs.trainer.cli import main as train_main

    config = tmp_path / "train.json"
    config.write_text(
        '{"lr": 0.001, "warmup": 1, "batch_size": 2, "data": {"width": 32, "height": 24, "min_pixels": 20, '
        '"augment": {"scale": [0.95, 1.05], "up_axis": 2}}, "losses": {"match": {"dice": 4.0}}}'
    )
    args = [
        "--store",
        str(labeled_store.root),
        "--out",
        str(tmp_path / "run"),
        "--config",
        str(config),
        "--steps",
        "2",
    ]
    result = CliRunner().invoke(train_main, args)
    assert result.exit_code == 0 and "trained to step 2" in result.output, result.output
    again = CliRunner().invoke(train_main, [*args, "--resume"])
    assert again.exit_code == 0 and "already at step 2" in again.output
    # a second run into the same folder without --resume must not replace the trained checkpoint
    checkpoint = tmp_path / "run" / "checkpoint.pt"
    before = checkpoint.read_bytes()
    refused = CliRunner().invoke(train_main, args)
    assert refused.exit_code == 2 and "already holds a checkpoint" in refused.output, refused.output
    assert "--resume" in refused.output and checkpoint.read_bytes() == before
    redo = CliRunner().invoke(train_main, [*args, "--overwrite"])
    assert redo.exit_code == 0 and "trained to step 2" in redo.output, redo.output
    bad = tmp_path / "bad.json"
    bad.write_text('{"learning_rate": 1}')
    result = CliRunner().invoke(train_main, [*args[:-4], "--config", str(bad)])
    assert result.exit_code != 0 and "unknown settings ['learning_rate']" in result.output


def test_previews_and_tensorboard(labeled_store, tmp_path: Path):
    config = TrainConfig(steps=2, preview_every=2, warmup=1, data=DATA)
    train([labeled_store], tmp_path / "run", config, progress=False)
    previews = sorted((tmp_path / "run" / "previews").glob("*.png"))
    assert [p.name for p in previews] == ["step_000001.png", "step_000002.png"]
    panel = cv2.imread(str(previews[-1]))
    assert panel.shape == (DATA.height, 4 * DATA.width, 3)
    assert panel[:, : DATA.width].std() > 5, "the target image is not blank"
    accumulator = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
    events = accumulator.EventAccumulator(str(tmp_path / "run" / "tensorboard"))
    events.Reload()
    assert [e.step for e in events.Scalars("loss/total")] == [1, 2]


def test_pretraining_and_finetuning_steps_under_bf16_autocast(
    labeled_store, stub_bundles, tmp_path: Path, monkeypatch
):
    """The loops as they run on CUDA with amp (the default there), with CPU autocast in its place: finite
    losses and a checkpoint, previews included."""
    import liftgs.trainer.task
    from liftgs.trainer.finetune import FinetuneConfig

    def cpu_autocast(device: torch.device, enabled: bool):
        return torch.autocast("cpu", dtype=torch.bfloat16, enabled=enabled)

    monkeypatch.setattr(liftgs.trainer.task, "mixed_precision", cpu_autocast)  # the one forward of both tasks
    config = TrainConfig(steps=2, warmup=1, preview_every=2, amp=True, data=DATA)
    tune = FinetuneConfig(clip=str(stub_bundles["clip"]), task="instseg", min_points=5)
    for name, run_config in (("render", config), ("finetune", replace(config, finetune=tune))):
        losses = train([labeled_store], tmp_path / name, run_config, progress=False)
        assert len(losses) == 2 and all(torch.isfinite(torch.tensor(losses))), (name, losses)
        assert (tmp_path / name / "checkpoint.pt").exists()


@pytest.mark.parametrize("mode", ["render", "finetune"])
def test_torchrun_two_processes_gloo(labeled_store, stub_bundles, tmp_path: Path, mode: str):
    """`torchrun --nproc-per-node 2` on CPU: ranks train on disjoint samples, stay in sync (checked at the
    end of train), rank 0 alone writes the checkpoint and the scalars, averaged over the ranks. Also with
    3D-label fine-tuning, whose loss leaves parameters unused."""
    import socket
    import subprocess
    import sys

    config = tmp_path / "train.json"
    config.write_text(
        '{"warmup": 1, "preview_every": 0, "data": {"width": 32, "height": 24, "min_pixels": 20}}'
    )
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    command = [
        sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-addr", "127.0.0.1",
        "--master-port", str(port), "-m", "liftgs.trainer.cli", "--store", str(labeled_store.root),
        "--out", str(tmp_path / "run"), "--config", str(config), "--steps", "2",
    ]  # fmt: skip
    if mode == "finetune":
        command += ["--finetune", "--clip", str(stub_bundles["clip"])]
    done = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.count("trained to step 2") == 1, "rank 0 reports"
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    assert state["world"] == 2 and len(state["generators"]) == 2
    if mode == "render":  # each rank took 2 of the epoch's many (chunk, frame) samples
        assert state["position"] == [0, 2]
    assert len((tmp_path / "run" / "scalars.csv").read_text().strip().splitlines()) == 3


def test_the_encoder_voxelises_at_the_stores_fusion_voxel_size(tmp_path: Path):
    """The voxel size has one owner, fusion: the trainer reads it from the points parts and refuses a mix."""
    from store_fixtures import write_labels, write_points

    from liftgs.schemas.store import Store, StoreError
    from liftgs.trainer.data.dataset import voxel_size

    a, b = Store.create(tmp_path / "a.zarr"), Store.create(tmp_path / "b.zarr")
    for store in (a, b):
        write_labels(store, "scene0000_00")
        write_points(store, "scene0000_00")
    assert voxel_size([a, b]) == 0.05
    with b.write_part("scene0001_00", "points") as writer:  # the same arrays, fused at 2 cm
        for name, values in write_points(Store.create(tmp_path / "c.zarr"), "x").items():
            writer.write(name, values)
        writer.commit({"voxel": 0.02})
    with pytest.raises(StoreError, match=r"mix fusion voxel sizes \(0.02 m: .*scene0001_00; 0.05 m"):
        voxel_size([a, b])
    with pytest.raises(StoreError, match="mix fusion voxel sizes"):
        train([a, b], tmp_path / "run", TrainConfig(steps=1, data=DATA), progress=False)
    assert voxel_size([Store.open(tmp_path / "c.zarr")]) == 0.05


def test_a_checkpoint_records_the_voxel_size_it_was_trained_at(trained_run):
    state = torch.load(trained_run / "checkpoint.pt", weights_only=True)
    assert state["voxel"] == 0.05
    from liftgs.inference.query import load_model

    model, _ = load_model(trained_run)
    assert model.config.encoder.voxel == 0.05
