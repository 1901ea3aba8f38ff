"""SpUNet building blocks over SparseTensor: submanifold conv (k = 3, 5), strided conv (k = 2, stride 2),
inverse conv back to the finer sites, BatchNorm + ReLU. Weight layout [out, k, k, k, in] (spconv's).

Each conv is gather-GEMM-scatter: for every kernel offset, gather the input rows, multiply by that
offset's [in, out] slice, add into the output rows.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from liftgs.trainer.sparse import spconv_backend
from liftgs.trainer.sparse.kernel_map import (
    Pairs,
    downsample_map,
    reversed_table,
    submanifold_map,
    submanifold_table,
)
from liftgs.trainer.sparse.tensor import SparseTensor


class _GatherGemmScatter(torch.autograd.Function):
    """Per kernel offset k: out[dst] += features[src] @ W_k^T. The backward accumulates into one gradient
    buffer per input (autograd would allocate and add a full-size buffer per offset).

    Under autocast the products come out in bf16/fp16: they are accumulated in the features' dtype, and the
    gradients are returned in each input's own dtype."""

    @staticmethod
    def forward(ctx, features, weight, pairs, n_out):  # type: ignore[override]
        # the layers pass pairs already on the features' device (kernel_map.pairs_on); others may not
        pairs = [(src.to(features.device), dst.to(features.device)) for src, dst in pairs]
        w = weight.reshape(weight.shape[0], -1, weight.shape[-1])  # [out, K, in]
        out = features.new_zeros(n_out, weight.shape[0])
        for k, (src, dst) in enumerate(pairs):
            if len(src):
                out.index_add_(0, dst, (features.index_select(0, src) @ w[:, k, :].T).to(out.dtype))
        ctx.pairs = pairs
        ctx.save_for_backward(features, weight)
        return out

    @staticmethod
    def backward(ctx, grad):  # type: ignore[override]
        features, weight = ctx.saved_tensors
        w = weight.reshape(weight.shape[0], -1, weight.shape[-1])
        grad_x = torch.zeros_like(features) if ctx.needs_input_grad[0] else None
        grad_w = torch.zeros_like(w) if ctx.needs_input_grad[1] else None
        for k, (src, dst) in enumerate(ctx.pairs):
            if not len(src):
                continue
            g = grad.index_select(0, dst)
            if grad_w is not None:
                grad_w[:, k, :] = g.T @ features.index_select(0, src).to(g.dtype)
            if grad_x is not None:
                grad_x.index_add_(0, src, (g @ w[:, k, :].to(g.dtype)).to(grad_x.dtype))
        return grad_x, None if grad_w is None else grad_w.reshape(weight.shape), None, None


IM2COL_ELEMENTS = 1 << 21  # gathered values per block of output rows (8 MiB of float32)
IM2COL_OCCUPANCY = 0.35  # CPU submanifold convs whose neighbour table is at least this full use im2col


