"""One per-scene driver for the labeler's stages (labeling and fusion): for each scan folder, skip a scene
whose part is committed (unless overwriting), run the stage, and turn another writer's lock into a
skip and a failed write into an error that says committed scenes are intact."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Generic, TypeVar

from tqdm import tqdm

from labeler.scans import FrameError, ScanError
from schemas.store import SceneLockedError, Store

T = TypeVar("T")


class SceneWriteError(Exception):
    """Writing a scene into the store failed (full disk, permissions); committed scenes are intact."""


class SceneFailedError(Exception):
    """A scan could not be read (a ScanError, or a FrameError under on_error="fail"): the job stops there;
    committed scenes are intact."""


@dataclass
class DriverSummary(Generic[T]):
    """What a stage did over its scenes: the per-scene results of those it ran, the scenes already
    committed (skipped) and those another process was writing (skipped)."""

    done: list[T] = field(default_factory=list)
    already: int = 0
    locked: int = 0


def run_scenes(
    folders: list[Path],
    store: Store,
    part: str,
    stage: Callable[[Path], T],
    *,
    overwrite: bool = False,
    log: Callable[[str], None] = lambda _: None,
) -> DriverSummary[T]:
    """Run `stage(folder)` for every scan folder whose `part` is not yet committed. ScanError and
    FrameError (with on_error="fail") become SceneFailedError, an OSError SceneWriteError."""
    summary: DriverSummary[T] = DriverSummary()
    for folder in tqdm(folders, desc="scenes", unit="scene", disable=len(folders) < 2):
        if store.has_part(folder.name, part) and not overwrite:
            summary.already += 1
            continue
        try:
            summary.done.append(stage(folder))
        except SceneLockedError as exc:
            log(f"  {folder.name}: skipped, {exc}")
            summary.locked += 1
        except (ScanError, FrameError) as exc:
            raise SceneFailedError(str(exc)) from exc
        except OSError as exc:
            raise SceneWriteError(
                f"writing {folder.name} into {store.root} failed: {exc}. Committed scenes are intact; "
                "free space or fix permissions and rerun to resume."
            ) from exc
    return summary
