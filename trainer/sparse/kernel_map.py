"""Kernel maps: for every kernel offset, the (input row, output row) pairs a sparse convolution connects.

Offset order (shared with the weight layout [out, k, k, k, in]): index (i, j, l) on axes (x, y, z), row
major, i slowest. Submanifold offsets are (i, j, l) - k//2; strided (k = 2) offsets are (i, j, l) in {0, 1}.
Within one offset every output row (and every input row) appears at most once, so per-offset accumulation
has no write conflicts and results do not depend on the thread count.
"""

from __future__ import annotations

import itertools

import torch

from liftgs.trainer.sparse.tensor import CoordinateSet, neighbour_rows, unique_coords

Pairs = list[tuple[torch.Tensor, torch.Tensor]]  # per offset: (input rows [P], output rows [P]) int64


def offsets(kernel: int, centred: bool) -> torch.Tensor:
    """[k^3, 3] int64 kernel offsets in weight order."""
    shift = kernel // 2 if centred else 0
    return torch.tensor(list(itertools.product(range(kernel), repeat=3)), dtype=torch.int64) - shift


def pairs_on(sites: CoordinateSet, key: tuple, pairs: Pairs, device: torch.device | None) -> Pairs:
    """The pairs on `device`, copied there once per coordinate set: maps are built on the CPU, and every
    layer at one resolution shares them (on a GPU, one copy per batch instead of one per layer)."""
    if device is None or device.type == "cpu":
        return pairs
    cache_key = (*key, str(device))
    if cache_key not in sites.maps:
        sites.maps[cache_key] = [(src.to(device), dst.to(device)) for src, dst in pairs]
    return sites.maps[cache_key]


def submanifold_table(sites: CoordinateSet, kernel: int) -> tuple[torch.Tensor, float]:
    """The neighbour table of a submanifold conv (CPU): [N, K] int64, entry (n, k) the row of site n +
    offset k, or N where that site is absent (a zero row appended to the features), and the occupancy
    (present entries / N K). Built once per coordinate set and kernel."""
    key = ("subm-table", kernel)
    if key not in sites.maps:
        rows = neighbour_rows(sites, offsets(kernel, centred=True))  # [K, N], one vectorised lookup
        n = rows.shape[1]
        present = rows >= 0
        table = torch.where(present, rows, n).T.contiguous()
        sites.maps[key] = (table, float(present.sum()) / max(1, present.numel()))
    return sites.maps[key]


def reversed_table(sites: CoordinateSet, kernel: int) -> torch.Tensor:
    """submanifold_table's table with its offsets reversed, [N, K] (offset K-1-k is minus offset k: the
    im2col backward's gather), built once per coordinate set and kernel."""
    key = ("subm-table-reversed", kernel)
    if key not in sites.maps:
        sites.maps[key] = submanifold_table(sites, kernel)[0].flip(1)
    return sites.maps[key]


def submanifold_map(sites: CoordinateSet, kernel: int, device: torch.device | None = None) -> Pairs:
    """Pairs of a submanifold conv: output sites = input sites, input p + offset feeds output p
    (on `device`; built on the CPU from the neighbour table)."""
    key = ("subm", kernel)
    if key not in sites.maps:
        table = submanifold_table(sites, kernel)[0]
        n = table.shape[0]
        by_offset = table.T.reshape(-1)  # [K N], offset-major
        flat = torch.nonzero(by_offset < n).squeeze(1)  # sorted by offset, then output row
        k_index, out_rows = flat // n, flat % n
        counts = torch.bincount(k_index, minlength=table.shape[1]).tolist()
        in_rows = by_offset.index_select(0, flat)
        sites.maps[key] = list(zip(in_rows.split(counts), out_rows.split(counts), strict=True))
    return pairs_on(sites, key, sites.maps[key], device)


def downsample_map(sites: CoordinateSet, device: torch.device | None = None) -> tuple[CoordinateSet, Pairs]:
    """Coarse sites (floor(p / 2) per axis, sorted) and pairs of a kernel-2 stride-2 conv: input p feeds
    output floor(p / 2) through offset p - 2 floor(p / 2) (pairs on `device`; built on the CPU)."""
    key = ("down",)
    if key not in sites.maps:
        fine = sites.coords
        coarse_xyz = torch.div(fine[:, 1:], 2, rounding_mode="floor")
        coarse_all = torch.cat([fine[:, :1], coarse_xyz], 1)
        coarse = CoordinateSet(unique_coords(coarse_all)[0])
        out_rows = coarse.lookup(coarse_all)
        d = fine[:, 1:] - 2 * coarse_xyz  # {0,1}^3
        index = d[:, 0] * 4 + d[:, 1] * 2 + d[:, 2]
        in_rows = torch.arange(len(fine))
        pairs = [(in_rows[index == k], out_rows[index == k]) for k in range(8)]
        sites.maps[key] = (coarse, pairs)
    coarse, pairs = sites.maps[key]
    return coarse, pairs_on(sites, key, pairs, device)
