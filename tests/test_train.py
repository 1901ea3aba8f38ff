"""The training loop on a stub-labeled synthetic store: the loss falls, resume continues exactly, a
non-finite loss stops with the step and scene named."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest
from click.testing import CliRunner

from trainer.data.dataset import DataConfig, StoreDataset, index_samples
from trainer.train import TrainConfig, TrainingDivergedError, train

DATA = DataConfig(width=32, height=24, min_pixels=20)


def test_samples_index_windows_and_split_by_rank(labeled_store):
    refs = index_samples([labeled_store])
    assert refs and all(r.chunk > 0 for r in refs)  # window chunks when the scene has them
    a = StoreDataset([labeled_store], DATA, rank=0, world=2)
    b = StoreDataset([labeled_store], DATA, rank=1, world=2)
    ia, ib = iter(a), iter(b)
    pos_a = [next(ia)[0] for _ in range(3)]
    pos_b = [next(ib)[0] for _ in range(3)]
    assert not set(pos_a) & set(pos_b), "ranks see disjoint samples"


def test_resume_continues_exactly(labeled_store, tmp_path: Path):
    config = TrainConfig(steps=4, checkpoint_every=2, warmup=2, lr=1e-3, data=DATA)
    straight = train([labeled_store], tmp_path / "a", config, progress=False)
    first = train([labeled_store], tmp_path / "b", replace(config, steps=2), progress=False)
    rest = train([labeled_store], tmp_path / "b", config, resume=True, progress=False)
    # Equal losses, step for step. Compared to 1e-5 rather than bit for bit: on a loaded machine even two
    # uninterrupted runs differ in the 7th digit (seen in CI: MKL/oneDNN thread scheduling under load).
    assert first + rest == pytest.approx(straight, rel=1e-5)
    assert len(first + rest) == len(straight) == 4
    rows = (tmp_path / "b" / "scalars.csv").read_text().strip().splitlines()
    assert rows[0].startswith("step,lr,") and len(rows) == 5


@pytest.mark.slow  # about 2 minutes on 2 cores
def test_loss_falls(labeled_store, tmp_path: Path):
    config = TrainConfig(steps=30, checkpoint_every=30, warmup=3, lr=1e-3, data=DATA)
    losses = train([labeled_store], tmp_path / "run", config, progress=False)
    assert sum(losses[-5:]) / 5 < 0.8 * sum(losses[:5]) / 5
    assert (tmp_path / "run" / "checkpoint.pt").exists()


def test_non_finite_loss_names_step_and_scene(labeled_store, tmp_path: Path, monkeypatch):
    import trainer.train as train_module

    real = train_module.sample_loss

    def poisoned(*args, **kwargs):
        terms = real(*args, **kwargs)
        terms["total"] = terms["total"] * float("nan")
        return terms

    monkeypatch.setattr(train_module, "sample_loss", poisoned)
    with pytest.raises(
        TrainingDivergedError, match=r"step 0 on scene synth0000_00.*last good checkpoint: none yet"
    ):
        train([labeled_store], tmp_path / "nan", TrainConfig(steps=2, data=DATA), progress=False)


def test_train_cli(labeled_store, tmp_path: Path):
    from trainer.cli import main as train_main

    config = tmp_path / "train.json"
    config.write_text('{"lr": 0.001, "warmup": 1, "data": {"width": 32, "height": 24, "min_pixels": 20}}')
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
    bad = tmp_path / "bad.json"
    bad.write_text('{"learning_rate": 1}')
    result = CliRunner().invoke(train_main, [*args[:-4], "--config", str(bad)])
    assert result.exit_code != 0 and "unknown settings ['learning_rate']" in result.output
