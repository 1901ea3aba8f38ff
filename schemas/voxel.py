"""Vectorised voxel-grid averaging of coloured points, streaming over frames with bounded memory: the rule
fusion builds every scene cloud with, and the one a cloud from another tool is voxelised with before a
query (`cloud_points`), so both reach the model alike.

A voxel is the integer cell floor((p - origin) / size). Each occupied voxel keeps the sum of its points'
positions and colours, its point count and, when 2D instance ids are given, a vote count per instance, so
the result is the mean position, mean colour and majority instance of the points that fell into it - the
same centroids as open3d's `voxel_down_sample` for the same origin. No Python loop over points or voxels:
each batch (a frame) is reduced with run sums + `torch.unique` + `index_add_` (multi-threaded), and the
per-batch voxel rows are merged into the running totals with `np.unique` + `np.bincount`.

The voxel size is fusion's (`FUSION_VOXEL` by default, schemas.provenance's: recorded in each points part's
provenance, `PointsProvenance.voxel`); a model
encodes at the size its training stores were fused at, and `check_voxel` is the one rule by which query,
evaluation and the viewer compare a store's size with a checkpoint's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

# defined beside the provenance that records it (torch-free, for the store's readers); used from here too
from liftgs.schemas.provenance import FUSION_VOXEL as FUSION_VOXEL

_BITS = 21  # per axis: +-1M voxels, 52 km at 5 cm
_OFFSET = 1 << (_BITS - 1)
# key offsets of a voxel itself and its 6 face neighbours (packed keys add per axis without carries)
VOXEL_NEIGHBOURS = (0, 1, -1, 1 << _BITS, -(1 << _BITS), 1 << (2 * _BITS), -(1 << (2 * _BITS)))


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

    Memory: O(occupied voxels + the voxel rows of batches since the last merge); merges happen every
    `merge_points` such rows.
    """

    def __init__(self, size: float, origin: np.ndarray | None = None, merge_points: int = 500_000):
        if size <= 0:
            raise ValueError(f"voxel size must be positive, got {size}")
        self.size = float(size)
        self.origin = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64)
        self.merge_points = merge_points
        self.points_added = 0
        self._keys = np.zeros(0, np.int64)
        self._sums = np.zeros((0, 7))  # x, y, z, r, g, b, count
        self._vote_row = np.zeros(0, np.int64)  # row of the voxel in _keys
        self._vote_id = np.zeros(0, np.int64)
        self._vote_n = np.zeros(0, np.int64)
        # per batch: voxel keys [k], sums [k,7], votes (rows into keys, ids, counts) or None
        self._pending: list[
            tuple[np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray, np.ndarray] | None]
        ] = []
        self._pending_points = 0
        self.has_votes = False

    def add(
        self,
        points: np.ndarray | torch.Tensor,
        colors: np.ndarray | torch.Tensor,
        instance: np.ndarray | torch.Tensor | None = None,
        keep: np.ndarray | torch.Tensor | None = None,
    ) -> None:
        """points [N,3] world metres (finite), colors [N,3] 0-255, instance [N] int (0 = none) or None,
        keep [N] bool or None: the points to add (None: all); the others are read but left out.

        The batch is reduced to its own voxels at once, so what waits for the next merge is one row per
        voxel touched, not one per point."""
        if len(points) == 0:
            return
        self.add_reduced(reduce_batch(points, colors, instance, self.size, self.origin, keep))

    def add_reduced(self, batch: ReducedBatch) -> None:
        """A batch reduced with this accumulator's size and origin: what `add` does after reducing, for
        batches kept to be added to more than one accumulator (fusion's windows)."""
        if batch.votes is not None:
            self.has_votes = True
        self._pending.append((batch.keys, batch.sums, batch.votes))
        self._pending_points += len(batch.keys)
        self.points_added += batch.points
        if self._pending_points >= self.merge_points:
            self._merge()

    def _merge(self) -> None:
        if not self._pending:
            return
        old = len(self._keys)
        uniq, inverse = np.unique(
            np.concatenate([self._keys] + [k for k, _, _ in self._pending]), return_inverse=True
        )
        rows = np.concatenate([self._sums] + [s for _, s, _ in self._pending]).T.copy()
        sums = np.empty((len(uniq), 7))
        for col in range(7):
            sums[:, col] = np.bincount(inverse, weights=rows[col], minlength=len(uniq))
        if self.has_votes:
            # votes live on dense voxel rows: remap the old ones and each batch's, then reduce (row, id) pairs
            parts_row, parts_id, parts_n = [inverse[:old][self._vote_row]], [self._vote_id], [self._vote_n]
            offset = old
            for k, _, votes in self._pending:
                if votes is not None:
                    parts_row.append(inverse[offset + votes[0]])
                    parts_id.append(votes[1])
                    parts_n.append(votes[2])
                offset += len(k)
            self._vote_row, self._vote_id, self._vote_n = _reduce_votes(
                np.concatenate(parts_row), np.concatenate(parts_id), np.concatenate(parts_n)
            )
        self._keys, self._sums = uniq, sums
        self._pending, self._pending_points = [], 0

    def result(self) -> VoxelCloud:
        """The averaged cloud of every point added so far (voxels sorted by key)."""
        self._merge()
        count = self._sums[:, 6]
        xyz = self._sums[:, 0:3] / count[:, None]
        rgb = self._sums[:, 3:6] / count[:, None]
        instance = None
        if self.has_votes:
            instance = np.zeros(len(self._keys), np.int32)
            if len(self._vote_row):
                # per voxel, the instance with most votes (ties: the smaller id)
                order = np.lexsort((self._vote_id, -self._vote_n, self._vote_row))
                row, ids = self._vote_row[order], self._vote_id[order]
                first = np.concatenate([[True], row[1:] != row[:-1]])
                instance[row[first]] = ids[first]
        return VoxelCloud(self._keys.copy(), xyz, rgb, count.astype(np.int64), instance)


