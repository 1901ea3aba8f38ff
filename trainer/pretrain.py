"""Pretraining with render supervision (paper section 3.2) as a training task: samples of chunks and
target views from the stores (trainer.data.dataset), the rendered objective (trainer.objective), previews
of the first sample's first view."""

from __future__ import annotations

import numpy as np
import torch

from liftgs.schemas.store import Store
from liftgs.trainer.data.dataset import Batch, DataConfig, StoreDataset, collate
from liftgs.trainer.model.lift_gs import SampleOutput
from liftgs.trainer.objective import LossWeights, sample_loss
from liftgs.trainer.preview import preview_panel


class PretrainTask:
    """liftgs.trainer.task.TrainingTask for render-supervised pretraining on pseudo-labels."""

    init = None

    def __init__(self, stores: list[Store], config: DataConfig):
        if config.query_source != "clip_image":
            for store in stores:
                bare = [n for n in store.scenes() if not store.scene(n).has_captions]
                if bare:
                    raise ValueError(
                        f"data.query_source {config.query_source!r}: {store.root} has scenes labeled without "
                        f"captions ({', '.join(bare[:5])}{' ...' if len(bare) > 5 else ''}); label them "
                        "with liftgs-label --captioner"
                    )
        self.samples = StoreDataset(stores, config)  # the sample index, built once
        self.text_dim = int(self.samples.load(self.samples.refs[0], 0, 0).queries.shape[1])

    def dataset(self, rank: int, world: int, start: tuple[int, int]) -> StoreDataset:
        return self.samples.split(rank, world, start)  # type: ignore[return-value]

    def collate(self, samples: list) -> Batch:
        return collate(samples)

    def sample_loss(
        self, out: SampleOutput, batch: Batch, index: int, weights: LossWeights, generator: torch.Generator
    ) -> dict[str, torch.Tensor]:
        return sample_loss(out, batch.views[index], batch.bank, weights, generator)

    def preview(self, outs: list[SampleOutput], batch: Batch) -> np.ndarray | None:
        return preview_panel(outs[0], batch.views[0][0])
