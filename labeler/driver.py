"""One per-scene driver for the labeler's stages (labeling and fusion): for each scan folder, take the
scene's lock first, skip a scene whose part is committed (unless overwriting, and checked again under the
lock), run the stage under the lock, and turn another writer's lock into a skip, an unreadable scan into a
skip (on_error="skip") or a stop ("fail"), and a failed write into an error that says committed scenes are
intact."""

from __future__ import annotations

import errno
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Generic, TypeVar

from tqdm import tqdm

from labeler.scans import FrameError, OnError, ScanError
from schemas.store import SceneLock, SceneLockedError, Store

T = TypeVar("T")


class SceneWriteError(Exception):
    """Writing a scene into the store failed (full disk, permissions); committed scenes are intact."""


class SceneFailedError(Exception):
    """A scan could not be read (a ScanError, or a FrameError under on_error="fail"): the job stops there;
    committed scenes are intact."""


@dataclass
class DriverSummary(Generic[T]):
    """What a stage did over its scenes: the per-scene results of those it ran, the scenes already
    committed (skipped), those another process was writing (skipped) and the scans that could not be read
    (skipped under on_error="skip": (scene, reason))."""

    done: list[T] = field(default_factory=list)
    already: int = 0
    locked: int = 0
    unreadable: list[tuple[str, str]] = field(default_factory=list)

    def skipped_text(self) -> str:
        """The summary's words for the skipped scenes."""
        text = f"{self.already} already done, {self.locked} locked elsewhere"
        if self.unreadable:
            text += f", {len(self.unreadable)} unreadable: " + "; ".join(
                f"{n}: {r}" for n, r in self.unreadable
            )
        return text


_WRITE_ADVICE = {
    errno.ENOSPC: "free space",
    errno.EDQUOT: "free space (or raise the disk quota)",
    errno.EACCES: "fix the store's permissions",
    errno.EPERM: "fix the store's permissions",
    errno.EROFS: "write to a store on a writable file system",
    errno.ENAMETOOLONG: "use a shorter store path",
}


def run_scenes(
    folders: list[Path],
    store: Store,
    part: str,
    stage: Callable[[Path, SceneLock], T],
    *,
    overwrite: bool = False,
    on_error: OnError = "skip",
    log: Callable[[str], None] = lambda _: None,
) -> DriverSummary[T]:
    """Run `stage(folder, lock)` under the scene's lock for every scan folder whose `part` is not yet
    committed. A ScanError skips the scene (on_error="skip") or becomes SceneFailedError ("fail"), as does a
    FrameError (which stages raise only under "fail"); an OSError becomes SceneWriteError."""
    summary: DriverSummary[T] = DriverSummary()
    recovered = store.recover()
    if recovered:
        log(f"{store.root}: finished or undid what killed runs left in {len(recovered)} scene(s)")
    if store.refresh_scene_table():
        log(f"{store.root}: manifests/scenes.parquet was stale (a killed run); rebuilt it")
    for folder in tqdm(folders, desc="scenes", unit="scene", disable=len(folders) < 2):
        if store.has_part(folder.name, part) and not overwrite:
            summary.already += 1
            continue
        try:
            with store.lock_scene(folder.name) as lock:
                if store.has_part(folder.name, part) and not overwrite:  # committed while we waited
                    summary.already += 1
                    continue
                summary.done.append(stage(folder, lock))
        except SceneLockedError as exc:
            log(f"  {folder.name}: skipped, {exc}")
            summary.locked += 1
        except ScanError as exc:
            if on_error == "fail":
                raise SceneFailedError(str(exc)) from exc
            log(f"  {folder.name}: skipped, {exc}")
            summary.unreadable.append((folder.name, str(exc)))
        except FrameError as exc:
            raise SceneFailedError(str(exc)) from exc
        except OSError as exc:
            raise SceneWriteError(
                f"writing {folder.name} into {store.root} failed: {exc}. Committed scenes are intact; "
                f"{_WRITE_ADVICE.get(exc.errno or 0, 'fix the cause')} and rerun to resume."
            ) from exc
    return summary
