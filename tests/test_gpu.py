"""GPU checks (CUDA only; `make test-gpu`): the gsplat backend against the torch backend, and the torch
sparse convs against spconv on CUDA. Record what they print in benchmarks/RESULTS.md when run."""

from __future__ import annotations

import pytest
import torch

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA"),
]


def _scene(n: int, c: int, max_opacity: float):
    g = torch.Generator().manual_seed(0)
    means = torch.randn(n, 3, generator=g) * 0.6 + torch.tensor([0.0, 0.0, 3.0])
    quats = torch.randn(n, 4, generator=g)
    scales = torch.rand(n, 3, generator=g) * 0.05 + 0.01
    opac = torch.rand(n, generator=g) * max_opacity
    values = torch.rand(n, c, generator=g)
    return [t.cuda().requires_grad_(True) for t in (means, quats, scales, opac, values)]


def _both_backends(params, background=None):
    from liftgs.trainer.render import render

    c2w = torch.eye(4).repeat(2, 1, 1).cuda()
    c2w[1, 0, 3] = 0.2
    K = torch.tensor([[70.0, 0, 31.5], [0, 70.0, 31.5], [0, 0, 1]]).repeat(2, 1, 1).cuda()
    outs, grads = [], []
    for backend in ("torch", "gsplat"):
        out = render(*params, c2w, K, 64, 64, background=background, backend=backend)
        loss = out.values.square().sum() + out.alpha.sum()
        grads.append(torch.autograd.grad(loss, params))
        outs.append(out)
    return outs, grads


def _relative(a: torch.Tensor, b: torch.Tensor) -> float:
    """||a - b|| / ||b||: one (pixel, Gaussian) pair at alpha = 1/255 that fast-math exp puts on the other
    side of the threshold moves a value by 0.004, which a max-norm at 1e-3 would call a failure."""
    return float((a - b).norm() / b.norm().clamp(min=1e-12))


@pytest.mark.parametrize("channels", [1, 3, 64, 300])
def test_gsplat_matches_torch_backend(channels):
    """Opacities below 0.35, where the footprint rules of the two backends coincide (gsplat_backend.py):
    forward and gradients within 1e-3 relative, as the issue asks."""
    pytest.importorskip("gsplat")
    params = _scene(2000, channels, max_opacity=0.35)
    background = torch.rand(channels).cuda() if channels == 3 else None
    outs, grads = _both_backends(params, background)
    for name in ("values", "alpha"):
        assert _relative(getattr(outs[1], name), getattr(outs[0], name)) < 1e-3, name
    # expected depth where both backends see something (that flip can also take an almost empty pixel
    # from depth 0 to the Gaussian's depth)
    seen = (outs[0].alpha > 1e-2) & (outs[1].alpha > 1e-2)
    assert _relative(outs[1].depth[seen], outs[0].depth[seen]) < 1e-3, "depth"
    for name, a, b in zip(("means", "quats", "scales", "opacities", "values"), *grads, strict=True):
        assert _relative(b, a) < 1e-3, name


def test_gsplat_and_torch_backend_at_full_opacity_differ_only_in_the_rims():
    """Opacities up to 0.99: gsplat also draws the pixels beyond 3 sigma where alpha >= 1/255 (at most
    0.011 each). On CPU, the dense reference with gsplat's rule put this scene 4e-4 from the torch backend
    (tests/test_render.py::test_footprint_rule_against_gsplats)."""
    pytest.importorskip("gsplat")
    outs, _ = _both_backends(_scene(2000, 3, max_opacity=0.99))
    for name in ("values", "alpha"):
        assert _relative(getattr(outs[1], name), getattr(outs[0], name)) < 2e-3, name


def test_torch_sparse_conv_matches_spconv_cuda():
    spconv = pytest.importorskip("spconv.pytorch")
    from liftgs.trainer.sparse import SubMConv3d, collate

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
    from liftgs.trainer.sparse import SparseConv3d, SparseInverseConv3d, SparseTensor, SubMConv3d, collate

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
