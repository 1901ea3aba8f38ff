"""Fine-tuning with 3D labels (paper sections 4.2-4.3): the same model, supervised directly on the Gaussian
centres (the points) instead of through rendering. The samples are `trainer.data.labeled`'s; the loss is
Hungarian matching on sampled points (class + BCE + dice costs), then mask BCE x15, dice x6, soft-token
CE x2 per decoder layer; a category name the chunk lacks has its text-seeded slot answer no-match with
weight `losses.text_no_match` (default DETR's 0.1, as every unmatched query).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from liftgs.schemas.store import Store
from liftgs.trainer.data.augment import AugmentConfig
from liftgs.trainer.data.labeled import FinetuneConfig, LabeledBatch, LabeledDataset, collate_labeled
from liftgs.trainer.model.lift_gs import SampleOutput
from liftgs.trainer.objective import LossWeights, matched_terms

__all__ = ["FinetuneConfig", "FinetuneTask", "point_loss"]


def point_loss(
    out: SampleOutput,
    targets: torch.Tensor,
    target_tokens: torch.Tensor,
    weights: LossWeights,
    generator: torch.Generator | None = None,
    match_learnable: bool = False,
) -> dict[str, torch.Tensor]:
    """3D mask BCE + dice + soft-token CE on the Gaussian centres, every decoder layer (deep supervision).
    targets [S,N] bool over the sample's points; target_tokens [S] int64. `match_learnable`: see
    objective.matched_terms (FinetuneConfig.match_learnable)."""
    out = out.float()
    n = out.predictions[0].masks.shape[1]
    pts = torch.randperm(n, generator=generator)[: weights.pixels].to(targets.device)
    t = targets[:, pts].float()
    bce_sum = dice_sum = token_sum = out.predictions[0].masks.sum() * 0.0
    for pred in out.predictions:
        bce, dice, token = matched_terms(
            pred.masks[:, pts],
            t,
            pred.correspondence,
            target_tokens,
            weights,
            pred.text_slots,
            match_learnable=match_learnable,
            text_no_match=weights.text_no_match,
        )
        bce_sum, dice_sum, token_sum = bce_sum + bce, dice_sum + dice, token_sum + token
    layers = len(out.predictions)
    terms = {
        "mask_bce": weights.mask_bce * bce_sum / layers,
        "dice": weights.dice * dice_sum / layers,
        "token": weights.token * token_sum / layers,
    }
    # The Gaussians' appearance is not supervised here; a zero-weighted term keeps every parameter in
    # the graph, which data-parallel training needs (it reduces the gradients of all of them).
    g = out.gaussians
    unused = sum(t.sum() for t in (g.means, g.quats, g.scales, g.opacities, g.rgb, g.features)) * 0.0
    terms["total"] = sum(terms.values()) + unused
    return terms


class FinetuneTask:
    """Fine-tuning as a training task (trainer.task.TrainingTask): labeled samples, their collation, the
    3D point loss; no previews (nothing is rendered)."""

    def __init__(self, stores: list[Store], config: FinetuneConfig, seed: int, augment: AugmentConfig | None):
        self.samples = LabeledDataset(stores, config, seed, augment)  # texts embedded once, here
        self.text_dim = self.samples.text_dim
        self.init = Path(config.init) if config.init else None
        self.match_learnable = config.match_learnable

    def dataset(self, rank: int, world: int, start: tuple[int, int]) -> LabeledDataset:
        return self.samples.split(rank, world, start)  # type: ignore[return-value]

    def collate(self, samples: list) -> LabeledBatch:
        return collate_labeled(samples)

    def sample_loss(
        self,
        out: SampleOutput,
        batch: LabeledBatch,
        index: int,
        weights: LossWeights,
        generator: torch.Generator,
    ) -> dict[str, torch.Tensor]:
        return point_loss(
            out, batch.targets[index], batch.target_tokens[index], weights, generator, self.match_learnable
        )

    def preview(self, outs: list[SampleOutput], batch: LabeledBatch) -> np.ndarray | None:
        return None
