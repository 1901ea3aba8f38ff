"""The LIFT-GS training objective for one sample: render the predicted masks (every decoder layer), RGB
and features into the target views, Hungarian-match predictions to the sampled segments on sampled pixels,
then mask BCE x15 + dice x6 + soft-token CE x2 per layer (deep supervision), L1 + SSIM x1, feature
InfoNCE x0.1 (paper appendix A.1). Every term can be switched off (weight 0), as in the paper's ablation.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from liftgs.trainer.data.batch import View
from liftgs.trainer.losses.feature import feature_infonce
from liftgs.trainer.losses.grounding import dice_loss, mask_bce, soft_token_loss
from liftgs.trainer.losses.matching import MatchWeights, hungarian_match, match_cost
from liftgs.trainer.losses.photometric import rgb_loss
from liftgs.trainer.model.gaussians import Gaussians
from liftgs.trainer.model.lift_gs import SampleOutput
from liftgs.trainer.render import render


@dataclass(frozen=True)
class LossWeights:
    mask_bce: float = 15.0
    dice: float = 6.0
    token: float = 2.0
    rgb: float = 1.0
    feature: float = 0.1
    no_match: float = 0.1  # weight of unmatched queries' no-match target in the token loss
    # fine-tuning: the no-match weight of an unmatched text-seeded slot, i.e. a category name absent from
    # the chunk (one yes/no answer per name, not one of DETR's many spare queries). 1.0 was measured
    # against 0.1 (README, "Benchmarks"): it did not make held-out rooms' absent names answer no-match
    # more than present ones and did not raise mAP, so the default stays DETR's weight
    text_no_match: float = 0.1
    match: MatchWeights = field(default_factory=MatchWeights)
    pixels: int = 4096  # pixels sampled per view for matching and the mask losses


def matched_terms(
    logits: torch.Tensor,
    targets: torch.Tensor,
    correspondence: torch.Tensor,
    tokens: torch.Tensor,
    weights: LossWeights,
    text_slots: int = 0,
    match_learnable: bool = False,
    text_no_match: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One decoder layer against its targets: Hungarian matching, then (mask BCE, dice, soft-token CE),
    unweighted. logits [m,P] mask logits at the P sampled pixels or points, targets [S,P] float,
    correspondence [m,T+1] logits, tokens [S] int64 token of each target. With text-seeded slots (the
    last `text_slots` rows, one per token) and one target per token, each target takes its token's slot
    instead of a Hungarian match: a mask then has to come from its text (trainer.model.decoder). With
    `match_learnable` the targets are also Hungarian-matched among the learnable rows (the paper's queries),
    which otherwise would only ever be pushed to no-match; mask terms are then the mean of both matchings'
    and the token loss covers both sets of matched rows. `text_no_match`: the no-match weight of unmatched
    text-seeded slots (default: `weights.no_match`, as for every other unmatched row)."""
    if len(targets) and text_slots and len(torch.unique(tokens)) == len(tokens):
        rows_t = (len(logits) - text_slots + tokens).to(logits.device)
        bce, dice = mask_bce(logits[rows_t], targets), dice_loss(logits[rows_t], targets)
        matched_tokens = tokens
        learnable = len(logits) - text_slots
        if match_learnable and learnable:
            cost = match_cost(logits[:learnable], targets, correspondence[:learnable], tokens, weights.match)
            rows, cols = (torch.from_numpy(i).to(logits.device) for i in hungarian_match(cost))
            bce = (bce + mask_bce(logits[rows], targets[cols])) / 2
            dice = (dice + dice_loss(logits[rows], targets[cols])) / 2
            rows_t, matched_tokens = torch.cat([rows_t, rows]), torch.cat([tokens, tokens[cols]])
    elif len(targets):
        rows, cols = hungarian_match(match_cost(logits, targets, correspondence, tokens, weights.match))
        rows_t, cols_t = torch.from_numpy(rows).to(logits.device), torch.from_numpy(cols).to(logits.device)
        bce, dice = mask_bce(logits[rows_t], targets[cols_t]), dice_loss(logits[rows_t], targets[cols_t])
        matched_tokens = tokens[cols_t]
    else:
        rows_t = matched_tokens = torch.zeros(0, dtype=torch.long, device=logits.device)
        bce = dice = logits.sum() * 0.0
    no_match: float | torch.Tensor = weights.no_match
    if text_slots and text_no_match is not None:
        no_match = torch.full((len(logits),), weights.no_match, device=logits.device)
        no_match[len(logits) - text_slots :] = text_no_match
    return bce, dice, soft_token_loss(correspondence, rows_t, matched_tokens, no_match)


