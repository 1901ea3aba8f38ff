"""The liftgs shard store: a Zarr v3 hierarchy, one group per scene, written atomically part by part.

On disk (`STORE/`):
    zarr.json                      root group; attrs["liftgs"] = {schema_version, tool_version, created_at}
    scenes/<scene>/zarr.json       scene group; attrs["liftgs"] = {scene, source_layout, source_path}
    scenes/<scene>/labels/...      part written by the labeler  (layout: schemas.layout.LABELS)
    scenes/<scene>/points/...      part written by fusion        (layout: schemas.layout.POINTS)
    manifests/scenes/<scene>.json  the scene's manifest row (counts, source) and the commit ids it was
                                   written for; written with each commit, so a commit costs the same in a
                                   store of any size; `Store.scene_table()` assembles the rows on read
    manifests/frames/<scene>.<part>.<commit>.parquet   frame table of one committed part (status and reason
                                   per frame); <commit> is the part's attrs["liftgs"]["commit"]
    caches/<kind>/<scene>.jsonl    answers a resumed job must not ask for again (the labeler's captioner
                                   server replies); appended as they arrive, never part of the hierarchy
    .staging/  .locks/             work in progress and per-scene lock files (schemas.locks); never
                                   part of the hierarchy

Every change is one rename (or link) of something complete, so a kill at any moment leaves the store as it
was before or after that step, and the next writer finishes or undoes it:
- creation: the folders first, then `scenes/zarr.json`, then the root `zarr.json` by `os.link` (which never
  replaces), so a half-created store has no `zarr.json` and two creators cannot wipe each other;
- a part is built under `.staging/<scene>~<part>~<hex>/<part>` and committed by one `os.rename` into its
  scene, onto no existing part unless overwriting; its frame table is
  written first under the part's commit id, so table and part always match;
- replacing a part (`overwrite=True`) moves the old part aside under `.staging/<scene>~<part>~old~...` and
  the new one in; the scene's next lock holder puts the old part back if the new one is not there.
Writers take the scene's lock before anything else and clear the scene's leftovers under it: the scene's
staging folders are revoked (renamed away in one step, then deleted), which fences a writer that lost the
lock while paused (see `PartWriter` and docs/DESIGN.md, "Data contracts: the store", on fencing). Arrays use
the sharding codec (many chunks per file), so a scene is a handful of files rather than one per frame.
"""

from __future__ import annotations

import contextlib
import errno
import glob
import json
import os
import re
import shutil
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
import zarr

from liftgs.schemas import READABLE_SCHEMA_VERSIONS, SCHEMA_VERSION, TOOL_VERSION
from liftgs.schemas.arrays import group_metadata
from liftgs.schemas.errors import (  # re-exported: the store's errors
    SceneLockedError,
    SceneLockLostError,
    StoreError,
    StoreVersionError,
)
from liftgs.schemas.layout import ATTR_KEY, PARTS
from liftgs.schemas.locks import (
    Lease,
    LockHeldError,
    exclusive_lock,
)
from liftgs.schemas.part_writer import PartWriter
from liftgs.schemas.reader import SceneReader
from liftgs.schemas.store_files import (
    atomic_write_bytes,
    check_name,
    dead_scratch,
    publish_once,
    refuse_file_system,
    refuse_symlinks,
    scene_name_problem,
    scratch_name,
    timestamp,
)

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


_HEX32 = re.compile(r"[0-9a-f]{32}")
# a frame table (scene, part, commit) or the temporary file of one being written (group 4)
_MANIFEST_LEFTOVER = re.compile(
    rf"\.?(.+)\.({'|'.join(PARTS)})\.([0-9a-f]{{32}})\.parquet(\.[0-9a-f]{{32}}\.tmp)?"
)


@dataclass(frozen=True)
class SceneLock:
    """Proof that this process took a scene's lock (from `Store.lock_scene`); `write_part(lock=...)`
    writes under it instead of locking again. `lease` says whether it still holds (schemas.locks)."""

    root: Path
    scene: str
    lease: Lease


