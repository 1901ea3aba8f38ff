"""Run folders' checkpoints: build the model a checkpoint describes, save atomically, load.

A checkpoint (RUN/checkpoint.pt) holds the model, optimiser and scheduler states, RNG states, the data
position, the training config as plain values (`dataclasses.asdict`), the text embedding size and the
voxel size the encoder was trained at.
"""

from __future__ import annotations

import os
import pickle
import shutil
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch

from liftgs.schemas.voxel import FUSION_VOXEL
from liftgs.trainer.model.decoder import DecoderConfig
from liftgs.trainer.model.lift_gs import LiftGS, ModelConfig, small_config

CHECKPOINT = "checkpoint.pt"
DEFAULT_VOXEL = FUSION_VOXEL  # metres; checkpoints written before the voxel size was recorded used it


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names the file."""


def build_model(name: str, text_dim: int, voxel: float = DEFAULT_VOXEL, text_queries: bool = False) -> LiftGS:
    """A fresh model: "small" (CPU) or "paper" (appendix A.1), for `text_dim`-dim text tokens, encoding
    points at `voxel` metres (the store's fusion voxel size); `text_queries` adds the decoder's
    text-seeded mask queries (trainer.model.decoder)."""
    if name == "small":
        config = small_config(text_dim)
    elif name == "paper":
        config = ModelConfig(decoder=DecoderConfig(text_dim=text_dim), feature_dim=text_dim)
    else:
        raise ValueError(f"unknown model {name!r}; expected 'small' or 'paper'")
    encoder = replace(config.encoder, voxel=voxel)
    decoder = replace(config.decoder, text_queries=text_queries)
    return LiftGS(replace(config, encoder=encoder, decoder=decoder))


def checkpoint_path(run: Path) -> Path:
    """RUN/checkpoint.pt for a run folder, or the path itself for a checkpoint file."""
    run = Path(run)
    return run / CHECKPOINT if run.is_dir() else run


def save_atomic(path: Path, state: dict[str, Any]) -> None:
    """Write `state` to `path` through a temporary sibling and a rename: a kill never leaves half a file,
    and a failed write (a full disk) removes its temporary and leaves the previous checkpoint as it was."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        torch.save(state, tmp)
        os.replace(tmp, path)
    except (OSError, RuntimeError) as exc:  # a full disk is a RuntimeError from torch's zip writer
        tmp.unlink(missing_ok=True)
        if isinstance(exc, RuntimeError) and not _write_failure(exc):
            raise
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        try:
            free = f"{shutil.disk_usage(path.parent).free / 2**20:.1f} MiB free there"
        except OSError:
            free = "free space unknown"
        raise CheckpointError(
            f"{path}: writing the checkpoint failed ({first}; {free}); the previous checkpoint, if any, "
            f"is intact and no temporary is left: free space on {path.parent} and rerun with --resume"
        ) from None


def _write_failure(exc: RuntimeError) -> bool:
    """Whether torch.save's RuntimeError is a failed write (its zip writer's "file write failed" /
    "enforce fail at inline_container.cc", raised for ENOSPC and EDQUOT) rather than a bug."""
    text = str(exc)
    return "inline_container" in text or "write failed" in text or "No space left" in text


def remove_stale_temporaries(run: Path) -> None:
    """Delete the temporaries a killed save left in a run folder (only names save_atomic makes)."""
    for tmp in Path(run).glob(f".{CHECKPOINT}.*.tmp"):
        if tmp.is_file() and not tmp.is_symlink():
            tmp.unlink()


MODEL_KEYS = ("model", "config", "text_dim", "step")  # what a checkpoint needs to answer queries
RESUME_KEYS = (*MODEL_KEYS, "optimiser", "scheduler", "torch_rng", "generators", "position", "world")


@dataclass(frozen=True)
class CheckpointMeta:
    """What a checkpoint says of its model: the training config as plain values (`dataclasses.asdict` of
    TrainConfig), the step it was saved at, the text embedding size and the fusion voxel size (metres)
    the encoder was trained at. `CheckpointMeta.of` is the one reader."""

    config: dict[str, Any]
    step: int
    text_dim: int
    voxel: float

    @classmethod
    def of(cls, state: dict[str, Any]) -> CheckpointMeta:
        """A state load_state returned (MODEL_KEYS present); checkpoints older than the voxel record used
        DEFAULT_VOXEL."""
        voxel = float(state.get("voxel", DEFAULT_VOXEL))
        return cls(dict(state["config"]), int(state["step"]), int(state["text_dim"]), voxel)


@dataclass(frozen=True)
class TrainingPosition:
    """What resuming needs beside the weights: optimiser and scheduler states, torch's RNG state, every
    rank's pixel-sampling generator state, the data position (epoch, sample) and the world size saved
    at. `TrainingPosition.of` is the one reader."""

    optimiser: dict[str, Any]
    scheduler: dict[str, Any]
    torch_rng: torch.Tensor
    generators: list[Any]
    position: tuple[int, int]
    world: int

    @classmethod
    def of(cls, state: dict[str, Any]) -> TrainingPosition:
        """A state load_state returned with RESUME_KEYS (checkpoints before multi-GPU resume: world 1)."""
        position = tuple(int(p) for p in state["position"])
        return cls(
            state["optimiser"],
            state["scheduler"],
            state["torch_rng"],
            list(state["generators"]),
            (position[0], position[1]),
            int(state.get("world", 1)),
        )


def checkpoint_state(
    weights: dict[str, Any], meta: CheckpointMeta, resume: TrainingPosition
) -> dict[str, Any]:
    """The one writer of a checkpoint's contents (plain values and tensors only: it loads with
    weights_only=True): the model's state_dict `weights`, its metadata and the training position."""
    return {
        "model": weights,
        "optimiser": resume.optimiser,
        "scheduler": resume.scheduler,
        "torch_rng": resume.torch_rng,
        "generators": resume.generators,
        "step": meta.step,
        "position": list(resume.position),
        "world": resume.world,
        "config": meta.config,
        "text_dim": meta.text_dim,
        "voxel": meta.voxel,
    }


def load_state(
    path: Path, device: str | torch.device = "cpu", required: tuple[str, ...] = MODEL_KEYS
) -> dict[str, Any]:
    """The checkpoint's contents, tensors mapped to `device`.

    Checkpoints are shared between people, so they are untrusted files: they load with
    `weights_only=True` (tensors and plain values only; a pickle that would build any other object, and
    so could run code, is refused before it has any effect). A truncated, empty or foreign file, or one
    without the `required` keys, is a CheckpointError naming the file."""
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except pickle.UnpicklingError as exc:
        raise CheckpointError(
            f"{path}: refused: it holds Python objects other than tensors and plain values, which could "
            f"run code when loaded; a liftgs checkpoint never does (torch: {str(exc).splitlines()[0]})"
        ) from None
    except Exception as exc:  # torch raises EOFError, RuntimeError, ValueError... for damaged files
        raise CheckpointError(
            f"{path}: not a readable checkpoint (empty, truncated or not written by torch.save): "
            f"{type(exc).__name__}: {exc}"
        ) from None
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: not a liftgs-train checkpoint (a {type(state).__name__}, not a dict)")
    missing = [k for k in required if k not in state]
    if missing or not isinstance(state.get("config"), dict) or "model" not in state["config"]:
        raise CheckpointError(
            f"{path}: not a liftgs-train checkpoint: missing {missing or ['config.model']} "
            f"(found keys {sorted(state)})"
        )
    return state


def load_weights(model: LiftGS, state: dict[str, Any], path: Path) -> None:
    """The checkpoint's weights into `model`; weights of another shape are a CheckpointError."""
    try:
        model.load_state_dict(state["model"])
    except (RuntimeError, TypeError, AttributeError) as exc:
        first = str(exc).splitlines()[0]
        raise CheckpointError(f"{path}: its weights do not fit the model ({first})") from None


def model_from_state(state: dict[str, Any], path: Path) -> LiftGS:
    """The model a checkpoint (read from `path`) describes, with its weights."""
    meta = CheckpointMeta.of(state)
    try:
        model = build_model(
            meta.config["model"], meta.text_dim, meta.voxel, bool(meta.config.get("text_queries", False))
        )
    except (ValueError, TypeError) as exc:
        raise CheckpointError(f"{path}: {exc}") from None
    load_weights(model, state, path)
    return model


def init_weights(model: LiftGS, source: Path, text_dim: int, voxel: float) -> None:
    """Start fine-tuning from a run's weights (not its optimiser or position)."""
    path = checkpoint_path(source)
    if not path.is_file():
        raise ValueError(
            f"{path}: no checkpoint to initialise from (--init expects a liftgs-train run folder)"
        )
    state = load_state(path)
    meta = CheckpointMeta.of(state)
    if meta.text_dim != text_dim:
        raise ValueError(
            f"{path}: trained with {meta.text_dim}-dim text embeddings, the fine-tuning CLIP bundle "
            f"gives {text_dim}"
        )
    if meta.voxel != voxel:
        raise ValueError(
            f"{path}: trained on clouds fused at {meta.voxel} m voxels, the fine-tuning stores are fused "
            f"at {voxel} m"
        )
    load_weights(model, state, path)
