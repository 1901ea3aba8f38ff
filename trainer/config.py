"""liftgs-train's settings: `TrainConfig` (loop, model, data, losses, fine-tuning) and reading it from a
JSON file of overrides. The defaults are the paper's (for GPUs: 76k steps at lr 1e-4); CPU_CONFIG
(trainer/configs/cpu.json) is what a CPU run should use: the small model with text-seeded queries,
lr 1e-3, 20 warmup steps, 64x48 renders."""

from __future__ import annotations

import json
from dataclasses import dataclass, field, fields, replace
from importlib import resources
from pathlib import Path

from liftgs.trainer.data.augment import AugmentConfig
from liftgs.trainer.data.dataset import DataConfig
from liftgs.trainer.data.labeled import FinetuneConfig
from liftgs.trainer.losses.matching import MatchWeights
from liftgs.trainer.objective import LossWeights


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 1000
    batch_size: int = 1  # samples per step and rank
    lr: float = 1e-4
    weight_decay: float = 1e-4
    warmup: int = 100
    grad_clip: float = 1.0
    checkpoint_every: int = 100
    preview_every: int = 100  # preview PNGs in RUN/previews every K steps (0 = never)
    num_workers: int = 0  # DataLoader worker processes
    device: str = "auto"  # "auto" (CUDA when available), "cpu", "cuda", "cuda:1", ...
    amp: bool = True  # bf16 autocast of the model's forward pass on CUDA (losses in float32)
    model: str = "small"  # "small" (CPU) or "paper"
    text_queries: bool = False  # text-seeded mask queries in the decoder (off: the paper's decoder)
    seed: int = 0
    data: DataConfig = field(default_factory=DataConfig)
    losses: LossWeights = field(default_factory=LossWeights)
    finetune: FinetuneConfig | None = None  # set: 3D-label fine-tuning (trainer.finetune), no rendering


def load_train_config(path: str | None) -> TrainConfig:
    """TrainConfig defaults, overridden by a JSON file ({"lr": ..., "data": {...}, "losses": {...}})."""
    config = TrainConfig()
    if path is None:
        return config
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: cannot read the config: {exc}") from None
    known = {f.name for f in fields(TrainConfig)}
    unknown = set(data) - known
    if unknown:
        raise ValueError(f"{path}: unknown settings {sorted(unknown)} (known: {sorted(known)})")
    try:
        if "data" in data:
            data["data"] = _data_config(data["data"])
        if "losses" in data:
            losses = dict(data["losses"])
            if "match" in losses:
                losses["match"] = MatchWeights(**losses["match"])
            data["losses"] = LossWeights(**losses)
        if data.get("finetune") is not None:
            tune = dict(data["finetune"])
            tune["refer"] = tuple(tune.get("refer", ()))
            data["finetune"] = FinetuneConfig(**tune)
        return replace(config, **data)
    except TypeError as exc:
        raise ValueError(f"{path}: {exc}") from None


def _data_config(settings: dict) -> DataConfig:
    settings = dict(settings)
    augment = settings.get("augment", {})
    if augment is not None:
        augment = dict(augment)
        if "scale" in augment:
            augment["scale"] = tuple(augment["scale"])
        settings["augment"] = AugmentConfig(**augment)
    return DataConfig(**settings)


CPU_CONFIG = resources.files("liftgs.trainer").joinpath("configs/cpu.json")


def cpu_train_config(**overrides: object) -> TrainConfig:
    """The recommended CPU settings (trainer/configs/cpu.json), then `overrides` (steps, data...)."""
    return replace(load_train_config(str(CPU_CONFIG)), **overrides)  # type: ignore[arg-type]
