"""The LIFT-GS network: shapes, deep supervision, masked attention, Gaussian bounds, equivariance."""

from __future__ import annotations

import pytest
import torch

from liftgs.trainer.model.decoder import SMALL_DECODER, GroundingDecoder
from liftgs.trainer.model.encoder import SMALL_ENCODER, SpUNet, voxelize_points
from liftgs.trainer.model.lift_gs import LiftGS, small_config


def _clouds(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    xyz = [torch.rand(400, 3, generator=g) * torch.tensor([2.0, 2.0, 1.0]), torch.rand(250, 3, generator=g)]
    rgb = [torch.randint(0, 255, (len(p), 3), generator=g, dtype=torch.uint8) for p in xyz]
    offsets = torch.tensor([0, 400, 650])
    return torch.cat(xyz), torch.cat(rgb), offsets


def test_forward_shapes_and_deep_supervision():
    torch.manual_seed(0)
    model = LiftGS(small_config(text_dim=64)).eval()
    xyz, rgb, offsets = _clouds()
    texts = [torch.randn(3, 64), torch.randn(5, 64)]
    outs = model(xyz, rgb, offsets, texts)
    assert len(outs) == 2
    for out, n, t in zip(outs, (400, 250), (3, 5), strict=True):
        g = out.gaussians
        assert g.means.shape == (n, 3) and g.quats.shape == (n, 4) and g.features.shape == (n, 64)
        torch.testing.assert_close(g.quats.norm(dim=1), torch.ones(n))
        assert torch.all(g.scales >= 0.005) and torch.all(g.scales <= 0.15)
        assert torch.all((g.opacities > 0) & (g.opacities < 1)) and g.opacities.mean() < 0.3
        assert len(out.predictions) == SMALL_DECODER.layers + 1
        for p in out.predictions:
            assert p.masks.shape == (SMALL_DECODER.queries, n) and p.correspondence.shape == (16, t + 1)
    offsets_moved = (outs[0].gaussians.means - xyz[:400]).abs().max()
    assert offsets_moved <= 0.05 + 1e-6


def test_encoder_output_per_site_and_voxel_pooling():
    xyz = torch.tensor([[0.01, 0.01, 0.01], [0.02, 0.03, 0.04], [0.3, 0.0, 0.0]])
    rgb = torch.tensor([[255, 0, 0], [0, 0, 255], [0, 255, 0]], dtype=torch.uint8)
    sites, point_to_site = voxelize_points(xyz, rgb, torch.zeros(3, dtype=torch.long), 0.05)
    assert len(sites.coords) == 2 and point_to_site[0] == point_to_site[1] != point_to_site[2]
    torch.testing.assert_close(sites.features[point_to_site[0], :3], torch.tensor([0.0, -0.5, 0.0]))
    net = SpUNet(SMALL_ENCODER).eval()
    assert net(sites).features.shape == (2, SMALL_ENCODER.out_channels)


def test_point_permutation_permutes_masks():
    torch.manual_seed(1)
    model = LiftGS(small_config()).eval()
    xyz, rgb, _ = _clouds(2)
    xyz, rgb = xyz[:400], rgb[:400]
    perm = torch.randperm(400)
    text = [torch.randn(2, 64)]
    a = model(xyz, rgb, torch.tensor([0, 400]), text)[0]
    b = model(xyz[perm], rgb[perm], torch.tensor([0, 400]), text)[0]
    torch.testing.assert_close(
        b.predictions[-1].masks, a.predictions[-1].masks[:, perm], rtol=1e-4, atol=1e-4
    )
    torch.testing.assert_close(
        b.predictions[-1].correspondence, a.predictions[-1].correspondence, rtol=1e-4, atol=1e-4
    )


def test_masked_cross_attention_ignores_blocked_gaussians():
    from liftgs.trainer.model.decoder import _Layer

    torch.manual_seed(2)
    layer = _Layer(SMALL_DECODER).eval()
    seq = torch.randn(6, SMALL_DECODER.width)
    memory = torch.randn(40, SMALL_DECODER.width)
    blocked = torch.zeros(6, 40, dtype=torch.bool)
    blocked[:, 10:25] = True  # every row blocked from Gaussians 10..24
    changed = memory.clone()
    changed[10:25] += 3.0
    torch.testing.assert_close(layer(seq, changed, blocked), layer(seq, memory, blocked))
    assert not torch.allclose(layer(seq, changed, None), layer(seq, memory, None))


def test_decoder_masks_come_from_the_previous_layer():
    torch.manual_seed(3)
    dec = GroundingDecoder(8, SMALL_DECODER).eval()
    feats = torch.randn(30, 8)
    outs = dec(feats, torch.randn(2, 64))
    with pytest.raises(ValueError, match="at least one Gaussian"):  # not attention over nothing
        dec(feats[:0], torch.randn(2, 64))
    assert all(torch.isfinite(p.masks).all() and torch.isfinite(p.correspondence).all() for p in outs)
    assert (outs[0].correspondence.abs().max() * SMALL_DECODER.temperature) <= 1.0 + 1e-5  # cosine / tau


def test_text_seeded_queries_make_masks_depend_on_the_text():
    """With text_queries each text token seeds one more mask query; that slot's mask follows its text."""
    from dataclasses import replace

    torch.manual_seed(0)
    features = torch.randn(200, 32)
    text, other = torch.randn(3, 64), torch.randn(3, 64)
    plain = GroundingDecoder(32, SMALL_DECODER)
    seeded = GroundingDecoder(32, replace(SMALL_DECODER, text_queries=True))
    assert plain(features, text)[-1].masks.shape == (16, 200)
    out = seeded(features, text)
    assert out[-1].masks.shape == (16 + 3, 200) and out[-1].correspondence.shape == (19, 4)
    again = seeded(features, other)[-1].masks
    # the text-seeded slots' masks change with their text far more than the learnable slots' masks do
    seeded_change = (out[-1].masks[16:] - again[16:]).abs().mean()
    learnable_change = (out[-1].masks[:16] - again[:16]).abs().mean()
    assert seeded_change > 3 * learnable_change
    assert set(seeded.state_dict()) - set(plain.state_dict()) == {
        "text_seed.weight",
        "text_seed.bias",
        "seed_embed",
    }