class _Im2colConv(torch.autograd.Function):
    """Submanifold conv as one GEMM per block of output rows: out[p] = [x[t[p, 0]], ..., x[t[p, K-1]]] @
    W^T, the absent neighbours reading a zero row appended to x. The backward gathers too, never scatters:
    offset K-1-k is minus offset k and the sites are the same, so grad_x[q] = sum_k grad[t[q, K-1-k]] W_k.

    Faster than gather-GEMM-scatter on the CPU when most of the table is present (fused scans with depth
    noise fill about half of a 3^3 and 40% of a 5^3 neighbourhood), slower on thin surfaces."""

    @staticmethod
    def forward(ctx, features, weight, table, flipped):  # type: ignore[override]
        n, c_in = features.shape
        k = table.shape[1]
        w = weight.reshape(weight.shape[0], k * c_in)  # [out, K in], the weight's own layout
        padded = torch.cat([features, features.new_zeros(1, c_in)])
        out = features.new_empty(n, weight.shape[0])
        block = max(1, IM2COL_ELEMENTS // (k * c_in))
        for lo in range(0, n, block):
            cols = padded.index_select(0, table[lo : lo + block].reshape(-1)).reshape(-1, k * c_in)
            torch.mm(cols, w.T, out=out[lo : lo + block])
        ctx.save_for_backward(features, weight, table, flipped)
        return out

    @staticmethod
    def backward(ctx, grad):  # type: ignore[override]
        features, weight, table, flipped = ctx.saved_tensors
        grad = grad.contiguous()
        n, c_in = features.shape
        c_out, k = weight.shape[0], table.shape[1]
        grad_x = grad_w = None
        if ctx.needs_input_grad[1]:
            padded = torch.cat([features, features.new_zeros(1, c_in)])
            grad_w = features.new_zeros(c_out, k * c_in)
            block = max(1, IM2COL_ELEMENTS // (k * c_in))
            for lo in range(0, n, block):
                cols = padded.index_select(0, table[lo : lo + block].reshape(-1)).reshape(-1, k * c_in)
                grad_w.addmm_(grad[lo : lo + block].T, cols)
            grad_w = grad_w.reshape(weight.shape)
        if ctx.needs_input_grad[0]:
            w_t = weight.reshape(c_out, k, c_in).transpose(0, 1).reshape(k * c_out, c_in)  # [K out, in]
            padded = torch.cat([grad, grad.new_zeros(1, c_out)])
            grad_x = features.new_empty(n, c_in)
            block = max(1, IM2COL_ELEMENTS // (k * c_out))
            for lo in range(0, n, block):
                cols = padded.index_select(0, flipped[lo : lo + block].reshape(-1)).reshape(-1, k * c_out)
                torch.mm(cols, w_t, out=grad_x[lo : lo + block])
        return grad_x, grad_w, None, None


def gather_gemm_scatter(
    features: torch.Tensor, weight: torch.Tensor, pairs: Pairs, n_out: int, transpose: bool = False
) -> torch.Tensor:
    """features [N_in, C_in], weight [out, k, k, k, in], pairs per offset -> [n_out, C_out].
    transpose=True runs the pairs backwards (output rows feed input rows), for inverse convs."""
    if transpose:
        pairs = [(dst, src) for src, dst in pairs]
    return _GatherGemmScatter.apply(features, weight, pairs, n_out)


def _init(weight: torch.Tensor) -> None:
    fan_in = weight.shape[-1] * math.prod(weight.shape[1:-1])
    bound = 1.0 / math.sqrt(fan_in)
    nn.init.uniform_(weight, -bound, bound)


class _SparseConvBase(nn.Module):
    """Weight [out, k, k, k, in] (spconv's layout), optional bias, uniform init scaled by the fan-in.

    backend: "torch", "spconv", or "auto" (spconv for CUDA tensors when installed, else torch)."""

    def __init__(
        self, in_channels: int, out_channels: int, kernel_size: int, bias: bool, backend: str = "auto"
    ):
        super().__init__()
        if backend not in ("auto", "torch", "spconv"):
            raise ValueError(f"backend must be auto, torch or spconv, got {backend!r}")
        self.backend = backend
        self.kernel_size = kernel_size
        self.weight = nn.Parameter(
            torch.empty(out_channels, kernel_size, kernel_size, kernel_size, in_channels)
        )
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        _init(self.weight)

    def _bias(self, out: torch.Tensor) -> torch.Tensor:
        return out if self.bias is None else out + self.bias

    def _use_spconv(self, x: SparseTensor) -> bool:
        if self.backend == "torch" or len(x.coords) == 0:
            return False
        if self.backend == "spconv":
            if not spconv_backend.available():
                raise RuntimeError("backend='spconv' needs spconv: pip install 'liftgs[gpu]'")
            return True
        return x.features.is_cuda and spconv_backend.available()


class SubMConv3d(_SparseConvBase):
    """Submanifold conv: output on the input's sites. kernel 3 or 5 (odd)."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 3,
        bias: bool = False,
        backend: str = "auto",
    ):
        if kernel_size % 2 == 0:
            raise ValueError("submanifold kernels must be odd")
        super().__init__(in_channels, out_channels, kernel_size, bias, backend)

    def forward(self, x: SparseTensor) -> SparseTensor:
        if self._use_spconv(x):
            return x.replace(self._bias(spconv_backend.subm_forward(self, x)))
        if not x.features.is_cuda and not torch.is_autocast_enabled("cpu"):
            table, occupancy = submanifold_table(x.coord_set, self.kernel_size)
            if occupancy >= IM2COL_OCCUPANCY:
                flipped = reversed_table(x.coord_set, self.kernel_size)
                return x.replace(self._bias(_Im2colConv.apply(x.features, self.weight, table, flipped)))
        pairs = submanifold_map(x.coord_set, self.kernel_size, x.features.device)
        return x.replace(self._bias(gather_gemm_scatter(x.features, self.weight, pairs, len(x.coords))))


class SparseConv3d(_SparseConvBase):
    """Kernel-2, stride-2 conv: output on floor(p / 2) of the input sites (tensor stride doubles)."""

    def __init__(self, in_channels: int, out_channels: int, bias: bool = False, backend: str = "auto"):
        super().__init__(in_channels, out_channels, 2, bias, backend)

    def forward(self, x: SparseTensor) -> SparseTensor:
        if self._use_spconv(x):
            out = spconv_backend.down_forward(self, x)
            return out.replace(self._bias(out.features))
        coarse, pairs = downsample_map(x.coord_set, x.features.device)
        out = self._bias(gather_gemm_scatter(x.features, self.weight, pairs, len(coarse.coords)))
        return SparseTensor(out, coarse, x.stride * 2, parent=x)


class SparseInverseConv3d(_SparseConvBase):
    """Transposed kernel-2 conv back onto the exact sites of the tensor the matching SparseConv3d read."""

    def __init__(self, in_channels: int, out_channels: int, bias: bool = False, backend: str = "auto"):
        super().__init__(in_channels, out_channels, 2, bias, backend)

    def forward(self, x: SparseTensor) -> SparseTensor:
        if x.parent is None:
            raise ValueError(
                "SparseInverseConv3d needs a tensor made by SparseConv3d (it restores those sites)"
            )
        fine = x.parent
        if self._use_spconv(x):
            out = spconv_backend.inverse_forward(self, x)
            return SparseTensor(self._bias(out), fine.coord_set, fine.stride, fine.parent)
        _, pairs = downsample_map(fine.coord_set, x.features.device)
        out = gather_gemm_scatter(x.features, self.weight, pairs, len(fine.coords), transpose=True)
        return SparseTensor(self._bias(out), fine.coord_set, fine.stride, fine.parent)


class BatchNormReLU(nn.Module):
    """BatchNorm over the sites of the batch, then ReLU (features only; sites unchanged)."""

    def __init__(self, channels: int, momentum: float = 0.1):
        super().__init__()
        self.norm = nn.BatchNorm1d(channels, momentum=momentum)

    def forward(self, x: SparseTensor) -> SparseTensor:
        if len(x.features) == 0:
            return x
        return x.replace(torch.relu(self.norm(x.features)))
