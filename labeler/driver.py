"""One per-scene driver for the labeler's stages (labeling and fusion): for each scan folder, take the
scene's lock first, skip a scene whose part is committed (unless overwriting, and checked again under the
lock), run the stage under the lock, and turn another writer's lock into a skip, an unreadable scan into a
skip (on_error="skip") or a stop ("fail"), a stage that gave up on a scene (SceneGaveUpError) or a lock
lost to another writer (SceneLockLostError) into a failed scene, and a failed write into an error that
says committed scenes are intact.

Exit status of the CLIs built on it (`DriverSummary.exit_code`): 0 when some scene that needed work was
written, or none needed any; 1 when every scene that needed work failed (unreadable, gave up, lost its
lock, or given up on Ray); errors that stop the job have their own codes (see each CLI's --help)."""

from __future__ import annotations

import errno
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Generic, Protocol, TypeVar

from tqdm import tqdm

from liftgs.labeler.scans import FrameError, OnError, ScanError
from liftgs.schemas.locks import LockLostError
from liftgs.schemas.store import SceneLock, SceneLockedError, SceneLockLostError, Store

T = TypeVar("T")


class FrameProgress(Protocol):
    """What a stage reports each processed frame to (a tqdm bar, or a Ray actor's FrameCounter)."""

    def update(self, n: int = 1) -> object: ...


class FrameCounter:
    """Frames processed so far in the current scene: the count a Ray driver reads while a scene runs."""

    def __init__(self) -> None:
        self.value = 0

    def update(self, n: int = 1) -> None:
        self.value += n

    def reset(self) -> None:
        self.value = 0


class SceneWriteError(Exception):
    """Writing a scene into the store failed (full disk, permissions); committed scenes are intact."""


class SceneGaveUpError(Exception):
    """A stage could not produce a scene's part although its scan was read (e.g. the captioner answered
    none of its frames): nothing was committed for the scene, the job goes on with the others. The message
    is the cause, without the scene's name (the summary names it)."""


class SceneFailedError(Exception):
    """A scan could not be read (a ScanError, or a FrameError under on_error="fail"): the job stops there;
    committed scenes are intact."""


@dataclass
class DriverSummary(Generic[T]):
    """What a stage did over its scenes: the per-scene results of those it ran, the scenes already
    committed (skipped), those another process was writing (skipped), the scans that could not be read
    (skipped under on_error="skip": (scene, reason)) and, on Ray, the scenes given up after their retries
    (scene, reason)."""

    done: list[T] = field(default_factory=list)
    already: int = 0
    locked: int = 0
    unreadable: list[tuple[str, str]] = field(default_factory=list)
    failed: list[tuple[str, str]] = field(default_factory=list)  # (scene, reason): gave up after retries

    def add(self, outcome: SceneOutcome[T], log: Callable[[str], None]) -> None:
        if outcome.status == "done":
            self.done.append(outcome.result)  # type: ignore[arg-type]
        elif outcome.status == "already":
            self.already += 1
        elif outcome.status == "locked":
            log(f"  {outcome.scene}: skipped, {outcome.reason}")
            self.locked += 1
        elif outcome.status == "failed":
            log(f"  {outcome.scene}: failed, {outcome.reason}")
            self.failed.append((outcome.scene, outcome.reason))
        else:
            log(f"  {outcome.scene}: skipped, {outcome.reason}")
            self.unreadable.append((outcome.scene, outcome.reason))

    def skipped_text(self) -> str:
        """The summary's words for the skipped and failed scenes (each scene's name and cause once)."""
        text = f"{self.already} already done, {self.locked} locked elsewhere"
        for label, scenes in (("unreadable", self.unreadable), ("failed", self.failed)):
            if scenes:
                text += f", {len(scenes)} {label}: " + "; ".join(
                    f"{n}: {r.removeprefix(f'{n}: ')}" for n, r in scenes
                )
        return text

    def exit_code(self) -> int:
        """1 when every scene that needed work failed (none written, at least one unreadable or failed),
        else 0: a script sees failure when a run wrote nothing it was asked for."""
        return 1 if not self.done and (self.unreadable or self.failed) else 0


