"""`--device` names -> torch devices, with a clear error where the device is not there."""

from __future__ import annotations

import torch


class DeviceError(ValueError):
    """A --device that names no device of this machine."""


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """A --device value -> the device: auto (this process's GPU when CUDA is available, else the CPU),
    cpu, cuda (this process's GPU, cuda:<local_rank>) or cuda:N. A CUDA device this machine does not have
    is a DeviceError naming --device cpu."""
    if name == "auto":
        name = f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu"
    elif name == "cuda":  # an index, as torch.cuda.set_device needs
        name = f"cuda:{local_rank}"
    try:
        device = torch.device(name)
    except RuntimeError:
        raise DeviceError(f"device {name!r}: expected auto, cpu, cuda or cuda:N") from None
    if device.type == "cuda" and (not torch.cuda.is_available() or device.index >= torch.cuda.device_count()):
        raise DeviceError(
            f"device {name!r}: {torch.cuda.device_count()} CUDA device(s) visible (torch "
            f"{torch.__version__}, built for CUDA {torch.version.cuda or 'none'}); use --device cpu"
        )
    return device


def synchronize(device: torch.device) -> None:
    """Wait for the device's queued work (for timings); nothing on the CPU."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
