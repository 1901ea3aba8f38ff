"""Arrays of the store (schemas.store builds on them): Zarr v3 arrays chunked by rows and sharded, grown
row by row with whole shards written once, and the fence a staged write runs under."""

from __future__ import annotations

import contextlib
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from liftgs.schemas.errors import StoreError
from liftgs.schemas.store_files import scratch_name


def group_metadata(attrs: dict[str, Any], scratch: Path) -> bytes:
    """The bytes of a Zarr v3 group's zarr.json with `attrs`, as zarr itself writes them."""
    folder = scratch / scratch_name("group")
    try:
        group = zarr.open_group(str(folder), mode="w")
        group.attrs.update(attrs)
        return (folder / "zarr.json").read_bytes()
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def rows_per_chunk(row_shape: tuple[int, ...], itemsize: int, target_bytes: int = 1 << 20) -> int:
    row_bytes = max(1, int(np.prod(row_shape, dtype=np.int64)) * itemsize)
    return int(max(1, target_bytes // row_bytes))


def create_array(
    group: zarr.Group,
    name: str,
    shape: tuple[int, ...],
    dtype: str,
    *,
    chunk_rows: int | None = None,
    shard_rows: int | None = None,
) -> zarr.Array:
    """Create a row-major array whose first axis is chunked by rows and sharded.

    Per-frame arrays use chunk_rows=1 so one frame is read without touching its neighbours; rows are
    grouped into shard files of `shard_rows` chunks.
    """
    row_shape = tuple(int(s) for s in shape[1:])
    if dtype == "str":
        return group.create_array(name, shape=shape, dtype=str, chunks=(max(1, shape[0]),))
    itemsize = np.dtype(dtype).itemsize
    if chunk_rows is None:
        chunk_rows = rows_per_chunk(row_shape, itemsize)
    if shard_rows is None:
        shard_rows = chunk_rows * 64
    shard_rows = max(chunk_rows, (shard_rows // chunk_rows) * chunk_rows)
    chunks = (chunk_rows, *row_shape)
    shards = (shard_rows, *row_shape)
    return group.create_array(
        name,
        shape=shape,
        dtype=dtype,
        chunks=tuple(max(1, c) for c in chunks),
        shards=tuple(max(1, c) for c in shards),
        fill_value=0,
    )


@contextlib.contextmanager
def fenced(fence: Callable[[], None] | None) -> Iterator[None]:
    """A staged write under a writer's fence: when the write finds part of its path gone (the scene's next
    lock holder renamed the staging folder away between zarr making a file's parent and opening the
    file), `fence` raises SceneLockLostError, which is what to say; never a raw FileNotFoundError."""
    try:
        yield
    except FileNotFoundError:
        if fence is not None:
            fence()
        raise


class RowAppender:
    """Appends rows to a sharded array, flushing whole shards so each shard file is written once.

    Memory held: at most one shard of rows.
    """

    def __init__(self, array: zarr.Array, fence: Callable[[], None] | None = None):
        """fence: called when a write finds part of its path gone (raises SceneLockLostError when the
        scene's next lock holder revoked this writer's staging folder mid-write)."""
        self.array = array
        self.fence = fence
        self.shard_rows = array.shards[0] if array.shards else array.chunks[0]
        self.rows = 0
        self._buffer: list[np.ndarray] = []
        self._buffered = 0

    def append(self, rows: np.ndarray) -> None:
        """rows: [k, *row_shape] of the array's dtype."""
        rows = np.asarray(rows, dtype=self.array.dtype)
        if rows.shape[1:] != self.array.shape[1:]:
            raise StoreError(
                f"{self.array.path}: rows of shape {rows.shape[1:]}, expected {self.array.shape[1:]}"
            )
        self._buffer.append(rows)
        self._buffered += rows.shape[0]
        if self._buffered >= self.shard_rows:
            self.flush()

    def flush(self) -> None:
        if not self._buffered:
            return
        block = np.concatenate(self._buffer, axis=0)
        start = self.rows
        with fenced(self.fence):
            self.array.resize((start + block.shape[0], *self.array.shape[1:]))
            self.array[start : start + block.shape[0]] = block
        self.rows += block.shape[0]
        self._buffer, self._buffered = [], 0
