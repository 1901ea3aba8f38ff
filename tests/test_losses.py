"""Losses: the matcher against brute force over permutations, each loss against hand-computed values,
SSIM against an independent (scipy) implementation."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch
from scipy.ndimage import gaussian_filter

from liftgs.trainer.losses.feature import feature_infonce
from liftgs.trainer.losses.grounding import dice_loss, mask_bce, soft_token_loss
from liftgs.trainer.losses.matching import (
    MatchWeights,
    hungarian_match,
    match_cost,
    pairwise_bce,
    pairwise_dice,
)
from liftgs.trainer.losses.photometric import rgb_loss, ssim

G = torch.Generator().manual_seed(0)


def test_pairwise_costs_against_per_pair_formulas():
    logits = torch.randn(4, 30, generator=G, dtype=torch.float64)
    targets = (torch.rand(3, 30, generator=G) > 0.5).double()
    bce, dice = pairwise_bce(logits, targets), pairwise_dice(logits, targets)
    for i, k in itertools.product(range(4), range(3)):
        p = torch.sigmoid(logits[i])
        ref_bce = -(targets[k] * torch.log(p) + (1 - targets[k]) * torch.log(1 - p)).mean()
        ref_dice = 1 - (2 * (p * targets[k]).sum() + 1) / (p.sum() + targets[k].sum() + 1)
        assert bce[i, k].item() == pytest.approx(ref_bce.item(), rel=1e-10)
        assert dice[i, k].item() == pytest.approx(ref_dice.item(), rel=1e-10)


@pytest.mark.parametrize(("m", "k"), [(5, 3), (4, 4), (6, 2)])
def test_hungarian_matches_brute_force(m, k):
    for trial in range(5):
        g = torch.Generator().manual_seed(trial)
        logits = torch.randn(m, 20, generator=g)
        targets = (torch.rand(k, 20, generator=g) > 0.6).float()
        corr = torch.randn(m, k + 1, generator=g)
        cost = match_cost(logits, targets, corr, torch.arange(k), MatchWeights())
        pred, tgt = hungarian_match(cost)
        best = min(
            itertools.permutations(range(m), k), key=lambda rows: sum(cost[r, c] for c, r in enumerate(rows))
        )
        assert list(tgt) == list(range(k))
        assert sum(cost[r, c] for r, c in zip(pred, tgt, strict=True)) == pytest.approx(
            float(sum(cost[r, c] for c, r in enumerate(best))), abs=1e-6
        )


def test_mask_losses_hand_values():
    logits = torch.tensor([[0.0, 2.0]])
    targets = torch.tensor([[1.0, 0.0]])
    # BCE: (log 2 + log(1 + e^2)) / 2
    assert mask_bce(logits, targets).item() == pytest.approx((math.log(2) + math.log(1 + math.e**2)) / 2)
    p = [0.5, 1 / (1 + math.exp(-2))]
    assert dice_loss(logits, targets).item() == pytest.approx(1 - (2 * 0.5 + 1) / (p[0] + p[1] + 1 + 1))
    empty = torch.zeros(0, 5)
    assert mask_bce(empty, empty).item() == 0 and dice_loss(empty, empty).item() == 0


def test_soft_token_loss_hand_value():
    corr = torch.tensor([[2.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 3.0, 0.0]])  # 2 tokens + no-match
    loss = soft_token_loss(corr, torch.tensor([2]), torch.tensor([1]), no_match_weight=0.1)
    lsm = torch.log_softmax(corr, -1)
    expected = -(0.1 * lsm[0, 2] + 0.1 * lsm[1, 2] + 1.0 * lsm[2, 1]) / 1.2
    assert loss.item() == pytest.approx(expected.item())
    per_row = soft_token_loss(corr, torch.tensor([2]), torch.tensor([1]), torch.tensor([0.1, 1.0, 0.5]))
    expected = -(0.1 * lsm[0, 2] + 1.0 * lsm[1, 2] + 1.0 * lsm[2, 1]) / 2.1  # a matched row weighs 1
    assert per_row.item() == pytest.approx(expected.item())


def _ssim_scipy(a: np.ndarray, b: np.ndarray) -> float:
    """Independent SSIM: scipy Gaussian filters (truncate so the window is 11x11), valid region only."""
    c1, c2 = 0.01**2, 0.03**2
    vals = []
    for v in range(a.shape[0]):
        for c in range(a.shape[3]):
            x, y = a[v, ..., c], b[v, ..., c]

            def f(t):
                return gaussian_filter(t, 1.5, truncate=5 / 1.5, mode="constant")[5:-5, 5:-5]

            mx, my = f(x), f(y)
            sxx, syy, sxy = f(x * x) - mx**2, f(y * y) - my**2, f(x * y) - mx * my
            vals.append(((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx**2 + my**2 + c1) * (sxx + syy + c2)))
    return float(np.mean(vals))


def test_ssim_against_an_independent_implementation():
    a = torch.rand(2, 24, 30, 3, generator=G, dtype=torch.float64)
    b = (a + 0.1 * torch.randn(2, 24, 30, 3, generator=G, dtype=torch.float64)).clamp(0, 1)
    assert ssim(a, b).item() == pytest.approx(_ssim_scipy(a.numpy(), b.numpy()), rel=1e-6)
    assert ssim(a, a).item() == pytest.approx(1.0)
    assert rgb_loss(a, a).item() == pytest.approx(0.0, abs=1e-12)


def test_feature_infonce_hand_value():
    rendered = torch.tensor([[1.0, 0.0], [0.0, 2.0]])
    bank = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    loss = feature_infonce(rendered, torch.tensor([0, 1]), bank)
    expected = (-math.log(math.e / (math.e + 1)) - math.log(math.e**2 / (1 + math.e**2))) / 2
    assert loss.item() == pytest.approx(expected)


def test_masked_ssim_is_the_ssim_of_the_windows_inside_the_mask():
    """Masking out a band of columns equals SSIM of the images cut to the rest (their valid windows)."""
    rng = np.random.default_rng(4)
    a = torch.from_numpy(rng.random((2, 24, 32, 3)))
    b = torch.from_numpy(rng.random((2, 24, 32, 3)))
    mask = torch.ones(2, 24, 32, dtype=torch.bool)
    mask[:, :, :9] = False
    assert ssim(a, b, mask=mask).item() == pytest.approx(ssim(a[:, :, 9:], b[:, :, 9:]).item(), rel=1e-12)
    assert ssim(a, b, mask=torch.ones_like(mask)).item() == pytest.approx(ssim(a, b).item(), rel=1e-12)


def test_text_seeded_slots_take_their_own_tokens_targets():
    """With text-seeded slots (the last rows, one per token) each target is matched to its token's slot,
    even where another slot would match it better; with repeated tokens matching is Hungarian again."""
    from liftgs.trainer.losses.grounding import dice_loss, mask_bce
    from liftgs.trainer.objective import LossWeights, matched_terms

    targets = torch.tensor([[1.0, 1, 0, 0], [0.0, 0, 1, 1]])
    perfect = 20 * (targets - 0.5)
    # rows 0-1: learnable slots that fit the targets perfectly; rows 2-3: the slots of tokens 0 and 1
    logits = torch.cat([perfect, torch.zeros(2, 4)])
    corr = torch.zeros(4, 3)
    tokens = torch.tensor([1, 0])  # target 0 is token 1's segment, target 1 token 0's
    bce, dice, _ = matched_terms(logits, targets, corr, tokens, LossWeights(), text_slots=2)
    seeded = logits[[3, 2]]
    assert bce == pytest.approx(float(mask_bce(seeded, targets))) and dice == pytest.approx(
        float(dice_loss(seeded, targets))
    )
    hungarian, _, _ = matched_terms(logits, targets, corr, torch.tensor([0, 0]), LossWeights(), text_slots=2)
    assert hungarian < 0.01  # repeated tokens: the perfect learnable slots are matched


def test_text_seeded_targets_are_also_matched_among_the_learnable_queries():
    """match_learnable: each target keeps its token's slot and is also Hungarian-matched among the learnable
    rows (checked against every assignment by brute force); the token loss then covers both sets of rows."""
    import itertools

    from liftgs.trainer.losses.grounding import dice_loss, mask_bce, soft_token_loss
    from liftgs.trainer.losses.matching import match_cost
    from liftgs.trainer.objective import LossWeights, matched_terms

    gen = torch.Generator().manual_seed(3)
    targets = (torch.rand(2, 12, generator=gen) > 0.5).float()
    logits = torch.randn(3 + 2, 12, generator=gen)  # 3 learnable rows, the slots of tokens 0 and 1
    corr = torch.randn(5, 3, generator=gen)
    tokens = torch.tensor([1, 0])
    w = LossWeights()
    bce, dice, token = matched_terms(logits, targets, corr, tokens, w, text_slots=2, match_learnable=True)
    cost = match_cost(logits[:3], targets, corr[:3], tokens, w.match)
    best = min(
        itertools.permutations(range(3), 2), key=lambda rows: sum(cost[r, c] for c, r in enumerate(rows))
    )
    rows = torch.tensor(best)
    seeded = logits[[4, 3]]
    assert float(bce) == pytest.approx(
        (float(mask_bce(seeded, targets)) + float(mask_bce(logits[rows], targets))) / 2
    )
    assert float(dice) == pytest.approx(
        (float(dice_loss(seeded, targets)) + float(dice_loss(logits[rows], targets))) / 2
    )
    expected = soft_token_loss(
        corr, torch.cat([torch.tensor([4, 3]), rows]), torch.cat([tokens, tokens]), w.no_match
    )
    assert float(token) == pytest.approx(float(expected))
    alone = matched_terms(logits, targets, corr, tokens, w, text_slots=2)
    assert float(alone[0]) == pytest.approx(float(mask_bce(seeded, targets)))  # off: the slots only


def test_unmatched_text_slots_take_their_own_no_match_weight():
    """Fine-tuning's absent category names: an unmatched text-seeded slot weighs text_no_match in the
    token loss, the learnable rows keep no_match; the hand-computed cross-entropy."""
    from liftgs.trainer.objective import LossWeights, matched_terms

    gen = torch.Generator().manual_seed(5)
    targets = (torch.rand(1, 10, generator=gen) > 0.5).float()
    logits = torch.randn(2 + 3, 10, generator=gen)  # 2 learnable rows, slots of tokens 0, 1, 2
    corr = torch.randn(5, 4, generator=gen)
    tokens = torch.tensor([1])  # tokens 0 and 2 are absent: their slots (rows 2 and 4) are unmatched
    _, _, token = matched_terms(logits, targets, corr, tokens, LossWeights(), text_slots=3, text_no_match=0.7)
    lsm = torch.log_softmax(corr, -1)
    weights = {0: 0.1, 1: 0.1, 2: 0.7, 3: 1.0, 4: 0.7}
    nll = {r: -lsm[r, 1 if r == 3 else 3] for r in weights}
    expected = sum(w * nll[r] for r, w in weights.items()) / sum(weights.values())
    assert float(token) == pytest.approx(float(expected))
    _, _, default = matched_terms(logits, targets, corr, tokens, LossWeights(), text_slots=3)
    plain = sum((1.0 if r == 3 else 0.1) * nll[r] for r in weights) / 1.4  # pretraining: no_match for all
    assert float(default) == pytest.approx(float(plain))
