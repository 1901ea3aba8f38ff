"""The training objective end to end on one synthetic sample labeled by the stub bundles: a small model
overfits it, i.e. the matched queries' rendered masks reach IoU > 0.8 with their pseudo-label masks."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from liftgs.trainer.data.views import make_view, points_in_view
from liftgs.trainer.model.lift_gs import LiftGS, small_config
from liftgs.trainer.objective import LossWeights, matched_masks, sample_loss


def test_loss_terms_are_finite_and_switchable(labeled_store):
    scene = labeled_store.scene("synth0000_00")
    view, _, queries = make_view(
        scene.frame(0), scene.segments(0), 40, 30, min_pixels=30, rng=np.random.default_rng(0)
    )
    chunk = scene.chunk(0)
    keep = points_in_view(chunk.xyz, view)
    torch.manual_seed(0)
    model = LiftGS(small_config(queries.shape[1]))
    out = model(
        torch.from_numpy(chunk.xyz[keep]),
        torch.from_numpy(chunk.rgb[keep]),
        torch.tensor([0, len(keep)]),
        [queries],
    )[0]
    terms = sample_loss(out, [view], queries, LossWeights(pixels=600))
    assert set(terms) == {"mask_bce", "dice", "token", "rgb", "feature", "total"}
    assert all(torch.isfinite(v) for v in terms.values())
    off = sample_loss(out, [view], queries, LossWeights(pixels=600, rgb=0.0, feature=0.0))
    assert set(off) == {"mask_bce", "dice", "token", "total"}
    terms["total"].backward()
    assert all(p.grad is not None for p in model.decoder.parameters() if p.requires_grad)


def test_bf16_autocast_forward_trains(labeled_store):
    """The model's forward under bf16 autocast (what liftgs-train does on CUDA; CPU autocast runs the same
    casts) with the losses in float32: finite terms near the float32 ones and float32 gradients for every
    parameter. The torch sparse backend used to fail here (bf16 products added into float32 rows)."""
    scene = labeled_store.scene("synth0000_00")
    view, _, queries = make_view(
        scene.frame(0), scene.segments(0), 40, 30, min_pixels=30, rng=np.random.default_rng(0)
    )
    chunk = scene.chunk(0)
    keep = points_in_view(chunk.xyz, view)
    inputs = (
        torch.from_numpy(chunk.xyz[keep]),
        torch.from_numpy(chunk.rgb[keep]),
        torch.tensor([0, len(keep)]),
        [queries],
    )
    torch.manual_seed(0)
    model = LiftGS(small_config(queries.shape[1]))
    weights = LossWeights(pixels=600)
    reference = sample_loss(model(*inputs)[0], [view], queries, weights, torch.Generator().manual_seed(0))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(*inputs)[0]
    assert out.predictions[-1].masks.dtype == torch.bfloat16  # autocast did reach the decoder
    terms = sample_loss(out, [view], queries, weights, torch.Generator().manual_seed(0))
    assert all(torch.isfinite(v) for v in terms.values())
    assert abs(terms["total"].item() - reference["total"].item()) < 0.1 * reference["total"].item()
    terms["total"].backward()
    grads = [p.grad for p in model.parameters() if p.requires_grad]
    assert all(g is not None and g.dtype == torch.float32 and torch.isfinite(g).all() for g in grads)


@pytest.mark.slow  # about 3 minutes on 2 cores: `make test-slow`
def test_small_model_overfits_one_sample(labeled_store):
    scene = labeled_store.scene("synth0000_00")
    view, _, queries = make_view(
        scene.frame(0), scene.segments(0), 48, 36, min_pixels=40, rng=np.random.default_rng(0)
    )
    assert len(queries) >= 3
    chunk = scene.chunk(0)
    keep = points_in_view(chunk.xyz, view)
    xyz, rgb = torch.from_numpy(chunk.xyz[keep]), torch.from_numpy(chunk.rgb[keep])
    torch.manual_seed(0)
    model = LiftGS(small_config(queries.shape[1]))
    optimiser = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=1e-4)
    weights = LossWeights(pixels=48 * 36)
    generator = torch.Generator().manual_seed(0)
    offsets = torch.tensor([0, len(xyz)])
    first = None
    for _ in range(150):
        terms = sample_loss(model(xyz, rgb, offsets, [queries])[0], [view], queries, weights, generator)
        first = first if first is not None else terms["total"].item()
        optimiser.zero_grad()
        terms["total"].backward()
        optimiser.step()
    model.eval()
    with torch.no_grad():
        probs, targets = matched_masks(model(xyz, rgb, offsets, [queries])[0], view)
    iou = ((probs > 0.5) & targets).sum((1, 2)).float() / ((probs > 0.5) | targets).sum((1, 2)).float()
    assert terms["total"].item() < 0.3 * first
    assert torch.all(iou > 0.8), iou


def test_coverage_marks_the_pixels_the_points_reach():
    from liftgs.trainer.data.views import coverage

    K = np.array([[20.0, 0, 15.5], [0, 20.0, 11.5], [0, 0, 1]])
    # three points 2 m ahead: at the principal point, 10 px right, and one behind the camera
    xyz = np.array([[0.0, 0, 2], [1.0, 0, 2], [0.0, 0, -2]])
    hit = coverage(xyz, np.eye(4), K, 32, 24, grow=0)
    assert hit.sum() == 2 and hit[12, 16] and hit[12, 26]  # rint(15.5) = 16, 15.5 + 10 = 25.5 -> 26
    grown = coverage(xyz, np.eye(4), K, 32, 24, grow=1)
    assert grown.sum() == 18 and grown[11:14, 15:18].all()


def test_pixels_the_chunk_cannot_explain_are_ignored(labeled_store):
    """Targets where no point of the sample projects carry no gradient: changing them changes no loss."""
    from dataclasses import replace

    scene = labeled_store.scene("synth0000_00")
    chunk = scene.chunk(0)
    view, _, queries = make_view(
        scene.frame(0),
        scene.segments(0),
        40,
        30,
        min_pixels=30,
        rng=np.random.default_rng(0),
        points=chunk.xyz,
    )
    assert view.valid.all()  # the whole-scene cloud explains every pixel of its own frame
    half = view.valid.clone()
    half[:, :20] = False
    view = replace(view, valid=half)
    changed = replace(
        view,
        image=torch.where(half[..., None], view.image, 1.0 - view.image),
        masks=torch.where(half[None], view.masks, ~view.masks),
        pixel_segment=torch.where(half, view.pixel_segment, -1),
    )
    torch.manual_seed(0)
    model = LiftGS(small_config(queries.shape[1]))
    out = model(
        torch.from_numpy(chunk.xyz), torch.from_numpy(chunk.rgb), torch.tensor([0, len(chunk.xyz)]), [queries]
    )[0]
    weights = LossWeights(pixels=300)
    a = sample_loss(out, [view], queries, weights, torch.Generator().manual_seed(1))
    b = sample_loss(out, [changed], queries, weights, torch.Generator().manual_seed(1))
    for key in a:
        assert torch.equal(a[key], b[key]), key
