"""Feature InfoNCE (paper eq. for L_feat): each rendered pixel feature against the unique segment features
of the batch; the pixel's own segment feature is the positive."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def feature_infonce(
    rendered: torch.Tensor, positive: torch.Tensor, bank: torch.Tensor, temperature: float = 1.0
) -> torch.Tensor:
    """rendered [P,F] pixel features, positive [P] int64 row of each pixel's segment in bank [U,F] (the
    unique segment features of the batch) -> mean over pixels of -log softmax(f . bank / tau)[positive].
    The paper uses plain dot products (tau = 1); features are not normalised here."""
    if len(rendered) == 0:
        return rendered.sum()
    logits = rendered @ bank.T / temperature
    return F.cross_entropy(logits, positive)
