"""Vectorised voxel-grid averaging of coloured points, streaming over frames with bounded memory.

A voxel is the integer cell floor((p - origin) / size). Each occupied voxel keeps the sum of its points'
positions and colours, its point count and, when 2D instance ids are given, a vote count per instance, so
the result is the mean position, mean colour and majority instance of the points that fell into it - the
same centroids as open3d's `voxel_down_sample` for the same origin. No Python loop over points or voxels:
frames are reduced with `np.unique` + `np.bincount` and merged into the running totals the same way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_BITS = 21  # per axis: +-1M voxels, 52 km at 5 cm
_OFFSET = 1 << (_BITS - 1)


def voxel_keys(points: np.ndarray, size: float, origin: np.ndarray) -> np.ndarray:
    """[N,3] points -> [N] int64 packed voxel indices (21 bits per axis)."""
    cell = np.floor((points - origin) / size).astype(np.int64) + _OFFSET
    if cell.size and (cell.min() < 0 or cell.max() >= (1 << _BITS)):
        raise ValueError(f"points span more than {(1 << _BITS) * size:.0f} m from the grid origin")
    return (cell[:, 0] << (2 * _BITS)) | (cell[:, 1] << _BITS) | cell[:, 2]


def key_cells(keys: np.ndarray) -> np.ndarray:
    """[V] packed keys -> [V,3] int64 voxel cells."""
    mask = (1 << _BITS) - 1
    return np.stack([(keys >> (2 * _BITS)) & mask, (keys >> _BITS) & mask, keys & mask], axis=1) - _OFFSET


@dataclass
class VoxelCloud:
    """Occupied voxels: keys [V] int64 (sorted), xyz [V,3] float64 mean, rgb [V,3] float64 mean (0-255),
    count [V] int64 points, instance [V] int32 majority 2D instance id (0 = none), or None without votes."""

    keys: np.ndarray
    xyz: np.ndarray
    rgb: np.ndarray
    count: np.ndarray
    instance: np.ndarray | None


class VoxelAccumulator:
    """Running per-voxel sums. `add` a frame's points, `result()` the averaged cloud at any time.

    Memory: O(occupied voxels + the points buffered since the last merge); merges happen every
    `merge_points` buffered points.
    """

    def __init__(self, size: float, origin: np.ndarray | None = None, merge_points: int = 4_000_000):
        if size <= 0:
            raise ValueError(f"voxel size must be positive, got {size}")
        self.size = float(size)
        self.origin = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64)
        self.merge_points = merge_points
        self.points_added = 0
        self._keys = np.zeros(0, np.int64)
        self._sums = np.zeros((0, 7))  # x, y, z, r, g, b, count
        self._votes_key = np.zeros(0, np.int64)  # voxel key
        self._votes_inst = np.zeros(0, np.int64)
        self._votes_n = np.zeros(0, np.int64)
        self._pending: list[tuple[np.ndarray, np.ndarray, np.ndarray | None]] = []
        self._pending_points = 0
        self.has_votes = False

    def add(self, points: np.ndarray, colors: np.ndarray, instance: np.ndarray | None = None) -> None:
        """points [N,3] world metres, colors [N,3] 0-255, instance [N] int (0 = none) or None."""
        if len(points) == 0:
            return
        if instance is not None:
            self.has_votes = True
        self._pending.append((np.asarray(points, np.float64), np.asarray(colors, np.float64), instance))
        self._pending_points += len(points)
        self.points_added += len(points)
        if self._pending_points >= self.merge_points:
            self._merge()

    def _merge(self) -> None:
        if not self._pending:
            return
        pts = np.concatenate([p for p, _, _ in self._pending])
        cols = np.concatenate([c for _, c, _ in self._pending])
        keys = voxel_keys(pts, self.size, self.origin)
        rows = np.concatenate([pts, cols, np.ones((len(pts), 1))], axis=1)
        if self.has_votes:
            inst = np.concatenate(
                [
                    np.zeros(len(p), np.int64) if i is None else np.asarray(i, np.int64)
                    for p, _, i in self._pending
                ]
            )
            keep = inst > 0
            self._add_votes(keys[keep], inst[keep], np.ones(int(keep.sum()), np.int64))
        self._pending, self._pending_points = [], 0
        all_keys = np.concatenate([self._keys, keys])
        all_rows = np.concatenate([self._sums, rows])
        uniq, inverse = np.unique(all_keys, return_inverse=True)
        sums = np.zeros((len(uniq), 7))
        for col in range(7):
            sums[:, col] = np.bincount(inverse, weights=all_rows[:, col], minlength=len(uniq))
        self._keys, self._sums = uniq, sums

    def _add_votes(self, keys: np.ndarray, inst: np.ndarray, n: np.ndarray) -> None:
        k = np.concatenate([self._votes_key, keys])
        i = np.concatenate([self._votes_inst, inst])
        c = np.concatenate([self._votes_n, n])
        pair = np.stack([k, i], axis=1)
        uniq, inverse = np.unique(pair, axis=0, return_inverse=True)
        self._votes_key, self._votes_inst = uniq[:, 0], uniq[:, 1]
        self._votes_n = np.bincount(inverse.ravel(), weights=c, minlength=len(uniq)).astype(np.int64)

    def result(self) -> VoxelCloud:
        """The averaged cloud of every point added so far (voxels sorted by key)."""
        self._merge()
        count = self._sums[:, 6]
        xyz = self._sums[:, 0:3] / count[:, None]
        rgb = self._sums[:, 3:6] / count[:, None]
        instance = None
        if self.has_votes:
            instance = np.zeros(len(self._keys), np.int32)
            if len(self._votes_key):
                # per voxel, the instance with most votes (ties: the smaller id)
                order = np.lexsort((self._votes_inst, -self._votes_n, self._votes_key))
                k, i = self._votes_key[order], self._votes_inst[order]
                first = np.concatenate([[True], k[1:] != k[:-1]])
                instance[np.searchsorted(self._keys, k[first])] = i[first]
        return VoxelCloud(self._keys.copy(), xyz, rgb, count.astype(np.int64), instance)


def voxelize(
    points: np.ndarray,
    colors: np.ndarray,
    size: float,
    origin: np.ndarray | None = None,
    instance: np.ndarray | None = None,
) -> VoxelCloud:
    """One-shot voxel averaging of [N,3] points with [N,3] colours (and optional [N] instance votes)."""
    acc = VoxelAccumulator(size, origin)
    acc.add(points, colors, instance)
    return acc.result()
