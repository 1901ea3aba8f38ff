"""GPU checks (CUDA only; `make test-gpu`): the gsplat backend against the torch backend, and the torch
sparse convs against spconv on CUDA. Record what they print in benchmarks/RESULTS.md when run."""

from __future__ import annotations

import pytest
import torch

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA"),
]


def _scene(n: int, c: int):
    g = torch.Generator().manual_seed(0)
    means = torch.randn(n, 3, generator=g) * 0.6 + torch.tensor([0.0, 0.0, 3.0])
    quats = torch.randn(n, 4, generator=g)
    scales = torch.rand(n, 3, generator=g) * 0.05 + 0.01
    opac = torch.rand(n, generator=g) * 0.9
    values = torch.rand(n, c, generator=g)
    return [t.cuda().requires_grad_(True) for t in (means, quats, scales, opac, values)]


@pytest.mark.parametrize("channels", [3, 64])
def test_gsplat_matches_torch_backend(channels):
    pytest.importorskip("gsplat")
    from trainer.render import render

    params = _scene(2000, channels)
    c2w = torch.eye(4).repeat(2, 1, 1).cuda()
    c2w[1, 0, 3] = 0.2
    K = torch.tensor([[70.0, 0, 31.5], [0, 70.0, 31.5], [0, 0, 1]]).repeat(2, 1, 1).cuda()
    outs, grads = [], []
    for backend in ("torch", "gsplat"):
        out = render(*params, c2w, K, 64, 64, backend=backend)
        loss = out.values.square().sum() + out.alpha.sum()
        grads.append(torch.autograd.grad(loss, params))
        outs.append(out)
    for name in ("values", "alpha", "depth"):
        a, b = getattr(outs[0], name), getattr(outs[1], name)
        assert (a - b).abs().max() / b.abs().max() < 1e-3, name
    for a, b in zip(*grads, strict=True):
        assert (a - b).abs().max() / b.abs().max().clamp(min=1e-12) < 1e-3


def test_torch_sparse_conv_matches_spconv_cuda():
    spconv = pytest.importorskip("spconv.pytorch")
    from trainer.sparse import SubMConv3d, collate

    g = torch.Generator().manual_seed(0)
    flat = torch.randperm(32**3, generator=g)[:5000]
    xyz = torch.stack([flat // 1024, (flat // 32) % 32, flat % 32], 1)
    x, _ = collate([(xyz, torch.randn(5000, 16, generator=g))])
    ours = SubMConv3d(16, 32, 3)
    theirs = spconv.SubMConv3d(16, 32, 3, bias=False).cuda()
    with torch.no_grad():
        theirs.weight.copy_(ours.weight)
    out = theirs(spconv.SparseConvTensor(x.features.cuda(), x.coords.int().cuda(), [32, 32, 32], 1))
    torch.testing.assert_close(out.features.cpu(), ours(x).features, rtol=1e-3, atol=1e-3)


def test_spconv_backend_layers_match_torch_backend_with_gradients():
    pytest.importorskip("spconv.pytorch")
    from trainer.sparse import SparseConv3d, SparseInverseConv3d, SparseTensor, SubMConv3d, collate

    g = torch.Generator().manual_seed(1)
    flat = torch.randperm(32**3, generator=g)[:4000]
    xyz = torch.stack([flat // 1024, (flat // 32) % 32, flat % 32], 1) - 7
    x, _ = collate([(xyz, torch.randn(4000, 8, generator=g))])
    layers = torch.nn.ModuleList(
        [SubMConv3d(8, 16), SparseConv3d(16, 16), SubMConv3d(16, 16), SparseInverseConv3d(16, 4)]
    ).cuda()
    results = {}
    for backend in ("torch", "spconv"):
        feats = x.features.cuda().requires_grad_(True)
        h = SparseTensor.from_coords(x.coords, feats)
        for layer in layers:
            layer.backend = backend
            h = layer(h)
        grads = torch.autograd.grad(h.features.square().sum(), [feats, *layers.parameters()])
        results[backend] = (h.features.detach(), grads)
    torch.testing.assert_close(results["spconv"][0], results["torch"][0], rtol=1e-3, atol=1e-3)
    for a, b in zip(results["spconv"][1], results["torch"][1], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-3)