# the entries of a store's root folder (anything else: not a store, or not only a store)
_STORE_ENTRIES = frozenset({"zarr.json", "scenes", ".staging", ".locks", "manifests"})
SCENE_TABLE_SCHEMA = pa.schema(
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


@dataclass(frozen=True)
class Store:
    """A liftgs store on local disk. Open with `Store.open` (must exist) or `Store.create` (or open)."""

    root: Path

    # ---- opening -------------------------------------------------------------------------------
    @classmethod
    def create(cls, path: str | os.PathLike[str]) -> Store:
        """Open the store at `path`, creating an empty one when the folder is missing, empty or an
        unfinished creation (a killed creator's folders without `zarr.json`). Safe against kills at any
        moment and against other processes creating the same store at the same time."""
        root = Path(path)
        if root.exists() and not root.is_dir():
            raise StoreError(f"{root}: is a file, expected a store folder")
        if (root / "zarr.json").exists() and not _unfinished_creation(root):
            return cls.open(root)
        foreign = (
            sorted(p.name for p in root.iterdir() if p.name not in _STORE_ENTRIES) if root.exists() else []
        )
        if foreign:
            raise StoreError(
                f"{root}: folder exists, is not empty and is not a liftgs store (no zarr.json; it holds "
                f"{', '.join(foreign[:5])}{' ...' if len(foreign) > 5 else ''}); choose a new or empty folder"
            )
        refuse_file_system(root)
        try:
            for sub in (".staging", ".locks", "manifests/frames", "manifests/scenes", "scenes"):
                (root / sub).mkdir(parents=True, exist_ok=True)
            refuse_symlinks(root)
            scratch = root / ".staging"
            publish_once(root / "scenes" / "zarr.json", group_metadata({}, scratch), scratch)
            info = {"schema_version": SCHEMA_VERSION, "tool_version": TOOL_VERSION, "created_at": timestamp()}
            metadata = group_metadata({ATTR_KEY: info}, scratch)
            if _unfinished_creation(root):  # an earlier liftgs's creator was killed after its zarr.json
                atomic_write_bytes(root / "zarr.json", metadata)
            else:
                publish_once(root / "zarr.json", metadata, scratch)  # the loser of a race opens the winner's
        except OSError as exc:
            raise StoreError(f"{root}: cannot create store: {exc}") from exc
        return cls.open(root)

    @classmethod
    def open(cls, path: str | os.PathLike[str], read_only: bool = False) -> Store:
        """Open an existing store; a store of another schema version is a StoreVersionError. read_only:
        create nothing in it (the folders writers need are made by a writable open), for readers such
        as liftgs-view."""
        root = Path(path)
        meta_path = root / "zarr.json"
        if not meta_path.exists():
            raise StoreError(f"{root}: not a liftgs store (no zarr.json)")
        info = _root_info(meta_path)
        if not isinstance(info, dict) or "schema_version" not in info:
            raise StoreError(f"{root}: a Zarr group, but not a liftgs store (no '{ATTR_KEY}' attributes)")
        if info["schema_version"] not in READABLE_SCHEMA_VERSIONS:
            raise StoreVersionError(
                f"{root}: store schema version {info['schema_version']} (written by liftgs "
                f"{info.get('tool_version', '?')}), this liftgs {TOOL_VERSION} reads versions "
                f"{', '.join(map(str, READABLE_SCHEMA_VERSIONS))}; "
                "use the liftgs release that wrote it, or rewrite the store"
            )
        refuse_symlinks(root)
        if read_only:
            return cls(root)
        refuse_file_system(root)
        try:
            for sub in (".staging", ".locks", "manifests/frames", "manifests/scenes"):
                (root / sub).mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StoreError(f"{root}: cannot open store for writing: {exc}") from exc
        return cls(root)

    @property
    def attrs(self) -> dict[str, Any]:
        return json.loads((self.root / "zarr.json").read_text())["attributes"][ATTR_KEY]

    def raise_schema(self, version: int) -> None:
        """Mark the store as needing a reader of at least `version` (one atomic rewrite of the root's
        zarr.json; concurrent writers write the same bytes): called before committing a part that only
        such readers understand."""
        info = self.attrs
        if info["schema_version"] >= version:
            return
        scratch = self.root / ".staging"
        atomic_write_bytes(
            self.root / "zarr.json", group_metadata({ATTR_KEY: {**info, "schema_version": version}}, scratch)
        )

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

    def part_commit(self, scene: str, part: str) -> str | None:
        """The commit id of a committed part ("" for parts written before commit ids), None if absent."""
        path = self.scene_dir(scene) / part / "zarr.json"
        try:
            info = json.loads(path.read_text()).get("attributes", {}).get(ATTR_KEY, {})
        except FileNotFoundError:
            return None
        except (OSError, json.JSONDecodeError) as exc:
            raise StoreError(f"{path}: unreadable part metadata: {exc}") from exc
        return str(info.get("commit", ""))

    def _frame_table_path(self, scene: str, part: str, commit: str) -> Path:
        name = f"{scene}.{part}.{commit}.parquet" if commit else f"{scene}.{part}.parquet"
        return self.root / "manifests" / "frames" / name

    def frame_table(self) -> pa.Table:
        """All frame-table rows of committed parts (columns: FRAME_TABLE_SCHEMA)."""
        tables = []
        for scene in self.scenes():
            for part in PARTS:
                commit = self.part_commit(scene, part)
                path = self._frame_table_path(scene, part, commit) if commit is not None else None
                if path is not None and path.exists():
                    tables.append(pq.read_table(path, schema=FRAME_TABLE_SCHEMA))
        return pa.concat_tables(tables) if tables else FRAME_TABLE_SCHEMA.empty_table()

    def _scene_row_path(self, scene: str) -> Path:
        return self.root / "manifests" / "scenes" / f"{scene}.json"

    def cache_file(self, kind: str, scene: str) -> Path:
        """caches/<kind>/<scene>.jsonl (the folder is made here; the file is the caller's): where a job
        keeps what it must not ask for again when it resumes the scene."""
        check_name(scene, "scene")
        check_name(kind, "cache kind")
        folder = self.root / "caches" / kind
        folder.mkdir(parents=True, exist_ok=True)
        if folder.is_symlink():
            raise StoreError(f"{folder}: is a symlink; the store writes inside its own folders only")
        return folder / f"{scene}.jsonl"

    def _part_commits(self, scene: str) -> dict[str, str | None]:
        return {part: self.part_commit(scene, part) for part in PARTS}

    def _stored_scene_row(self, scene: str) -> dict[str, Any] | None:
        """The scene's manifest row as its last commit wrote it, None when missing or written for other
        commits (a writer killed between its commit and the row, or a store of an older liftgs)."""
        try:
            stored = json.loads(self._scene_row_path(scene).read_text())
        except (OSError, json.JSONDecodeError):
            return None
        if not isinstance(stored, dict) or stored.get("commits") != self._part_commits(scene):
            return None
        row = stored.get("row")
        return row if isinstance(row, dict) and set(row) == set(SCENE_TABLE_SCHEMA.names) else None

    def _write_scene_row(self, scene: str) -> None:
        """Under the scene's lock: write its manifest row (counts from array shapes) for its current
        commits. One small file per scene, so a commit costs the same in a store of 10 or 10,000 scenes."""
        stored = {"commits": self._part_commits(scene), "row": self.scene(scene).summary()}
        atomic_write_bytes(self._scene_row_path(scene), json.dumps(stored).encode())

    def scene_table(self) -> pa.Table:
        """The scene manifest, one row per committed scene (columns: SCENE_TABLE_SCHEMA), assembled from the
        per-scene rows under manifests/scenes/; a missing or stale row is computed from the scene itself."""
        rows = [self._stored_scene_row(name) or self.scene(name).summary() for name in self.scenes()]
        return pa.Table.from_pylist(rows, schema=SCENE_TABLE_SCHEMA)

    def scene_table_problem(self) -> str | None:
        """Which committed scenes have no up-to-date manifest row (the scene table computes those rows on
        every read until a writer's run rewrites them), or None when every row is current."""
        stale = [name for name in self.scenes() if self._stored_scene_row(name) is None]
        if not stale:
            return None
        names = ", ".join(stale[:5]) + (" ..." if len(stale) > 5 else "")
        return f"{self.root / 'manifests' / 'scenes'}: {len(stale)} scene row(s) missing or stale: {names}"

    # ---- writing ---------------------------------------------------------------------------------
    @contextlib.contextmanager
    def lock_scene(self, scene: str, leftovers: tuple[Path, ...] = ()) -> Iterator[SceneLock]:
        """Exclusive, non-blocking lock on one scene: a lock file created with O_EXCL (schemas.locks), free
        at once when its holder on this host dies and after `STALE_AFTER_S` when its host does. The holder
        first finishes or undoes what a killed writer of the scene left (see the module docstring)."""
        check_name(scene, "scene")
        with contextlib.ExitStack() as stack:
            try:
                lease = stack.enter_context(exclusive_lock(self.root / ".locks" / f"{scene}.lock"))
            except LockHeldError as exc:
                raise SceneLockedError(
                    f"{self.root}: scene {scene!r} is being written by another process ({exc})"
                ) from exc
            self._recover_scene(scene, leftovers)
            yield SceneLock(self.root, scene, lease)

    def lock_lost_error(self, scene: str, reason: str) -> SceneLockLostError:
        """The error a writer of `scene` raises once it finds its lock taken (`reason`: how it found out)."""
        return SceneLockLostError(
            f"{self.root}: scene {scene!r}: this writer lost the scene's lock: {reason}. Nothing of this "
            "run was committed for it, and what the scene's new writer commits stands; rerun to write it "
            "again (with --overwrite to replace that writer's part)"
        )

    def _recover_scene(self, scene: str, leftovers: tuple[Path, ...] = ()) -> None:
        """Under the scene's lock: revoke the scene's staging folders (each renamed away in one step, so a
        writer that lost the lock and runs again can no longer commit from it, then deleted with the frame
        table written for it), put back a part that a killed `--overwrite` moved aside before its
        replacement arrived (and delete those whose replacement did arrive), then delete `leftovers` (what
        `recover` found of this scene in the manifests: unfinished temporary files, frame tables of
        commits that never happened) and write the scene's manifest row if it is stale. Only names the
        store makes are touched, and nothing here lists a folder that grows with the store, so a commit
        costs the same at any size."""
        staging = self.root / ".staging"
        mine = sorted(staging.glob(f"{glob.escape(scene)}~*"))
        for folder in [p for p in mine if "~old~" not in p.name]:
            revoked = staging / scratch_name("revoked")
            try:
                os.rename(folder, revoked)
            except FileNotFoundError:
                continue
            self._drop_frame_table_of(scene, revoked)
            shutil.rmtree(revoked, ignore_errors=True)
        for old in [p for p in mine if "~old~" in p.name]:
            part = old.name.split("~")[1]
            target = self.scene_dir(scene) / part
            with contextlib.suppress(FileNotFoundError):
                if part in PARTS and not target.exists() and (old / "zarr.json").exists():
                    os.rename(old, target)
                    continue
                self._drop_frame_table_of(scene, old)
                shutil.rmtree(old, ignore_errors=True)
        for path in leftovers:
            match = _MANIFEST_LEFTOVER.fullmatch(path.name)
            table = (
                match and match[1] == scene and (match[4] or match[3] != self.part_commit(scene, match[2]))
            )
            row = path.name.startswith(f".{scene}.json.") and path.name.endswith(".tmp")
            if table or row:
                path.unlink(missing_ok=True)
        if self.scene_dir(scene).joinpath("zarr.json").exists() and self._stored_scene_row(scene) is None:
            self._write_scene_row(scene)

    def _drop_frame_table_of(self, scene: str, folder: Path) -> None:
        """Delete the frame table written for a staged (or moved-aside) part that is not the committed one
        (`folder`: a part, or a writer folder holding one)."""
        metadata = [folder / "zarr.json", *(folder / part / "zarr.json" for part in PARTS)]
        try:
            found = next(p for p in metadata if p.is_file())
            info = json.loads(found.read_text()).get("attributes", {}).get(ATTR_KEY, {})
        except (StopIteration, OSError, json.JSONDecodeError, AttributeError):
            return
        part, commit = info.get("part"), info.get("commit")
        committed = self.part_commit(scene, part) if part in PARTS else None
        if isinstance(commit, str) and _HEX32.fullmatch(commit) and part in PARTS and commit != committed:
            self._frame_table_path(scene, part, commit).unlink(missing_ok=True)

    def recover(self) -> list[str]:
        """Finish or undo what killed writers left behind, for every scene no process is writing now
        (see `lock_scene`), and delete the creation scratch of dead processes. Every run of a stage starts
        with this (it reads every scene's row, so it is the one step that grows with the store); a store
        that is only read needs none of it. Returns the scenes it looked after."""
        staging = self.root / ".staging"
        scenes: dict[str, list[Path]] = {
            p.name.split("~")[0]: [] for p in staging.iterdir() if not p.name.startswith(".")
        }
        for path in (self.root / "manifests" / "frames").iterdir():
            match = _MANIFEST_LEFTOVER.fullmatch(path.name)
            if match and (match[4] or self.part_commit(match[1], match[2]) != match[3]):
                scenes.setdefault(match[1], []).append(path)
        for path in (self.root / "manifests" / "scenes").iterdir():
            if path.name.startswith(".") and path.name.endswith(".tmp") and ".json." in path.name:
                scenes.setdefault(path.name[1:].rsplit(".json.", 1)[0], []).append(path)
        for name in self.scenes():
            if self._stored_scene_row(name) is None:
                scenes.setdefault(name, [])
        (self.root / "manifests" / "scenes.parquet").unlink(missing_ok=True)  # older liftgs's whole table
        (self.root / ".locks" / "manifest.lock").unlink(missing_ok=True)  # ... and its lock
        looked_after = []
        for scene, leftovers in sorted(scenes.items()):
            if scene_name_problem(scene):
                continue
            try:
                with self.lock_scene(scene, leftovers=tuple(leftovers)):
                    looked_after.append(scene)
            except SceneLockedError:
                continue
        for path in staging.glob(".*~*"):
            if dead_scratch(path.name):
                shutil.rmtree(path) if path.is_dir() else path.unlink(missing_ok=True)
        return looked_after

    @contextlib.contextmanager
    def write_part(
        self,
        scene: str,
        part: str,
        *,
        source_layout: str = "",
        source_path: str = "",
        overwrite: bool = False,
        lock: SceneLock | None = None,
    ) -> Iterator[PartWriter]:
        """Write one part of a scene. Nothing is visible until `writer.commit(provenance)`.

        An exception or a kill before commit leaves the store as it was. A committed part is replaced only
        with overwrite=True; otherwise writing it again is an error (callers skip committed parts). `lock`:
        the scene's lock when the caller holds it already (from `lock_scene`), else it is taken here.
        """
        if part not in PARTS:
            raise StoreError(f"unknown part {part!r}, expected one of {PARTS}")
        if lock is not None and (lock.root != self.root or lock.scene != scene):
            raise StoreError(f"writing scene {scene!r} of {self.root} under the lock of {lock.scene!r}")
        with contextlib.ExitStack() as stack:
            if lock is None:
                lock = stack.enter_context(self.lock_scene(scene))
            self._refuse_replacing(scene, part, overwrite)
            folder = self.root / ".staging" / f"{scene}~{part}~{uuid.uuid4().hex}"
            self._ensure_scene_group(scene, source_layout, source_path)
            writer = PartWriter(self, scene, part, folder, lock.lease, overwrite)
            try:
                yield writer
            finally:
                # this writer's folder, or what zarr re-created at its path after a revocation
                shutil.rmtree(folder, ignore_errors=True)

    def _refuse_replacing(self, scene: str, part: str, overwrite: bool) -> None:
        if self.has_part(scene, part) and not overwrite:
            raise StoreError(
                f"{self.root}: scene {scene!r} already has a committed {part!r} part (pass overwrite / "
                "--overwrite to replace it)"
            )

    def _ensure_scene_group(self, scene: str, source_layout: str, source_path: str) -> None:
        target = self.scene_dir(scene)
        if target.is_symlink():
            raise StoreError(
                f"{target}: is a symlink; liftgs writes a scene only into a real folder inside the store"
            )
        if (target / "zarr.json").exists():
            return
        if target.exists():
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

    def _install_part(
        self, scene: str, part: str, staging: Path, overwrite: bool, fence: Callable[[], None]
    ) -> None:
        """Rename a complete staged part into its scene, `fence()` (raises when this writer lost the lock)
        checked right before. Without `overwrite` the rename goes onto no part at all: a part committed
        meanwhile makes it fail (a rename never replaces a folder that holds files). With `overwrite` an
        existing part is moved aside first and deleted after (put back when the new part cannot follow;
        a kill in between is undone by the scene's next lock holder)."""
        target = self.scene_dir(scene) / part
        old_commit = self.part_commit(scene, part)
        committed_meanwhile = StoreError(
            f"{self.root}: scene {scene!r}: another writer committed its {part!r} part meanwhile; nothing "
            "of this run was committed for it (pass overwrite / --overwrite to replace it)"
        )
        if old_commit is not None and not overwrite:
            raise committed_meanwhile
        fence()
        aside = self.root / ".staging" / f"{scene}~{part}~old~{uuid.uuid4().hex}"
        if old_commit is not None:
            os.rename(target, aside)
        try:
            os.rename(staging, target)
        except OSError as exc:
            if old_commit is not None:
                with contextlib.suppress(OSError):
                    os.rename(aside, target)  # fails only when the scene's next holder put it back first
            if exc.errno == errno.ENOENT:
                why = f"its staging folder {staging.parent} was revoked"
                raise self.lock_lost_error(scene, why) from None
            if exc.errno in (errno.ENOTEMPTY, errno.EEXIST):
                raise committed_meanwhile from None
            raise
        if old_commit is not None:
            self._frame_table_path(scene, part, old_commit).unlink(missing_ok=True)
            shutil.rmtree(aside, ignore_errors=True)
        self._write_scene_row(scene)

    def _write_frame_table(self, scene: str, part: str, commit: str, rows: list[dict[str, Any]]) -> Path:
        table = pa.Table.from_pylist(rows, schema=FRAME_TABLE_SCHEMA)
        sink = pa.BufferOutputStream()
        pq.write_table(table, sink)
        path = self._frame_table_path(scene, part, commit)
        atomic_write_bytes(path, sink.getvalue().to_pybytes())
        return path


def _root_info(meta_path: Path) -> Any:
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise StoreError(f"{meta_path}: unreadable store metadata: {exc}") from exc
    return meta.get("attributes", {}).get(ATTR_KEY) if isinstance(meta, dict) else None


def _unfinished_creation(root: Path) -> bool:
    """A root `zarr.json` without liftgs attributes in a folder holding nothing but the store's own empty
    folders: what an earlier liftgs left when killed while creating a store (it wrote zarr.json first)."""
    try:
        if _root_info(root / "zarr.json") is not None:
            return False
    except StoreError:
        return False
    if any(p.name not in _STORE_ENTRIES for p in root.iterdir()):
        return False
    scenes = root / "scenes"
    return not scenes.is_dir() or all(p.name == "zarr.json" for p in scenes.iterdir())
