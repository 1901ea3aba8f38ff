"""Hungarian matching between predicted masks and target segments (MaskFormer/MDETR style).

Costs are computed on a shared set of sampled pixels: mask logits [m, P] for m predictions, binary targets
[K, P] for K segments, correspondence logits C [m, T+1] (the last column is the no-match token) and the
token of each target [K]. The matching cost is
    w_class * (-softmax(C)[i, token_k]) + w_bce * BCE(i, k) + w_dice * dice(i, k)
and scipy's linear_sum_assignment picks the assignment of minimum total cost.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment


@dataclass(frozen=True)
class MatchWeights:
    class_: float = 2.0
    bce: float = 5.0
    dice: float = 5.0


def pairwise_bce(logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """[m,P] logits, [K,P] {0,1} targets -> [m,K] mean binary cross-entropy over the P pixels."""
    pos = F.softplus(-logits)  # -log sigmoid(x)
    neg = F.softplus(logits)  # -log (1 - sigmoid(x))
    return (pos @ targets.T + neg @ (1 - targets).T) / logits.shape[1]


def pairwise_dice(logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """[m,P] logits, [K,P] targets -> [m,K] dice loss 1 - (2 p.t + 1) / (sum p + sum t + 1)."""
    p = logits.sigmoid()
    return 1 - (2 * p @ targets.T + 1) / (p.sum(1)[:, None] + targets.sum(1)[None, :] + 1)


def match_cost(
    logits: torch.Tensor,
    targets: torch.Tensor,
    corr_logits: torch.Tensor,
    target_tokens: torch.Tensor,
    weights: MatchWeights = MatchWeights(),
) -> torch.Tensor:
    """[m,K] matching cost (see module docstring)."""
    prob = corr_logits.softmax(-1)[:, target_tokens]  # [m,K]
    return (
        weights.class_ * -prob
        + weights.bce * pairwise_bce(logits, targets)
        + weights.dice * pairwise_dice(logits, targets)
    )


@torch.no_grad()
def hungarian_match(cost: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """[m,K] cost -> (prediction indices, target indices) of the minimum-cost assignment (min(m,K) pairs),
    sorted by target index."""
    rows, cols = linear_sum_assignment(cost.detach().cpu().double().numpy())
    order = np.argsort(cols)
    return rows[order].astype(np.int64), cols[order].astype(np.int64)
