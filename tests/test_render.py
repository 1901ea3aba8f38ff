"""Gaussian splatting: torch backend against a dense float64 reference, gradients, geometry, edge cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from liftgs.trainer.render import render, torch_backend
from liftgs.trainer.render.projection import project, quat_to_rotmat


def _scene(n: int, c: int, seed: int, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g, dtype=dtype) * 0.6 + torch.tensor([0.0, 0.0, 3.0], dtype=dtype)
    quats = torch.randn(n, 4, generator=g, dtype=dtype)
    scales = torch.rand(n, 3, generator=g, dtype=dtype) * 0.12 + 0.02
    opacities = torch.rand(n, generator=g, dtype=dtype) * 0.95
    values = torch.rand(n, c, generator=g, dtype=dtype)
    return means, quats, scales, opacities, values


def _cameras(v: int, w: int, h: int, dtype=torch.float64):
    c2w = torch.eye(4, dtype=dtype).repeat(v, 1, 1)
    for i in range(v):
        c2w[i, :3, :3] = torch.from_numpy(Rotation.from_euler("y", 0.15 * i).as_matrix())
        c2w[i, 0, 3] = 0.3 * i
    K = torch.tensor([[0.9 * w, 0, (w - 1) / 2], [0, 0.9 * w, (h - 1) / 2], [0, 0, 1]], dtype=dtype).repeat(
        v, 1, 1
    )
    return c2w, K


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_torch_backend_matches_dense_reference(seed):
    scene = _scene(300, 4, seed)
    c2w, K = _cameras(2, 40, 30)
    bg = torch.tensor([0.1, 0.2, 0.3, 0.4], dtype=torch.float64)
    ours = render(*scene, c2w, K, 40, 30, background=bg, backend="torch")
    ref = render(*scene, c2w, K, 40, 30, background=bg, backend="dense")
    for a, b in ((ours.values, ref.values), (ours.alpha, ref.alpha), (ours.depth, ref.depth)):
        rel = (a - b).abs().max() / b.abs().max()
        assert rel < 1e-4
    assert 0.2 < ours.alpha.mean() < 1.0


def test_gradcheck_tiny_scene():
    means, quats, scales, opacities, values = _scene(4, 2, 3)
    c2w, K = _cameras(2, 10, 8)

    def f(m, q, s, o, v):
        out = render(m, q, s, o, v, c2w, K, 10, 8, backend="torch")
        return out.values, out.alpha, out.depth

    inputs = tuple(t.clone().requires_grad_(True) for t in (means, quats, scales, opacities, values))
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_gradients_match_dense_reference():
    scene = [t.clone().requires_grad_(True) for t in _scene(60, 3, 4)]
    c2w, K = _cameras(2, 24, 18)
    weights = torch.rand(2, 18, 24, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    grads = []
    for backend in ("torch", "dense"):
        out = render(*scene, c2w, K, 24, 18, backend=backend)
        loss = (out.values * weights).sum() + out.alpha.sum() + 0.1 * out.depth.sum()
        grads.append(torch.autograd.grad(loss, scene))
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-8)


def test_plane_of_small_gaussians_renders_the_plane_from_two_poses():
    # a 2 m x 2 m plane at z = 0 (world), coloured by x, made of a dense grid of small flat Gaussians
    xs = torch.linspace(-1, 1, 161, dtype=torch.float64)
    gx, gy = torch.meshgrid(xs, xs, indexing="xy")
    means = torch.stack([gx.ravel(), gy.ravel(), torch.zeros(gx.numel(), dtype=torch.float64)], dim=1)
    n = len(means)
    quats = torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64).repeat(n, 1)
    scales = torch.tensor([[0.008, 0.008, 1e-4]], dtype=torch.float64).repeat(n, 1)
    opacities = torch.full((n,), 0.9, dtype=torch.float64)
    values = ((means[:, :1] + 1) / 2).repeat(1, 3)
    w = h = 96
    f, c = 120.0, 47.5
    for angle, dist in ((0.0, 2.5), (0.4, 3.0)):
        # camera looking at the plane's centre from +z tilted about the y axis (OpenCV: +z forward)
        R = Rotation.from_euler("y", angle).as_matrix() @ np.diag([1.0, -1.0, -1.0])
        c2w = torch.eye(4, dtype=torch.float64)
        c2w[:3, :3] = torch.from_numpy(R)
        c2w[:3, 3] = torch.from_numpy(-R[:, 2] * dist)
        K = torch.tensor([[f, 0, c], [0, f, c], [0, 0, 1]], dtype=torch.float64)
        out = render(means, quats, scales, opacities, values, c2w[None], K[None], w, h, backend="torch")
        # expected image: intersect each pixel ray with z = 0
        v, u = np.mgrid[0:h, 0:w].astype(np.float64)
        rays = np.stack([(u - c) / f, (v - c) / f, np.ones_like(u)], -1) @ R.T
        origin = -R[:, 2] * dist
        t = -origin[2] / rays[..., 2]
        hit = origin + t[..., None] * rays
        inside = (np.abs(hit[..., 0]) < 0.95) & (np.abs(hit[..., 1]) < 0.95)
        depth = t  # ray direction has camera z = 1, so t is the z-depth
        got = out.values[0, ..., 0].numpy()
        assert np.abs(got[inside] - (hit[inside, 0] + 1) / 2).max() < 0.03
        assert np.all(out.alpha[0, ..., 0].numpy()[inside] > 0.97)
        # expected depth is that of the Gaussian centres, weighted front to back: within 2 cm on a slope
        np.testing.assert_allclose(out.depth[0, ..., 0].numpy()[inside], depth[inside], atol=0.02)


def test_edge_cases_behind_offscreen_zero_opacity_empty_and_wide():
    c2w, K = _cameras(1, 16, 12)
    means = torch.tensor([[0.0, 0.0, -2.0], [50.0, 0.0, 3.0], [0.0, 0.0, 3.0]], dtype=torch.float64)
    quats = torch.tensor([[1.0, 0, 0, 0]] * 3, dtype=torch.float64)
    scales = torch.full((3, 3), 0.2, dtype=torch.float64)
    values = torch.ones(3, 1, dtype=torch.float64)
    behind_and_off = render(
        means[:2], quats[:2], scales[:2], torch.ones(2, dtype=torch.float64) * 0.9, values[:2], c2w, K, 16, 12
    )
    assert behind_and_off.alpha.abs().max() == 0 and behind_and_off.values.abs().max() == 0
    zero = render(
        means[2:], quats[2:], scales[2:], torch.zeros(1, dtype=torch.float64), values[2:], c2w, K, 16, 12
    )
    assert zero.alpha.abs().max() == 0
    empty = render(
        means[:0],
        quats[:0],
        scales[:0],
        torch.zeros(0, dtype=torch.float64),
        values[:0],
        c2w,
        K,
        16,
        12,
        background=torch.tensor([0.5], dtype=torch.float64),
    )
    assert empty.values.shape == (1, 12, 16, 1) and torch.all(empty.values == 0.5) and empty.alpha.sum() == 0
    scene = _scene(80, 300, 5, dtype=torch.float32)
    c2w32, K32 = _cameras(2, 20, 16, dtype=torch.float32)
    wide = render(*scene, c2w32, K32, 20, 16)
    assert wide.values.shape == (2, 16, 20, 300)
    narrow = render(*scene[:4], scene[4][:, 7:8].contiguous(), c2w32, K32, 20, 16)
    torch.testing.assert_close(wide.values[..., 7:8], narrow.values)


def test_gsplat_backend_needs_cuda():
    scene = _scene(5, 3, 0, dtype=torch.float32)
    c2w, K = _cameras(1, 8, 8, dtype=torch.float32)
    with pytest.raises(RuntimeError, match="CUDA"):
        render(*scene, c2w, K, 8, 8, backend="gsplat")


@pytest.mark.parametrize("max_opacity", [0.35, 0.95])
def test_footprint_rule_against_gsplats(max_opacity):
    """gsplat counts every pixel where alpha >= 1/255 and clamps at 0.999; ours bounds footprints by the
    3-sigma square of 3DGS and clamps at 0.99. Below opacity 0.35 alpha < 1/255 beyond 3 sigma, so the
    rules give the same images and gradients (what the GPU parity test relies on); above they differ in
    the faint rims only."""
    from liftgs.trainer.render.projection import project
    from liftgs.trainer.render.reference import rasterize_dense

    scene = [t.requires_grad_(True) for t in _scene(200, 3, 5)]
    with torch.no_grad():
        scene[3].mul_(max_opacity / 0.95)
    c2w, K = _cameras(1, 32, 24)
    ours = render(*scene, c2w, K, 32, 24, backend="torch")
    proj = project(*scene[:3], c2w, K, 32, 24, near_plane=0.01, eps2d=0.3)
    theirs = rasterize_dense(proj, scene[3], scene[4], 32, 24, None, alpha_max=0.999, bounded=False)
    grads = [
        torch.autograd.grad(v.square().sum() + a.sum(), scene)
        for v, a in ((ours.values, ours.alpha), theirs[:2])
    ]
    diffs = [float((a - b).norm() / b.norm()) for a, b in zip(*grads, strict=True)]
    diffs.append(float((ours.values - theirs[0]).detach().norm() / theirs[0].detach().norm()))
    if max_opacity <= 0.35:
        assert max(diffs) < 1e-10
    else:
        assert 1e-6 < diffs[-1] < 2e-3


def test_quaternion_convention():
    q = torch.tensor([[math.cos(0.25), 0.0, 0.0, math.sin(0.25)]], dtype=torch.float64)  # 0.5 rad about z
    np.testing.assert_allclose(
        quat_to_rotmat(q)[0].numpy(), Rotation.from_euler("z", 0.5).as_matrix(), atol=1e-12
    )


def test_deterministic_across_thread_counts():
    """Values and the gradients of opacities and values, bit for bit on 1 and 2 threads."""
    scene = _scene(500, 8, 6, dtype=torch.float32)
    c2w, K = _cameras(2, 32, 24, dtype=torch.float32)
    before = torch.get_num_threads()
    runs = []
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            leaves = [t.clone().requires_grad_(i >= 3) for i, t in enumerate(scene)]
            out = render(*leaves, c2w, K, 32, 24).values
            runs.append((out.detach(), *torch.autograd.grad(out.square().sum(), leaves[3:])))
    finally:
        torch.set_num_threads(before)
    for one, two in zip(*runs, strict=True):
        assert torch.equal(one, two)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("sorted_pixels", [True, False])
def test_weighted_scatter_is_a_sparse_matrix_product(dtype, sorted_pixels):
    """Against a dense [pixels, Gaussians] matrix built entry by entry: the CSR path (pixels sorted, as
    rasterize orders its pairs) and the chunked path (unsorted), forward and both gradients."""
    g = torch.Generator().manual_seed(3)
    n_pix, n, c, pairs = 40, 30, 5, 200
    flat = torch.randperm(n_pix * n, generator=g)[:pairs]  # distinct (pixel, Gaussian) pairs, as rasterize's
    pixel, gauss = flat // n, flat % n
    if sorted_pixels:
        order = torch.argsort(pixel, stable=True)
        pixel, gauss = pixel[order], gauss[order]
    weight = torch.rand(pairs, generator=g, dtype=dtype).requires_grad_(True)
    values = torch.randn(n, c, generator=g, dtype=dtype).requires_grad_(True)
    assert torch_backend._sparse_path(values, pixel) is sorted_pixels
    out = torch_backend.WeightedScatter.apply(weight, gauss, pixel, values, n_pix)
    dense = torch.zeros(n_pix, n, dtype=dtype)
    for i in range(pairs):
        dense = dense.index_put((pixel[i : i + 1], gauss[i : i + 1]), weight[i : i + 1], accumulate=True)
    ref = dense @ values
    tol = {"rtol": 1e-12, "atol": 1e-12} if dtype == torch.float64 else {"rtol": 1e-5, "atol": 1e-5}
    torch.testing.assert_close(out, ref, **tol)
    grad = torch.randn(n_pix, c, generator=g, dtype=dtype)
    for a, b in zip(
        torch.autograd.grad((out * grad).sum(), (weight, values)),
        torch.autograd.grad((ref * grad).sum(), (weight, values)),
        strict=True,
    ):
        torch.testing.assert_close(a, b, **tol)


def test_footprint_blocks_cover_every_square_once_and_render_the_same(monkeypatch):
    """Footprint pairs made in blocks of a few pairs (many blocks, Gaussians straddling block starts) are
    the pixels of each Gaussian's clipped 3-sigma square, each once (a loop over Gaussians), and render and
    differentiate bit for bit as one block does."""
    scene = _scene(80, 3, 7)
    c2w, K = _cameras(2, 20, 16)
    one_block = [t.clone().requires_grad_(True) for t in scene]
    out = render(*one_block, c2w, K, 20, 16)
    grads = torch.autograd.grad(out.values.square().sum() + out.depth.sum(), one_block)
    monkeypatch.setattr(torch_backend, "PAIR_BLOCK", 13)
    proj = project(*scene[:3], c2w, K, 20, 16, near_plane=0.01, eps2d=0.3)
    blocks = list(torch_backend.footprint_pairs(proj, 20, 16))
    assert len(blocks) > 10
    got = sorted(zip(*(torch.cat(ts).tolist() for ts in zip(*blocks, strict=True)), strict=True))
    want = []
    n = proj.valid.shape[1]
    for row in torch.nonzero(proj.valid.reshape(-1)).squeeze(1).tolist():
        (mx, my), r = proj.mean2d.reshape(-1, 2)[row].tolist(), float(proj.radius.reshape(-1)[row])
        for py in range(max(0, math.ceil(my - r)), min(15, math.floor(my + r)) + 1):
            for px in range(max(0, math.ceil(mx - r)), min(19, math.floor(mx + r)) + 1):
                want.append((row, row % n, px, py))
    assert got == sorted(want)
    blocked = [t.clone().requires_grad_(True) for t in scene]
    again = render(*blocked, c2w, K, 20, 16)
    assert torch.equal(again.values, out.values) and torch.equal(again.depth, out.depth)
    for a, b in zip(
        torch.autograd.grad(again.values.square().sum() + again.depth.sum(), blocked), grads, strict=True
    ):
        assert torch.equal(a, b)