@dataclass(frozen=True)
class ReducedBatch:
    """One batch of points reduced to its voxels by `reduce_batch`: keys [V] int64 sorted, sums [V,7]
    float64 = x, y, z, r, g, b, count (a transposed view), votes as (row into keys, id, count) or None,
    and the number of points that went into it."""

    keys: np.ndarray
    sums: np.ndarray
    votes: tuple[np.ndarray, np.ndarray, np.ndarray] | None
    points: int


def reduce_batch(
    points: np.ndarray | torch.Tensor,
    colors: np.ndarray | torch.Tensor,
    votes: np.ndarray | torch.Tensor | None,
    size: float,
    origin: np.ndarray,
    keep: np.ndarray | torch.Tensor | None = None,
) -> ReducedBatch:
    """Reduce one batch of points to its voxels.

    points [N,3] finite, colors [N,3] 0-255, votes [N] int (0 = no vote) or None, keep [N] bool or None
    (the points to reduce; the others are skipped).
    Points in scan order (pixels of a depth image) come in runs of the same voxel: runs are summed with
    one cumulative sum first, so the sort and the scatter work on runs, not on points. Skipped points
    form runs of their own, which are dropped before the sums are read: a depth image is reduced whole,
    without gathering its valid pixels first.
    """
    # channels first ([3, N] rows are contiguous for inputs that are transposed views, as frame_points gives)
    pts_cf = torch.as_tensor(points, dtype=torch.float64).T
    n = pts_cf.shape[1]
    shifted = pts_cf if not np.any(origin) else pts_cf - torch.as_tensor(origin, dtype=torch.float64)[:, None]
    cell = torch.mul(shifted, 1.0 / size).floor_()  # [3,N] float64 integral cells
    # a run ends where the cell (compared as floats: no per-point integer keys), the vote or `keep` changes
    change = torch.ones(n, dtype=torch.bool)
    torch.ne(cell[0, 1:], cell[0, :-1], out=change[1:])
    change[1:] |= cell[1, 1:] != cell[1, :-1]
    change[1:] |= cell[2, 1:] != cell[2, :-1]
    keep_t = None if keep is None else torch.as_tensor(keep, dtype=torch.bool)
    if keep_t is not None:
        change[1:] |= keep_t[1:] != keep_t[:-1]
    vote_t = None
    if votes is not None:
        vote_t = torch.as_tensor(votes).to(torch.int64)
        change[1:] |= vote_t[1:] != vote_t[:-1]
    starts = torch.nonzero(change).squeeze(1)
    ends = torch.cat([starts[1:], torch.tensor([n])])
    if keep_t is not None:  # the skipped points' runs go; the kept runs' ends stay theirs
        kept = torch.nonzero(keep_t[starts]).squeeze(1)
        starts, ends = starts[kept], ends[kept]
    counts = ends - starts
    run_keys = _pack_cells(torch.gather(cell, 1, starts.expand(3, -1)), size)  # every point's cell is a run's
    run_sums = torch.cat([_run_sums(pts_cf, colors, starts, ends), counts.to(torch.float64)[None]])  # [7, R]
    uniq, inverse = torch.unique(run_keys, return_inverse=True)
    sums = torch.zeros(7, len(uniq), dtype=torch.float64).index_add_(1, inverse, run_sums)
    reduced_votes = None
    if vote_t is not None:
        run_vote = vote_t[starts]
        voted = run_vote > 0
        reduced_votes = _reduce_votes(inverse[voted].numpy(), run_vote[voted].numpy(), counts[voted].numpy())
    points_in = n if keep_t is None else int(keep_t.sum())
    return ReducedBatch(uniq.numpy(), sums.numpy().T, reduced_votes, points_in)


