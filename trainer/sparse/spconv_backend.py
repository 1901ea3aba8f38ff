"""spconv backend of the sparse layers (CUDA; spconv's CPU forward also works with one thread, which the
tests use). Same parameters: the spconv modules are given the layers' own weight tensors, whose layout
[out, k, k, k, in] and kernel-offset order are spconv's (checked against spconv in the tests).

Sites are handed to spconv shifted by a multiple of 256 so every coordinate is >= 0 (spconv needs indices
inside its spatial shape), in a spatial shape that is a multiple of 256 too: both keep floor(p / 2) and the
halved shapes consistent for 8 downsampling levels.
Kernel maps live in spconv's indice_dict, keyed per resolution, so an inverse conv finds the map of the
SparseConv3d it undoes.
"""

from __future__ import annotations

from typing import Any

import torch

from liftgs.trainer.sparse.tensor import CoordinateSet, SparseTensor

SHIFT_MULTIPLE = 256


def available() -> bool:
    try:
        import spconv.pytorch  # noqa: F401
    except ImportError:
        return False
    return True


def _root(x: SparseTensor) -> SparseTensor:
    while x.parent is not None:
        x = x.parent
    return x


def _shift(x: SparseTensor) -> int:
    """Shift of this tensor's coordinates (in its own stride units) into spconv's non-negative range."""
    root = _root(x)
    lo = int(root.coords[:, 1:].min()) if len(root.coords) else 0
    base = -(lo // SHIFT_MULTIPLE) * SHIFT_MULTIPLE if lo < 0 else 0
    return base // (x.stride // root.stride)


def to_spconv(x: SparseTensor) -> Any:
    """The spconv.SparseConvTensor of x (reused, with its kernel maps, when x came from a spconv layer)."""
    import spconv.pytorch as spconv

    cached = x.coord_set.maps.get("spconv")
    if cached is not None:
        return cached.replace_feature(x.features)
    shift = _shift(x)
    indices = x.coords.clone()
    indices[:, 1:] += shift
    batch = int(indices[:, 0].max()) + 1 if len(indices) else 1
    # a spatial shape that halves exactly at every level, so strided convs keep their last row of cells
    multiple = max(2, SHIFT_MULTIPLE * _root(x).stride // x.stride)
    extent = indices[:, 1:].max(0).values + 1 if len(indices) else torch.ones(3, dtype=torch.int64)
    shape = (((extent + multiple - 1) // multiple) * multiple).tolist()
    parent = x.parent.coord_set.maps.get("spconv") if x.parent is not None else None
    tensor = spconv.SparseConvTensor(x.features, indices.int().to(x.features.device), shape, batch)
    if parent is not None:  # keep the finer level's kernel maps for the inverse conv
        tensor.indice_dict = parent.indice_dict
    x.coord_set.maps["spconv"] = tensor
    return tensor


def _module(layer: Any, kind: str, key: str) -> Any:
    import spconv.pytorch as spconv

    cache = layer.__dict__.setdefault("_spconv_modules", {})
    if key not in cache:
        c_out, c_in = layer.weight.shape[0], layer.weight.shape[-1]
        k = layer.kernel_size
        if kind == "subm":
            module = spconv.SubMConv3d(c_in, c_out, k, bias=False, indice_key=key)
        elif kind == "down":
            module = spconv.SparseConv3d(c_in, c_out, 2, stride=2, bias=False, indice_key=key)
        else:
            module = spconv.SparseInverseConv3d(c_in, c_out, 2, bias=False, indice_key=key)
        cache[key] = module
    module = cache[key]
    module.weight = layer.weight  # the layer's own parameter: one set of weights for both backends
    return module.to(layer.weight.device)


def subm_forward(layer: Any, x: SparseTensor) -> torch.Tensor:
    out = _module(layer, "subm", f"subm{layer.kernel_size}_s{x.stride}")(to_spconv(x))
    x.coord_set.maps["spconv"] = out
    return out.features


def down_forward(layer: Any, x: SparseTensor) -> SparseTensor:
    out = _module(layer, "down", f"down_s{x.stride}")(to_spconv(x))
    coarse_shift = _shift(x) // 2
    coords = out.indices.long().cpu()
    coords[:, 1:] -= coarse_shift
    sites = CoordinateSet(coords)
    sites.maps["spconv"] = out
    return SparseTensor(out.features, sites, x.stride * 2, parent=x)


def inverse_forward(layer: Any, x: SparseTensor) -> torch.Tensor:
    fine = x.parent
    out = _module(layer, "inverse", f"down_s{fine.stride}")(to_spconv(x))
    fine.coord_set.maps["spconv"] = out
    return out.features
