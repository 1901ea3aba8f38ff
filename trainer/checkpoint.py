"""Run folders' checkpoints: build the model a checkpoint describes, save atomically, load.

A checkpoint (RUN/checkpoint.pt) holds the model, optimiser and scheduler states, RNG states, the data
position, the training config as plain values (`dataclasses.asdict`), the text embedding size and the
voxel size the encoder was trained at.
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

from trainer.model.decoder import DecoderConfig
from trainer.model.lift_gs import LiftGS, ModelConfig, small_config

CHECKPOINT = "checkpoint.pt"
DEFAULT_VOXEL = 0.05  # metres; checkpoints written before the voxel size was recorded used it


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names the file."""


def build_model(name: str, text_dim: int, voxel: float = DEFAULT_VOXEL) -> LiftGS:
    """A fresh model: "small" (CPU) or "paper" (appendix A.1), for `text_dim`-dim text tokens, encoding
    points at `voxel` metres (the store's fusion voxel size)."""
    if name == "small":
        config = small_config(text_dim)
    elif name == "paper":
        config = ModelConfig(decoder=DecoderConfig(text_dim=text_dim), feature_dim=text_dim)
    else:
        raise ValueError(f"unknown model {name!r}; expected 'small' or 'paper'")
    return LiftGS(replace(config, encoder=replace(config.encoder, voxel=voxel)))


def checkpoint_path(run: Path) -> Path:
    """RUN/checkpoint.pt for a run folder, or the path itself for a checkpoint file."""
    run = Path(run)
    return run / CHECKPOINT if run.is_dir() else run


def save_atomic(path: Path, state: dict[str, Any]) -> None:
    """Write `state` to `path` through a temporary sibling and a rename: a kill never leaves half a file."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_state(path: Path, device: str | torch.device = "cpu") -> dict[str, Any]:
    """The checkpoint's contents, tensors mapped to `device`."""
    return torch.load(path, map_location=device, weights_only=False)


def model_from_state(state: dict[str, Any]) -> LiftGS:
    """The model a checkpoint describes, with its weights."""
    model = build_model(state["config"]["model"], state["text_dim"], state.get("voxel", DEFAULT_VOXEL))
    model.load_state_dict(state["model"])
    return model


def init_weights(model: LiftGS, source: Path, text_dim: int, voxel: float) -> None:
    """Start fine-tuning from a run's weights (not its optimiser or position)."""
    path = checkpoint_path(source)
    if not path.is_file():
        raise ValueError(
            f"{path}: no checkpoint to initialise from (--init expects a liftgs-train run folder)"
        )
    state = load_state(path)
    if state.get("text_dim") != text_dim:
        raise ValueError(
            f"{path}: trained with {state.get('text_dim')}-dim text embeddings, the fine-tuning CLIP bundle "
            f"gives {text_dim}"
        )
    if state.get("voxel", DEFAULT_VOXEL) != voxel:
        raise ValueError(
            f"{path}: trained on clouds fused at {state.get('voxel', DEFAULT_VOXEL)} m voxels, the "
            f"fine-tuning stores are fused at {voxel} m"
        )
    model.load_state_dict(state["model"])
