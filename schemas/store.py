"""The liftgs shard store: a Zarr v3 hierarchy, one group per scene, written atomically part by part.

On disk (`STORE/`):
    zarr.json                      root group; attrs["liftgs"] = {schema_version, tool_version, created_at}
    scenes/<scene>/zarr.json       scene group; attrs["liftgs"] = {scene, source_layout, source_path}
    scenes/<scene>/labels/...      part written by the labeler  (layout: schemas.layout.LABELS)
    scenes/<scene>/points/...      part written by fusion        (layout: schemas.layout.POINTS)
    manifests/scenes.parquet       scene table, rebuilt after every commit
    manifests/frames/<scene>.<part>.parquet   frame table of one part (status and reason per frame)
    .staging/  .locks/             work in progress and per-scene locks; never part of the hierarchy

A part is built under `.staging/` and committed by one `os.rename` into its scene: a killed writer leaves
nothing visible, and the next writer of that scene clears its leftovers. Arrays use the sharding codec
(many chunks per file), so a scene is a handful of files rather than one per frame.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import zarr

from schemas import SCHEMA_VERSION, TOOL_VERSION
from schemas.errors import SceneLockedError, StoreError, StoreVersionError  # re-exported: the store's errors
from schemas.layout import ATTR_KEY, PART_LAYOUTS, PARTS
from schemas.reader import SceneReader

FRAME_TABLE_SCHEMA = pa.schema(
    [
        ("scene", pa.string()),
        ("part", pa.string()),
        ("frame_index", pa.int64()),
        ("frame_id", pa.string()),
        ("status", pa.string()),  # "ok" | "skipped" | "failed"
        ("reason", pa.string()),
        ("seconds", pa.float64()),
    ]
)


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


def _check_name(name: str, what: str) -> None:
    if not name or "/" in name or name.startswith(".") or "~" in name or name.startswith("__"):
        raise StoreError(f"invalid {what} name {name!r}: no '/', '~', leading '.' or '__'")


STORE_FOLDERS = ("scenes", ".staging", ".locks", "manifests", "manifests/frames")


def _refuse_symlinks(root: Path) -> None:
    """The store writes, renames and deletes inside these folders only: a symlink among them would take
    those operations outside the store (the root itself may be a symlink)."""
    for sub in STORE_FOLDERS:
        if (root / sub).is_symlink():
            raise StoreError(
                f"{root / sub}: is a symlink; a store's own folders must be real folders inside it "
                f"(liftgs never writes or deletes through a link). Replace it with the folder it points to."
            )


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _rows_per_chunk(row_shape: tuple[int, ...], itemsize: int, target_bytes: int = 1 << 20) -> int:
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
        chunk_rows = _rows_per_chunk(row_shape, itemsize)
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


class RowAppender:
    """Appends rows to a sharded array, flushing whole shards so each shard file is written once.

    Memory held: at most one shard of rows.
    """

    def __init__(self, array: zarr.Array):
        self.array = array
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
        self.array.resize((start + block.shape[0], *self.array.shape[1:]))
        self.array[start : start + block.shape[0]] = block
        self.rows += block.shape[0]
        self._buffer, self._buffered = [], 0


class PartWriter:
    """Builds one part of a scene under `.staging/`; `commit()` makes it visible in one rename.

    Use through `Store.write_part`, which holds the scene's lock for the writer's lifetime.
    """

    def __init__(self, store: Store, scene: str, part: str, staging: Path):
        self.store = store
        self.scene = scene
        self.part = part
        self.staging = staging
        self.group = zarr.open_group(str(staging), mode="w")
        self._appenders: dict[str, RowAppender] = {}
        self.frame_rows: list[dict[str, Any]] = []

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
        self._appenders[name] = RowAppender(array)
        return self._appenders[name]

    def write(self, name: str, data: np.ndarray, dtype: str | None = None) -> None:
        """A whole array at once (offsets, ids, small tables)."""
        self._check_layout(name, dtype or str(np.asarray(data).dtype), np.ndim(data))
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
        """Flush, write provenance, write the frame table, then rename the part into its scene."""
        for app in self._appenders.values():
            app.flush()
        self.group.attrs[ATTR_KEY] = {
            "part": self.part,
            "schema_version": SCHEMA_VERSION,
            "tool_version": TOOL_VERSION,
            "committed_at": _now(),
            "provenance": provenance,
        }
        self.store._write_frame_table(self.scene, self.part, self.frame_rows)
        self.store._install_part(self.scene, self.part, self.staging)


@dataclass(frozen=True)
class Store:
    """A liftgs store on local disk. Open with `Store.open` (must exist) or `Store.create` (or open)."""

    root: Path

    # ---- opening -------------------------------------------------------------------------------
    @classmethod
    def create(cls, path: str | os.PathLike[str]) -> Store:
        """Open the store at `path`, creating an empty one when the folder is missing or empty."""
        root = Path(path)
        if (root / "zarr.json").exists():
            return cls.open(root)
        if root.exists() and any(root.iterdir()):
            raise StoreError(f"{root}: folder exists, is not empty and is not a liftgs store (no zarr.json)")
        try:
            root.mkdir(parents=True, exist_ok=True)
            group = zarr.open_group(str(root), mode="w")
            group.attrs[ATTR_KEY] = {
                "schema_version": SCHEMA_VERSION,
                "tool_version": TOOL_VERSION,
                "created_at": _now(),
            }
            zarr.open_group(str(root / "scenes"), mode="w")
            for sub in (".staging", ".locks", "manifests/frames"):
                (root / sub).mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StoreError(f"{root}: cannot create store: {exc}") from exc
        return cls(root)

    @classmethod
    def open(cls, path: str | os.PathLike[str]) -> Store:
        """Open an existing store; a store of another schema version is a StoreVersionError."""
        root = Path(path)
        meta_path = root / "zarr.json"
        if not meta_path.exists():
            raise StoreError(f"{root}: not a liftgs store (no zarr.json)")
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise StoreError(f"{meta_path}: unreadable store metadata: {exc}") from exc
        info = meta.get("attributes", {}).get(ATTR_KEY)
        if not isinstance(info, dict) or "schema_version" not in info:
            raise StoreError(f"{root}: a Zarr group, but not a liftgs store (no '{ATTR_KEY}' attributes)")
        if info["schema_version"] != SCHEMA_VERSION:
            raise StoreVersionError(
                f"{root}: store schema version {info['schema_version']} (written by liftgs "
                f"{info.get('tool_version', '?')}), this liftgs {TOOL_VERSION} reads version "
                f"{SCHEMA_VERSION}; "
                "use the liftgs release that wrote it, or rewrite the store"
            )
        for sub in (".staging", ".locks", "manifests/frames"):
            (root / sub).mkdir(parents=True, exist_ok=True)
        _refuse_symlinks(root)
        return cls(root)

    @property
    def attrs(self) -> dict[str, Any]:
        return json.loads((self.root / "zarr.json").read_text())["attributes"][ATTR_KEY]

    # ---- listing and reading -------------------------------------------------------------------
    def scene_dir(self, scene: str) -> Path:
        return self.root / "scenes" / scene

    def scenes(self) -> list[str]:
        """Names of scenes with at least one committed part, sorted."""
        base = self.root / "scenes"
        if not base.is_dir():
            return []
        return sorted(
            p.name
            for p in base.iterdir()
            if (p / "zarr.json").exists() and any(self.has_part(p.name, part) for part in PARTS)
        )

    def has_part(self, scene: str, part: str) -> bool:
        return (self.scene_dir(scene) / part / "zarr.json").exists()

    def scene(self, scene: str) -> SceneReader:
        if not (self.scene_dir(scene) / "zarr.json").exists():
            raise StoreError(
                f"{self.root}: no scene {scene!r} (scenes: {', '.join(self.scenes()) or 'none'})"
            )
        return SceneReader(self.scene_dir(scene), scene)

    def frame_table(self) -> pa.Table:
        """All frame-table rows of committed parts (columns: FRAME_TABLE_SCHEMA)."""
        tables = []
        for path in sorted((self.root / "manifests" / "frames").glob("*.parquet")):
            scene, _, part = path.stem.rpartition(".")
            if self.has_part(scene, part):
                tables.append(pq.read_table(path, schema=FRAME_TABLE_SCHEMA))
        return pa.concat_tables(tables) if tables else FRAME_TABLE_SCHEMA.empty_table()

    def scene_table(self) -> pa.Table:
        """The scene manifest (one row per scene), as last rebuilt after a commit."""
        path = self.root / "manifests" / "scenes.parquet"
        if not path.exists():
            return self._scene_rows_table()
        return pq.read_table(path)

    # ---- writing ---------------------------------------------------------------------------------
    @contextlib.contextmanager
    def lock_scene(self, scene: str) -> Iterator[None]:
        """Exclusive, non-blocking lock on one scene (released when the process dies)."""
        _check_name(scene, "scene")
        path = self.root / ".locks" / f"{scene}.lock"
        fd = os.open(path, os.O_CREAT | os.O_RDWR, 0o644)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError as exc:
                raise SceneLockedError(
                    f"{self.root}: scene {scene!r} is being written by another process"
                ) from exc
            for leftover in (self.root / ".staging").glob(f"{scene}~*"):
                shutil.rmtree(leftover, ignore_errors=True)
            yield
        finally:
            os.close(fd)

    @contextlib.contextmanager
    def write_part(
        self,
        scene: str,
        part: str,
        *,
        source_layout: str = "",
        source_path: str = "",
        overwrite: bool = False,
    ) -> Iterator[PartWriter]:
        """Write one part of a scene. Nothing is visible until `writer.commit(provenance)`.

        An exception or a kill before commit leaves the store as it was. A committed part is replaced only
        with overwrite=True; otherwise writing it again is an error (callers skip committed parts).
        """
        if part not in PARTS:
            raise StoreError(f"unknown part {part!r}, expected one of {PARTS}")
        with self.lock_scene(scene):
            if self.has_part(scene, part) and not overwrite:
                raise StoreError(f"{self.root}: scene {scene!r} already has a committed {part!r} part")
            staging = self.root / ".staging" / f"{scene}~{part}~{uuid.uuid4().hex}"
            self._ensure_scene_group(scene, source_layout, source_path)
            writer = PartWriter(self, scene, part, staging)
            try:
                yield writer
            finally:
                if staging.exists():
                    shutil.rmtree(staging, ignore_errors=True)

    def _ensure_scene_group(self, scene: str, source_layout: str, source_path: str) -> None:
        target = self.scene_dir(scene)
        if target.is_symlink():
            raise StoreError(
                f"{target}: is a symlink; liftgs writes a scene only into a real folder inside the store"
            )
        if (target / "zarr.json").exists():
            return
        if target.exists() or target.is_symlink():
            # The store makes a scene group with one rename of a complete staging folder, so this is not
            # the store's: never delete what the store did not create.
            raise StoreError(
                f"{target}: exists but is not a liftgs scene group (no zarr.json), so liftgs did not create "
                "it and will not delete it; move it out of the store's scenes/ folder and rerun"
            )
        staging = self.root / ".staging" / f"{scene}~group~{uuid.uuid4().hex}"
        group = zarr.open_group(str(staging), mode="w")
        group.attrs[ATTR_KEY] = {"scene": scene, "source_layout": source_layout, "source_path": source_path}
        os.rename(staging, target)

    def _install_part(self, scene: str, part: str, staging: Path) -> None:
        target = self.scene_dir(scene) / part
        if target.exists():
            trash = self.root / ".staging" / f"{scene}~trash~{uuid.uuid4().hex}"
            os.rename(target, trash)
            os.rename(staging, target)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.rename(staging, target)
        self.rebuild_scene_table()

    def _write_frame_table(self, scene: str, part: str, rows: list[dict[str, Any]]) -> None:
        table = pa.Table.from_pylist(rows, schema=FRAME_TABLE_SCHEMA)
        sink = pa.BufferOutputStream()
        pq.write_table(table, sink)
        _atomic_write_bytes(
            self.root / "manifests" / "frames" / f"{scene}.{part}.parquet", sink.getvalue().to_pybytes()
        )

    def _scene_rows_table(self) -> pa.Table:
        rows = []
        for name in self.scenes():
            reader = SceneReader(self.scene_dir(name), name)
            rows.append(reader.summary())
        schema = pa.schema(
            [
                ("scene", pa.string()),
                ("source_layout", pa.string()),
                ("source_path", pa.string()),
                ("has_labels", pa.bool_()),
                ("has_points", pa.bool_()),
                ("frames", pa.int64()),
                ("segments", pa.int64()),
                ("points", pa.int64()),
                ("chunks", pa.int64()),
            ]
        )
        return pa.Table.from_pylist(rows, schema=schema)

    def rebuild_scene_table(self) -> None:
        """Rewrite manifests/scenes.parquet from the committed scenes (under a store-wide lock)."""
        fd = os.open(self.root / ".locks" / "manifest.lock", os.O_CREAT | os.O_RDWR, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            sink = pa.BufferOutputStream()
            pq.write_table(self._scene_rows_table(), sink)
            _atomic_write_bytes(self.root / "manifests" / "scenes.parquet", sink.getvalue().to_pybytes())
        finally:
            os.close(fd)
