"""The types a training step consumes, and how they move to a device: a target `View`, and `to_device` for
any batch dataclass (pretraining's `Batch`, fine-tuning's `LabeledBatch`)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, TypeVar

import torch

T = TypeVar("T")

HOST_FIELDS = ("offsets",)  # stay on the host: the model slices the batch's points with them


def _move(value: Any, device: torch.device) -> Any:
    if isinstance(value, torch.Tensor):
        return value.to(device)
    if isinstance(value, list):
        return [_move(v, device) for v in value]
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return to_device(value, device)
    return value  # sample references, names


def to_device(batch: T, device: torch.device) -> T:
    """A copy of the dataclass `batch` with every tensor (in lists and nested dataclasses too) on
    `device`, except the HOST_FIELDS."""
    moved = {
        f.name: getattr(batch, f.name) if f.name in HOST_FIELDS else _move(getattr(batch, f.name), device)
        for f in dataclasses.fields(batch)  # type: ignore[arg-type]
    }
    return dataclasses.replace(batch, **moved)  # type: ignore[type-var]


@dataclass
class View:
    """A target view: image [H,W,3] float 0-1, cam_to_world [4,4], K [3,3] at (W,H), segment masks [S,H,W]
    bool of the sampled segments, their query-token indices [S] int64, the per-pixel segment row into
    `bank` for the feature loss [H,W] int64 (-1 = none), and valid [H,W] bool: the pixels the sample's
    points can explain (some point projects there); the losses ignore the others."""

    image: torch.Tensor
    cam_to_world: torch.Tensor
    K: torch.Tensor
    masks: torch.Tensor
    tokens: torch.Tensor
    pixel_segment: torch.Tensor
    valid: torch.Tensor
