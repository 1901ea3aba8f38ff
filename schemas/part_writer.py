"""One part of a scene built under `.staging/` and committed by one rename (`Store.write_part` opens it,
holding the scene's lock): its arrays checked against schemas.layout, its frame table, and the fence
that stops a writer whose lock was taken (docs/DESIGN.md, "Data contracts: the store")."""

from __future__ import annotations

import os
import uuid
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import zarr

from liftgs.schemas import SCHEMA_VERSION, TOOL_VERSION
from liftgs.schemas.arrays import RowAppender, create_array, fenced
from liftgs.schemas.errors import StoreError
from liftgs.schemas.layout import ATTR_KEY, PART_LAYOUTS
from liftgs.schemas.locks import Lease, LockLostError
from liftgs.schemas.store_files import timestamp

if TYPE_CHECKING:
    from liftgs.schemas.store import Store

WRITER_MARK = ".liftgs-writer"  # in a part writer's staging folder: the token of the lock it writes under


class PartWriter:
    """Builds one part of a scene under `.staging/`; `commit()` makes it visible in one rename.

    Use through `Store.write_part`, which holds the scene's lock for the writer's lifetime. The part is
    staged at `.staging/<scene>~<part>~<hex>/<part>`; the writer folder around it holds WRITER_MARK with
    the lease's token, written once when the folder is made. A new lock holder revokes the folder by
    renaming it away before deleting it; zarr may then re-create the path on this writer's next write
    (it makes missing parents), but never the mark, so `commit` refuses such a folder (see `_fence`).
    """

    def __init__(self, store: Store, scene: str, part: str, folder: Path, lease: Lease, overwrite: bool):
        self.store = store
        self.scene = scene
        self.part = part
        self.folder = folder
        self.staging = folder / part
        self.lease = lease
        self.overwrite = overwrite
        os.mkdir(folder)
        with open(folder / WRITER_MARK, "x") as f:  # plain open: never re-creates a revoked folder
            f.write(lease.token)
        self.group = zarr.open_group(str(self.staging), mode="w")
        self._appenders: dict[str, RowAppender] = {}
        self.frame_rows: list[dict[str, Any]] = []

    def ensure_held(self) -> None:
        """Raise SceneLockLostError once the heartbeat found the scene's lock taken (no I/O): writers call
        it per frame, so a writer that lost its lock stops staging within one frame of finding out."""
        reason = self.lease.lost()
        if reason:
            raise self.store.lock_lost_error(self.scene, reason)

    def _fence(self) -> None:
        """Right before the commit's rename: the lock file still carries our token, and the staging folder
        is the one this writer made (its mark), not one re-created after a new holder revoked ours. Nothing
        is written between this check and the rename, so a revocation after it makes the rename fail."""
        try:
            self.lease.check()
            mark = (self.folder / WRITER_MARK).read_text()
        except LockLostError as exc:
            raise self.store.lock_lost_error(self.scene, str(exc)) from None
        except FileNotFoundError:
            mark = ""
        if mark != self.lease.token:
            raise self.store.lock_lost_error(
                self.scene, f"its staging folder {self.folder} was revoked by the scene's next lock holder"
            )

    def appender(
        self,
        name: str,
        dtype: str,
        row_shape: tuple[int, ...],
        *,
        chunk_rows: int | None = None,
        shard_rows: int | None = None,
    ) -> RowAppender:
        """An array grown by rows (frames, segments, points). Shape [0, *row_shape] until rows arrive."""
        if name in self._appenders:
            return self._appenders[name]
        self._check_layout(name, dtype, 1 + len(row_shape))
        array = create_array(
            self.group, name, (0, *row_shape), dtype, chunk_rows=chunk_rows, shard_rows=shard_rows
        )
        self._appenders[name] = RowAppender(array, fence=self._fence)
        return self._appenders[name]

    def write(self, name: str, data: np.ndarray, dtype: str | None = None) -> None:
        """A whole array at once (offsets, ids, small tables)."""
        self._check_layout(name, dtype or str(np.asarray(data).dtype), np.ndim(data))
        with fenced(self._fence):
            if dtype == "str":
                values = np.asarray([str(v) for v in data], dtype=object)
                array = create_array(self.group, name, (len(values),), "str")
                if len(values):
                    array[:] = values
                return
            data = np.asarray(data, dtype=dtype) if dtype else np.asarray(data)
            array = create_array(self.group, name, data.shape, str(data.dtype))
            if data.size:
                array[...] = data

    def _check_layout(self, name: str, dtype: str, rank: int) -> None:
        """Every array a part holds is in schemas.layout with its dtype and rank: the writer refuses others,
        so what a stage writes and what the readers expect cannot drift apart."""
        layout = PART_LAYOUTS[self.part]
        spec = layout.get(name)
        if spec is None:
            raise StoreError(f"part {self.part!r} has no array {name!r} (schemas.layout: {sorted(layout)})")
        if spec.dtype != dtype or len(spec.shape) != rank:
            raise StoreError(
                f"{self.part}/{name}: writing rank {rank} {dtype}, schemas.layout says "
                f"rank {len(spec.shape)} {spec.dtype}"
            )

    def record_frame(
        self, frame_index: int, frame_id: str, status: str, reason: str = "", seconds: float = 0.0
    ) -> None:
        """One row of this part's frame table (status "ok", "skipped" or "failed")."""
        self.ensure_held()
        self.frame_rows.append(
            {
                "scene": self.scene,
                "part": self.part,
                "frame_index": int(frame_index),
                "frame_id": str(frame_id),
                "status": status,
                "reason": reason,
                "seconds": float(seconds),
            }
        )

    def commit(self, provenance: dict[str, Any]) -> None:
        """Flush, write provenance, write the frame table, then rename the part into its scene: fenced
        right before the rename (a writer that lost the scene's lock raises SceneLockLostError, its frame
        table is removed, nothing committed changes), and a committed part is replaced only when the writer
        was opened with overwrite=True."""
        self.ensure_held()
        for app in self._appenders.values():
            app.flush()
        commit = uuid.uuid4().hex
        self.group.attrs[ATTR_KEY] = {
            "part": self.part,
            "commit": commit,
            "schema_version": SCHEMA_VERSION,
            "tool_version": TOOL_VERSION,
            "committed_at": timestamp(),
            "provenance": provenance,
        }
        table = self.store._write_frame_table(self.scene, self.part, commit, self.frame_rows)
        try:
            self.store._install_part(self.scene, self.part, self.staging, self.overwrite, self._fence)
        except BaseException:
            table.unlink(missing_ok=True)
            raise
