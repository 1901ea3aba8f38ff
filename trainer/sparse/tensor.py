"""Sparse voxel tensors: integer coordinates (batch, x, y, z) with features, and their kernel maps.

Coordinates are hashed into one int64 per site (16 bits for the batch index, 16 per axis, offset so
negative coordinates work) and looked up by binary search in the sorted keys: vectorised, deterministic.
Kernel maps are cached on the coordinate set, so the layers of one resolution share them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

_AXIS_BITS = 16
_AXIS_OFFSET = 1 << (_AXIS_BITS - 1)
DENSE_LIMIT = 1 << 25  # cells of a direct-address lookup table (256 MB of int64 at most)


def hash_coords(coords: torch.Tensor) -> torch.Tensor:
    """[N,4] int64 (batch, x, y, z), |x|,|y|,|z| < 32768, 0 <= batch < 32768 -> [N] int64 keys."""
    c = coords.to(torch.int64)
    xyz = c[:, 1:] + _AXIS_OFFSET
    if len(c) and (int(xyz.min()) < 0 or int(xyz.max()) >= (1 << _AXIS_BITS) or int(c[:, 0].min()) < 0):
        raise ValueError("voxel coordinates must lie within +-32767 and batch indices be >= 0")
    return (
        (c[:, 0] << (3 * _AXIS_BITS))
        | (xyz[:, 0] << (2 * _AXIS_BITS))
        | (xyz[:, 1] << _AXIS_BITS)
        | xyz[:, 2]
    )


def unique_coords(coords: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """[N,4] int64 (batch, x, y, z), in hash_coords' range -> (the distinct rows [U,4] int64, sorted
    lexicographically, and the row of each input among them [N] int64): torch.unique(coords, dim=0,
    return_inverse=True), through one int64 key per row (the keys sort as the rows do): a 1-D unique,
    79x faster on the CPU than unique over rows at 200k points (benchmarks/bench_sparse.py)."""
    keys, inverse = torch.unique(hash_coords(coords), return_inverse=True)
    mask = (1 << _AXIS_BITS) - 1
    rows = torch.stack(
        [
            keys >> (3 * _AXIS_BITS),
            ((keys >> (2 * _AXIS_BITS)) & mask) - _AXIS_OFFSET,
            ((keys >> _AXIS_BITS) & mask) - _AXIS_OFFSET,
            (keys & mask) - _AXIS_OFFSET,
        ],
        dim=1,
    )
    return rows, inverse


@dataclass
class CoordinateSet:
    """One set of active sites: coords [N,4] int64, their sorted keys and the permutation that sorts them,
    plus cached kernel maps {(kind, kernel, ...): list of (in_index, out_index) per kernel offset}."""

    coords: torch.Tensor
    keys_sorted: torch.Tensor = field(init=False)
    order: torch.Tensor = field(init=False)
    maps: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        keys = hash_coords(self.coords)
        self.keys_sorted, self.order = torch.sort(keys)
        if len(keys) > 1 and bool((self.keys_sorted[1:] == self.keys_sorted[:-1]).any()):
            raise ValueError("duplicate voxel coordinates: voxelise (average per voxel) before convolving")

    def lookup(self, coords: torch.Tensor) -> torch.Tensor:
        """[M,4] coords -> [M] int64 row of each site in this set, -1 where absent (binary search)."""
        if len(self.keys_sorted) == 0:
            return torch.full((len(coords),), -1, dtype=torch.int64)
        keys = hash_coords(coords)
        pos = torch.searchsorted(self.keys_sorted, keys).clamp(max=len(self.keys_sorted) - 1)
        found = self.keys_sorted[pos] == keys
        return torch.where(found, self.order[pos], torch.full_like(pos, -1))


def neighbour_rows(sites: CoordinateSet, offsets: torch.Tensor) -> torch.Tensor:
    """[K,3] xyz offsets -> [K,N] row of site n shifted by offset k in `sites`, -1 where absent.

    Fast path: a direct-address table over the sites' bounding box grown by the largest offset, so every
    shifted site falls inside it and the lookup is one gather of [K,N] linear indices."""
    n = len(sites.coords)
    if n == 0:
        return torch.zeros(len(offsets), 0, dtype=torch.int64)
    pad = int(offsets.abs().max()) if len(offsets) else 0
    key = ("table", pad)
    if key not in sites.maps:
        lo = sites.coords.min(0).values - torch.tensor([0, pad, pad, pad])
        extent = sites.coords.max(0).values + torch.tensor([0, pad, pad, pad]) - lo + 1
        cells = int(torch.prod(extent))
        if cells <= DENSE_LIMIT:
            strides = torch.tensor([extent[1] * extent[2] * extent[3], extent[2] * extent[3], extent[3], 1])
            lin = ((sites.coords - lo) * strides).sum(1)
            table = torch.full((cells,), -1, dtype=torch.int64)
            table[lin] = torch.arange(n)
            sites.maps[key] = (table, lin, strides)
        else:
            sites.maps[key] = None
    packed = sites.maps[key]
    if packed is None:  # huge extent: hashed binary search
        shifted = sites.coords[None].expand(len(offsets), n, 4).clone()
        shifted[..., 1:] += offsets[:, None, :]
        return sites.lookup(shifted.reshape(-1, 4)).reshape(len(offsets), n)
    table, lin, strides = packed
    delta = (offsets * strides[1:]).sum(1)
    # index_select, not table[...]: advanced indexing is several times slower on the CPU
    return table.index_select(0, (lin[None, :] + delta[:, None]).reshape(-1)).reshape(len(offsets), n)


@dataclass
class SparseTensor:
    """features [N,C] on the sites of `coord_set` (coords [N,4] = batch, x, y, z in units of `stride`
    input voxels). `parent` links a strided tensor to the finer one it came from (for inverse convs)."""

    features: torch.Tensor
    coord_set: CoordinateSet
    stride: int = 1
    parent: SparseTensor | None = None

    @property
    def coords(self) -> torch.Tensor:
        return self.coord_set.coords

    def replace(self, features: torch.Tensor) -> SparseTensor:
        """Same sites, new features [N,C']."""
        return SparseTensor(features, self.coord_set, self.stride, self.parent)

    @classmethod
    def from_coords(cls, coords: torch.Tensor, features: torch.Tensor) -> SparseTensor:
        if len(coords) != len(features):
            raise ValueError(f"{len(coords)} coordinates but {len(features)} feature rows")
        return cls(features, CoordinateSet(coords.to(torch.int64)))


def collate(clouds: list[tuple[torch.Tensor, torch.Tensor]]) -> tuple[SparseTensor, torch.Tensor]:
    """Offset-based batching: clouds [(coords [Ni,3] int, features [Ni,C])] -> (SparseTensor with batch index
    b prepended, offsets [B+1] int64 cumulative site counts; cloud b is rows offsets[b]:offsets[b+1])."""
    coords = [
        torch.cat([torch.full((len(c), 1), b, dtype=torch.int64), c.to(torch.int64)], 1)
        for b, (c, _) in enumerate(clouds)
    ]
    counts = torch.tensor([len(c) for c, _ in clouds], dtype=torch.int64)
    offsets = torch.cat([torch.zeros(1, dtype=torch.int64), torch.cumsum(counts, 0)])
    feats = torch.cat([f for _, f in clouds]) if clouds else torch.zeros(0, 0)
    all_coords = torch.cat(coords) if coords else torch.zeros(0, 4, dtype=torch.int64)
    return SparseTensor.from_coords(all_coords, feats), offsets
