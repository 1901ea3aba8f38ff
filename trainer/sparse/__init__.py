"""Sparse 3D convolution for the SpUNet encoder (docs/DESIGN.md, "Model"): a pure-torch backend (hashed
coordinates, kernel maps per offset, gather-GEMM-scatter) that runs anywhere and is the test oracle, and
spconv on CUDA, with one parameter layout."""

from liftgs.trainer.sparse.layers import BatchNormReLU, SparseConv3d, SparseInverseConv3d, SubMConv3d
from liftgs.trainer.sparse.tensor import SparseTensor, collate

__all__ = ["BatchNormReLU", "SparseConv3d", "SparseInverseConv3d", "SparseTensor", "SubMConv3d", "collate"]
