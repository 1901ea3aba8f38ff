"""Grounding losses on matched pairs: mask BCE, dice, and the soft-token cross-entropy over the
correspondence matrix with a no-match token (MDETR)."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def mask_bce(logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """[n,P] logits of matched predictions, [n,P] targets -> mean BCE over pairs and pixels (0 if n = 0)."""
    if logits.numel() == 0:
        return logits.sum()
    return F.binary_cross_entropy_with_logits(logits, targets)


def dice_loss(logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """[n,P], [n,P] -> mean over pairs of 1 - (2 p.t + 1) / (sum p + sum t + 1) (0 if n = 0)."""
    if logits.numel() == 0:
        return logits.sum()
    p = logits.sigmoid()
    return (1 - (2 * (p * targets).sum(1) + 1) / (p.sum(1) + targets.sum(1) + 1)).mean()


def soft_token_loss(
    corr_logits: torch.Tensor,
    matched_pred: torch.Tensor,
    matched_token: torch.Tensor,
    no_match_weight: float | torch.Tensor = 0.1,
) -> torch.Tensor:
    """Cross-entropy of every prediction's token distribution: matched prediction i targets its segment's
    token, every other prediction targets the no-match token (the last column) with weight
    `no_match_weight` (DETR's eos_coef; a float, or [m] per prediction). corr_logits [m, T+1];
    matched_pred, matched_token [n] int64. Normalised by the total weight."""
    m, t1 = corr_logits.shape
    target = torch.full((m,), t1 - 1, dtype=torch.long, device=corr_logits.device)
    target[matched_pred] = matched_token
    weight = torch.empty(m, dtype=corr_logits.dtype, device=corr_logits.device)
    weight[:] = no_match_weight
    weight[matched_pred] = 1.0
    nll = -F.log_softmax(corr_logits, dim=-1).gather(1, target[:, None])[:, 0]
    return (weight * nll).sum() / weight.sum()