def _pack_cells(cell: torch.Tensor, size: float) -> torch.Tensor:
    """[3,R] float64 integral voxel cells -> [R] int64 packed keys (voxel_keys' packing), checked to fit
    its 21 bits per axis."""
    if cell.shape[1]:  # (every point skipped: no runs)
        lo, hi = torch.aminmax(cell)
        if float(lo) < -_OFFSET or float(hi) >= _OFFSET:
            raise ValueError(f"points span more than {_OFFSET * size:.0f} m from the grid origin")
    ints = cell.to(torch.int64).add_(_OFFSET)
    keys = ints[0].bitwise_left_shift_(2 * _BITS)
    keys.bitwise_or_(ints[1].bitwise_left_shift_(_BITS))
    return keys.bitwise_or_(ints[2])


def _run_sums(
    pts_cf: torch.Tensor, colors: np.ndarray | torch.Tensor, starts: torch.Tensor, ends: torch.Tensor
) -> torch.Tensor:
    """[6,R] float64 sums of x, y, z, r, g, b over the runs [starts, ends) (positions into the N points
    [3,N]; colours [N,3] 0-255): differences of cumulative sums. Integer colours are summed in integers
    (exact, and cheaper than float64); other colours in float64."""
    n = pts_cf.shape[1]
    csum = torch.empty(3, n + 1, dtype=torch.float64)
    csum[:, 0] = 0.0
    torch.cumsum(pts_cf, dim=1, out=csum[:, 1:])
    col = torch.as_tensor(colors)
    integer = not col.is_floating_point()
    col_dtype = (torch.int32 if n * 255 < 2**31 else torch.int64) if integer else torch.float64
    ccum = torch.empty(3, n + 1, dtype=col_dtype)
    ccum[:, 0] = 0
    torch.cumsum(col.T, dim=1, dtype=col_dtype, out=ccum[:, 1:])
    at_start, at_end = starts.expand(3, -1), ends.expand(3, -1)
    xyz = torch.gather(csum, 1, at_end) - torch.gather(csum, 1, at_start)
    rgb = (torch.gather(ccum, 1, at_end) - torch.gather(ccum, 1, at_start)).to(torch.float64)
    return torch.cat([xyz, rgb])


def _reduce_votes(
    rows: np.ndarray, ids: np.ndarray, n: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sum vote counts n per (row, id) pair. Returns (rows, ids, counts), each [K] int64."""
    if len(ids) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64)
    base = int(ids.max()) + 1
    pair, inverse = np.unique(rows * base + ids, return_inverse=True)
    return pair // base, pair % base, np.bincount(inverse, weights=n, minlength=len(pair)).astype(np.int64)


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


def cloud_points(cloud: VoxelCloud) -> tuple[np.ndarray, np.ndarray]:
    """The stored form of a voxel cloud (a scene chunk's points): xyz [V,3] float32 metres, rgb [V,3]
    uint8 (the mean colour rounded to the nearest integer)."""
    return cloud.xyz.astype(np.float32), np.clip(np.rint(cloud.rgb), 0, 255).astype(np.uint8)


REBIN_HELP = (
    "Ask a store fused at another voxel size than the model's: the encoder re-bins its points into the "
    "model's voxels (the model never saw that grid in training; refused without this flag)."
)


class VoxelMismatchError(ValueError):
    """A cloud fused at one voxel size asked of a model trained at another; the message names both."""


def check_voxel(found: float, expected: float, source: str, model: str, *, rebin: bool = False) -> str | None:
    """Compare a cloud's fusion voxel size `found` (metres; `source` names the cloud) with the size
    `expected` that the checkpoint `model` was trained at. Equal: None. Different: VoxelMismatchError
    naming both, unless `rebin`, which returns the note to show the user: the encoder then groups the
    cloud's points into its own voxels (answers stay per point of the cloud), which the model never saw
    in training."""
    if abs(found - expected) <= 1e-9 * max(abs(expected), 1.0):
        return None
    said = f"{source}: voxelised at {found:g} m, the model {model} was trained on {expected:g} m voxels"
    if not rebin:
        raise VoxelMismatchError(
            f"{said}; fuse the scans again with liftgs-fuse --voxel {expected:g}, or pass --rebin "
            "(rebin=True) to let the encoder re-bin the points into its voxels"
        )
    return f"{said}: its points re-binned into {expected:g} m voxels by the encoder (--rebin)"