_WRITE_ADVICE = {
    errno.ENOSPC: "free space",
    errno.EDQUOT: "free space (or raise the disk quota)",
    errno.EACCES: "fix the store's permissions",
    errno.EPERM: "fix the store's permissions",
    errno.EROFS: "write to a store on a writable file system",
    errno.ENAMETOOLONG: "use a shorter store path",
}


@dataclass(frozen=True)
class SceneOutcome(Generic[T]):
    """What happened to one scene: "done" (with the stage's result), "already" (its part was committed),
    "locked" (another process is writing it), "unreadable" (a ScanError under on_error="skip") or
    "failed" (the stage gave up, or the lock was lost to another writer); `reason` says why for the last
    three."""

    scene: str
    status: str
    result: T | None = None
    reason: str = ""


def run_scene(
    folder: Path,
    store: Store,
    part: str,
    stage: Callable[[Path, SceneLock], T],
    *,
    overwrite: bool = False,
    on_error: OnError = "skip",
) -> SceneOutcome[T]:
    """Run `stage(folder, lock)` under the scene's lock unless its `part` is committed (checked before and
    again under the lock). A ScanError is an "unreadable" outcome (on_error="skip") or SceneFailedError
    ("fail"), as is a FrameError (which stages raise only under "fail"); SceneGaveUpError and a lost lock
    are "failed" outcomes; an OSError is SceneWriteError (unless the lock was lost: then the OSError is
    what the revocation of this writer's staging folder did to it, and the outcome is "failed")."""
    name = folder.name
    if store.has_part(name, part) and not overwrite:
        return SceneOutcome(name, "already")
    try:
        with store.lock_scene(name) as lock:
            if store.has_part(name, part) and not overwrite:  # committed while we waited
                return SceneOutcome(name, "already")
            try:
                return SceneOutcome(name, "done", stage(folder, lock))
            except OSError:
                lock.lease.check()  # a LockLostError explains the OSError
                raise
    except SceneLockedError as exc:
        return SceneOutcome(name, "locked", reason=str(exc))
    except SceneLockLostError as exc:
        return SceneOutcome(name, "failed", reason=str(exc))
    except LockLostError as exc:
        return SceneOutcome(name, "failed", reason=str(store.lock_lost_error(name, str(exc))))
    except SceneGaveUpError as exc:
        return SceneOutcome(name, "failed", reason=str(exc))
    except ScanError as exc:
        if on_error == "fail":
            raise SceneFailedError(str(exc)) from exc
        return SceneOutcome(name, "unreadable", reason=str(exc))
    except FrameError as exc:
        raise SceneFailedError(str(exc)) from exc
    except OSError as exc:
        raise SceneWriteError(
            f"writing {name} into {store.root} failed: {exc}. Committed scenes are intact; "
            f"{_WRITE_ADVICE.get(exc.errno or 0, 'fix the cause')} and rerun to resume."
        ) from exc


def prepare_store(store: Store, log: Callable[[str], None]) -> None:
    """What every run of a stage starts with: finish or undo what killed writers left (Store.recover)."""
    recovered = store.recover()
    if recovered:
        log(f"{store.root}: finished or undid what killed runs left in {len(recovered)} scene(s)")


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
    """`run_scene` for every scan folder, one after the other in this process, into one summary."""
    summary: DriverSummary[T] = DriverSummary()
    prepare_store(store, log)
    for folder in tqdm(folders, desc="scenes", unit="scene", disable=len(folders) < 2):
        outcome = run_scene(folder, store, part, stage, overwrite=overwrite, on_error=on_error)
        summary.add(outcome, log)
    return summary
