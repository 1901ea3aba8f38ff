"""What the training loop needs of a task (pretraining with render supervision, fine-tuning with 3D
labels): its samples, their collation, one sample's loss and an optional preview. The loop
(trainer.train) knows nothing else of either task; a new task is a new class with these members."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from liftgs.trainer.data.stream import SeededStream
from liftgs.trainer.model.lift_gs import SampleOutput, mixed_precision
from liftgs.trainer.objective import LossWeights, average_terms


class TrainingTask(Protocol):
    text_dim: int  # size of the text tokens the model is built for
    init: Path | None  # weights to start from (a run folder or checkpoint), or None

    def dataset(self, rank: int, world: int, start: tuple[int, int]) -> SeededStream:
        """This rank's endless, seeded, resumable stream of (position, sample)."""
        ...

    def collate(self, samples: list) -> Any:
        """Samples -> one batch with xyz, rgb, offsets, queries, refs and `.to(device)`."""
        ...

    def sample_loss(
        self, out: SampleOutput, batch: Any, index: int, weights: LossWeights, generator: torch.Generator
    ) -> dict[str, torch.Tensor]:
        """The loss terms (float32, weighted) of the batch's `index`-th sample, their sum under "total"."""
        ...

    def preview(self, outs: list[SampleOutput], batch: Any) -> np.ndarray | None:
        """A preview picture [H,W,3] uint8 of the batch, or None."""
        ...


def batch_loss(
    model: torch.nn.Module,
    batch: Any,
    task: TrainingTask,
    weights: LossWeights,
    generator: torch.Generator,
    amp: bool = False,
) -> tuple[dict[str, torch.Tensor], list[SampleOutput]]:
    """Forward pass (bf16 autocast when amp, on CUDA) and the task's loss terms averaged over the batch's
    samples (float32), with the model's outputs."""
    with mixed_precision(batch.xyz.device, amp):
        outs = model(batch.xyz, batch.rgb, batch.offsets, batch.queries)
    per_sample = [task.sample_loss(out, batch, i, weights, generator) for i, out in enumerate(outs)]
    return average_terms(per_sample), outs