def sample_loss(
    out: SampleOutput,
    views: list[View],
    bank: torch.Tensor,
    weights: LossWeights,
    generator: torch.Generator | None = None,
    backend: str = "auto",
) -> dict[str, torch.Tensor]:
    """Loss terms of one sample (each already weighted) and their sum under "total", in float32.

    bank [U,F]: the sampled segment features of the batch (feature-loss candidates)."""
    out = out.float()
    g = out.gaussians
    layers = out.predictions
    m = layers[0].masks.shape[0]
    mask_probs = torch.cat([p.masks.sigmoid().T for p in layers], dim=1)  # [N, L*m]
    values = torch.cat([mask_probs, g.rgb, g.features], dim=1)
    h, w = views[0].image.shape[:2]
    rendered = render(
        g.means,
        g.quats,
        g.scales,
        g.opacities,
        values,
        torch.stack([v.cam_to_world for v in views]).float(),
        torch.stack([v.K for v in views]).float(),
        w,
        h,
        backend=backend,
    ).values  # [V,H,W,C]
    n_mask = len(layers) * m
    terms: dict[str, torch.Tensor] = {}
    zero = rendered.sum() * 0.0
    bce_sum, dice_sum, token_sum = zero, zero, zero
    for v, view in enumerate(views):
        flat = rendered[v].reshape(h * w, -1)
        # pixels the sample's points can explain; the others carry no gradient, only a constant
        candidates = torch.nonzero(view.valid.reshape(-1).cpu()).squeeze(1)
        pix = candidates[torch.randperm(len(candidates), generator=generator)[: weights.pixels]]
        pix = pix.to(rendered.device)
        targets = view.masks.reshape(len(view.masks), -1)[:, pix].float()  # [S,P]
        for layer, pred in enumerate(layers):
            prob = flat[pix, layer * m : (layer + 1) * m].T.clamp(1e-6, 1 - 1e-6)  # [m,P]
            bce, dice, token = matched_terms(
                torch.logit(prob),
                targets,
                pred.correspondence,
                view.tokens,
                weights,
                pred.text_slots,
                match_learnable=True,
            )
            bce_sum, dice_sum, token_sum = bce_sum + bce, dice_sum + dice, token_sum + token
    n = len(views) * len(layers)
    terms["mask_bce"] = weights.mask_bce * bce_sum / n
    terms["dice"] = weights.dice * dice_sum / n
    terms["token"] = weights.token * token_sum / n
    if weights.rgb:
        terms["rgb"] = weights.rgb * rgb_loss(
            rendered[..., n_mask : n_mask + 3],
            torch.stack([v.image for v in views]),
            mask=torch.stack([v.valid for v in views]),
        )
    if weights.feature and len(bank):
        feats = rendered[..., n_mask + 3 :].reshape(-1, bank.shape[1])
        seg = torch.cat([v.pixel_segment.reshape(-1) for v in views])
        keep = (seg >= 0) & torch.cat([v.valid.reshape(-1) for v in views])
        terms["feature"] = weights.feature * feature_infonce(feats[keep], seg[keep], bank)
    terms["total"] = sum(terms.values())
    return terms


def average_terms(per_sample: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """The batch's loss terms: each term averaged over its samples."""
    return {k: sum(t[k] for t in per_sample) / len(per_sample) for k in per_sample[0]}


def render_view(g: Gaussians, values: torch.Tensor, view: View, backend: str = "auto") -> torch.Tensor:
    """values [P,C] of the Gaussians rendered from the view's pose and intrinsics -> [H,W,C]."""
    h, w = view.image.shape[:2]
    cam, K = view.cam_to_world[None].float(), view.K[None].float()
    return render(g.means, g.quats, g.scales, g.opacities, values, cam, K, w, h, backend=backend).values[0]


def matched_masks(out: SampleOutput, view: View, backend: str = "auto") -> tuple[torch.Tensor, torch.Tensor]:
    """The last layer's rendered mask probabilities [S,H,W] of the queries matched (on all pixels) to the
    view's segments, and the segments' masks [S,H,W]; for evaluating how well masks were learned."""
    pred = out.predictions[-1]
    h, w = view.image.shape[:2]
    probs = render_view(out.gaussians, pred.masks.sigmoid().T.contiguous(), view, backend)
    probs = probs.reshape(h * w, -1).T.clamp(1e-6, 1 - 1e-6)
    targets = view.masks.reshape(len(view.masks), -1).float()
    rows, cols = hungarian_match(match_cost(torch.logit(probs), targets, pred.correspondence, view.tokens))
    return probs[rows].reshape(-1, h, w), view.masks[cols]
