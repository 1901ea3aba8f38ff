"""Sparse convolution against dense torch.nn.functional.conv3d / conv_transpose3d in float64."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from liftgs.trainer.sparse import (
    BatchNormReLU,
    SparseConv3d,
    SparseInverseConv3d,
    SparseTensor,
    SubMConv3d,
    collate,
    layers,
)

GRID = 8


def _random_sites(seed: int, batch: int = 2, per_batch: int = 60, c: int = 3):
    g = torch.Generator().manual_seed(seed)
    clouds = []
    for _ in range(batch):
        flat = torch.randperm(GRID**3, generator=g)[:per_batch]
        xyz = torch.stack([flat // (GRID * GRID), (flat // GRID) % GRID, flat % GRID], 1)
        clouds.append((xyz, torch.randn(per_batch, c, generator=g, dtype=torch.float64)))
    return collate(clouds)


def _dense(x: SparseTensor, size: int = GRID) -> torch.Tensor:
    b = int(x.coords[:, 0].max()) + 1
    vol = torch.zeros(b, x.features.shape[1], size, size, size, dtype=x.features.dtype)
    c = x.coords
    vol[c[:, 0], :, c[:, 1], c[:, 2], c[:, 3]] = x.features
    return vol


def _at(vol: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    return vol[coords[:, 0], :, coords[:, 1], coords[:, 2], coords[:, 3]]


@pytest.fixture(params=["pairs", "im2col"])
def subm_path(request, monkeypatch):
    """Runs a test with each CPU submanifold path: gather-GEMM-scatter over kernel pairs, and im2col over
    the neighbour table (chosen by the table's occupancy; forced here)."""
    monkeypatch.setattr(layers, "IM2COL_OCCUPANCY", 2.0 if request.param == "pairs" else 0.0)
    return request.param


@pytest.mark.parametrize("kernel", [3, 5])
def test_submanifold_matches_dense_forward_and_backward(kernel, subm_path):
    x, offsets = _random_sites(kernel)
    assert offsets.tolist() == [0, 60, 120]
    conv = SubMConv3d(3, 4, kernel).double()
    feats = x.features.clone().requires_grad_(True)
    out = conv(x.replace(feats))
    dense_in = _dense(x.replace(feats))
    dense_w = conv.weight.permute(0, 4, 1, 2, 3)
    ref = _at(F.conv3d(dense_in, dense_w, padding=kernel // 2), x.coords)
    torch.testing.assert_close(out.features, ref, rtol=1e-10, atol=1e-10)
    g = torch.randn_like(ref)
    grads = torch.autograd.grad((out.features * g).sum(), (feats, conv.weight))
    ref_grads = torch.autograd.grad((ref * g).sum(), (feats, conv.weight))
    for a, b in zip(grads, ref_grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("input_dtype", [torch.float32, torch.bfloat16])
def test_convs_under_bf16_autocast_match_float32(input_dtype):
    """Under autocast (bf16 training on CUDA; CPU autocast applies the same casts) the convs run, give
    float32-close outputs and return gradients in each input's own dtype, also for bf16 inputs."""
    x, _ = _random_sites(11, c=8)
    layers = torch.nn.ModuleList([SubMConv3d(8, 16), SparseConv3d(16, 16), SparseInverseConv3d(16, 4)])
    feats32 = x.features.float().requires_grad_(True)
    ref = layers[2](layers[1](layers[0](x.replace(feats32)))).features
    ref_grad = torch.autograd.grad(ref.square().sum(), feats32)[0]
    feats = x.features.to(input_dtype).requires_grad_(True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = layers[2](layers[1](layers[0](x.replace(feats)))).features
    grads = torch.autograd.grad(out.float().square().sum(), [feats, *layers.parameters()])
    torch.testing.assert_close(out.float(), ref, rtol=0.05, atol=0.05)
    torch.testing.assert_close(grads[0].float(), ref_grad, rtol=0.1, atol=0.1)
    assert grads[0].dtype == input_dtype
    assert all(g.dtype == torch.float32 for g in grads[1:])


def test_strided_and_inverse_match_dense_and_restore_sites():
    x, _ = _random_sites(7)
    down = SparseConv3d(3, 5).double()
    up = SparseInverseConv3d(5, 2).double()
    feats = x.features.clone().requires_grad_(True)
    coarse = down(x.replace(feats))
    assert coarse.stride == 2
    dense_coarse = F.conv3d(_dense(x.replace(feats)), down.weight.permute(0, 4, 1, 2, 3), stride=2)
    # coarse sites are exactly the cells holding at least one input site
    expected = {
        tuple(r) for r in torch.unique(torch.cat([x.coords[:, :1], x.coords[:, 1:] // 2], 1), dim=0).tolist()
    }
    assert {tuple(r) for r in coarse.coords.tolist()} == expected
    torch.testing.assert_close(coarse.features, _at(dense_coarse, coarse.coords), rtol=1e-10, atol=1e-10)
    restored = up(coarse)
    assert torch.equal(restored.coords, x.coords) and restored.stride == 1
    dense_up = F.conv_transpose3d(_dense(coarse, GRID // 2), up.weight.permute(4, 0, 1, 2, 3), stride=2)
    ref = _at(dense_up, x.coords)
    torch.testing.assert_close(restored.features, ref, rtol=1e-10, atol=1e-10)
    g = torch.randn_like(ref)
    grads = torch.autograd.grad((restored.features * g).sum(), (feats, down.weight, up.weight))
    # the same computation through dense ops
    dense_c = F.conv3d(_dense(x.replace(feats)), down.weight.permute(0, 4, 1, 2, 3), stride=2)
    mask = torch.zeros_like(dense_c[:, :1])
    mask[coarse.coords[:, 0], :, coarse.coords[:, 1], coarse.coords[:, 2], coarse.coords[:, 3]] = 1
    ref2 = _at(F.conv_transpose3d(dense_c * mask, up.weight.permute(4, 0, 1, 2, 3), stride=2), x.coords)
    ref_grads = torch.autograd.grad((ref2 * g).sum(), (feats, down.weight, up.weight))
    for a, b in zip(grads, ref_grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


def test_deterministic_for_any_thread_count(subm_path):
    x, _ = _random_sites(3, batch=2, per_batch=300, c=16)
    x = x.replace(x.features.float())
    conv = SubMConv3d(16, 32, 3)
    down = SparseConv3d(32, 32)
    before = torch.get_num_threads()
    results = []
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            feats = x.features.clone().requires_grad_(True)
            out = down(conv(x.replace(feats)))
            out.features.square().sum().backward()
            results.append((out.features.detach(), feats.grad, conv.weight.grad.clone()))
            conv.weight.grad = None
            down.weight.grad = None
    finally:
        torch.set_num_threads(before)
    for a, b in zip(*results, strict=True):
        assert torch.equal(a, b)


def test_a_thick_fused_surface_takes_im2col_with_the_same_result():
    """A slab 3 voxels thick (like a fused scan with depth noise) fills most of each neighbourhood: the
    default dispatch takes im2col, and outputs and gradients agree with the pairs path in float32."""
    from liftgs.trainer.sparse.kernel_map import submanifold_table

    xy = torch.stack(torch.meshgrid(torch.arange(30), torch.arange(30), torch.arange(3), indexing="ij"), -1)
    x, _ = collate([(xy.reshape(-1, 3), torch.randn(2700, 8, generator=torch.Generator().manual_seed(0)))])
    assert submanifold_table(x.coord_set, 3)[1] >= layers.IM2COL_OCCUPANCY
    conv = SubMConv3d(8, 16, 3)
    results = []
    for threshold in (layers.IM2COL_OCCUPANCY, 2.0):  # the default choice, then pairs forced
        layers.IM2COL_OCCUPANCY, saved = threshold, layers.IM2COL_OCCUPANCY
        try:
            feats = x.features.clone().requires_grad_(True)
            out = conv(x.replace(feats)).features
            results.append((out, *torch.autograd.grad(out.square().sum(), (feats, conv.weight))))
        finally:
            layers.IM2COL_OCCUPANCY = saved
    for a, b in zip(*results, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5 * float(b.abs().max()))  # float32 sums


def test_kernel_maps_are_copied_to_a_device_once_per_coordinate_set():
    from liftgs.trainer.sparse.kernel_map import downsample_map, submanifold_map

    x, _ = _random_sites(4)
    meta = torch.device("meta")  # stands in for a GPU: a real copy, no memory
    first = submanifold_map(x.coord_set, 3, meta)
    assert submanifold_map(x.coord_set, 3, meta) is first and all(s.device == meta for s, _ in first)
    on_cpu = submanifold_map(x.coord_set, 3)
    assert [len(s) for s, _ in on_cpu] == [len(s) for s, _ in first] and on_cpu[0][0].device.type == "cpu"
    coarse, pairs = downsample_map(x.coord_set, meta)
    assert downsample_map(x.coord_set)[0] is coarse and pairs[0][1].device == meta


def test_empty_input_and_single_point():
    empty, offsets = collate([(torch.zeros(0, 3, dtype=torch.int64), torch.zeros(0, 4))])
    assert offsets.tolist() == [0, 0]
    conv, down = SubMConv3d(4, 6), SparseConv3d(4, 6)
    assert conv(empty).features.shape == (0, 6) and down(empty).features.shape == (0, 6)
    one = SparseTensor.from_coords(torch.tensor([[0, 3, -2, 5]]), torch.ones(1, 4))
    out = conv(one)
    torch.testing.assert_close(out.features[0], conv.weight[:, 1, 1, 1, :].sum(-1))  # only the centre tap
    coarse = down(one)
    assert coarse.coords.tolist() == [[0, 1, -1, 2]]
    torch.testing.assert_close(coarse.features[0], down.weight[:, 1, 0, 1, :].sum(-1))  # 3 = 2+1, -2 = -2+0
    assert SparseInverseConv3d(6, 2)(coarse).coords.tolist() == [[0, 3, -2, 5]]
    normed = BatchNormReLU(6).eval()(out)
    assert torch.all(normed.features >= 0)


def test_duplicate_sites_are_refused():
    with pytest.raises(ValueError, match="duplicate voxel coordinates"):
        SparseTensor.from_coords(torch.tensor([[0, 1, 1, 1], [0, 1, 1, 1]]), torch.ones(2, 1))


def test_same_weights_same_outputs_as_spconv_cpu_forward():
    """spconv's CPU forward (one thread; its CPU backward needs CUDA) is the upstream reference for the
    parameter layout and kernel-offset order: a checkpoint trained on one backend runs on the other."""
    spconv = pytest.importorskip("spconv.pytorch")
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        x, _ = _random_sites(11, batch=2, per_batch=200, c=8)
        x = x.replace(x.features.float())
        tensor = spconv.SparseConvTensor(x.features, x.coords.int(), [GRID] * 3, 2)
        for kernel in (3, 5):
            ours = SubMConv3d(8, 16, kernel)
            theirs = spconv.SubMConv3d(8, 16, kernel, bias=False, indice_key=f"subm{kernel}")
            assert tuple(theirs.weight.shape) == tuple(ours.weight.shape)
            with torch.no_grad():
                theirs.weight.copy_(ours.weight)
                torch.testing.assert_close(theirs(tensor).features, ours(x).features, rtol=1e-5, atol=1e-5)
        ours_down = SparseConv3d(8, 16)
        theirs_down = spconv.SparseConv3d(8, 16, 2, stride=2, bias=False)
        with torch.no_grad():
            theirs_down.weight.copy_(ours_down.weight)
            out = theirs_down(tensor)
            mine = ours_down(x)
        rows = {tuple(c): i for i, c in enumerate(out.indices.long().tolist())}
        assert set(rows) == {tuple(c) for c in mine.coords.tolist()}
        index = torch.tensor([rows[tuple(c)] for c in mine.coords.tolist()])
        torch.testing.assert_close(out.features[index], mine.features, rtol=1e-5, atol=1e-5)
    finally:
        torch.set_num_threads(before)


def test_spconv_backend_runs_the_same_network_with_the_same_weights():
    """The spconv backend (forward, on the CPU with one thread here; CUDA in training) against the torch
    backend through subm -> down -> subm -> inverse, on sites with negative coordinates."""
    pytest.importorskip("spconv.pytorch")
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        x, _ = _random_sites(13, batch=2, per_batch=150, c=4)
        x = SparseTensor.from_coords(x.coords - torch.tensor([0, 5, 3, 9]), x.features.float())
        layers = [SubMConv3d(4, 8, 3), SparseConv3d(8, 8), SubMConv3d(8, 8, 5), SparseInverseConv3d(8, 6)]
        outputs = {}
        for backend in ("torch", "spconv"):
            h = SparseTensor.from_coords(x.coords, x.features)
            with torch.no_grad():
                for layer in layers:
                    layer.backend = backend
                    h = layer(h)
            outputs[backend] = h
        assert torch.equal(outputs["torch"].coords, outputs["spconv"].coords)
        torch.testing.assert_close(
            outputs["spconv"].features, outputs["torch"].features, rtol=1e-5, atol=1e-5
        )
    finally:
        torch.set_num_threads(before)


def test_unique_coords_is_torch_unique_over_rows():
    """The keyed unique gives torch.unique(dim=0)'s rows, order and inverse, negative coordinates and
    several batches included (the encoder's voxelisation and the strided maps rely on its order)."""
    from liftgs.trainer.sparse.tensor import unique_coords

    g = torch.Generator().manual_seed(0)
    coords = torch.cat(
        [torch.randint(0, 3, (5000, 1), generator=g), torch.randint(-40, 40, (5000, 3), generator=g)], 1
    )
    coords = torch.cat([coords, torch.tensor([[0, -32767, 32767, 0], [2, 32767, -32767, -1]])])
    rows, inverse = unique_coords(coords)
    ref_rows, ref_inverse = torch.unique(coords, dim=0, return_inverse=True)
    assert torch.equal(rows, ref_rows) and torch.equal(inverse, ref_inverse)
    assert len(rows) < len(coords)  # duplicates were merged
    empty = unique_coords(torch.zeros(0, 4, dtype=torch.int64))
    assert empty[0].shape == (0, 4) and empty[1].shape == (0,)
