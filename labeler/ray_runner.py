"""The labeler's stages on a Ray cluster (`liftgs-label --ray`, `liftgs-fuse --ray`).

One Ray actor per worker slot, each holding one copy of the stage (so a labeling actor opens its ONNX
sessions once, on its first scene, and reuses them for every scene it gets). The driver hands out scenes
largest-first (frames in the scan), one at a time per actor, and each actor runs exactly what a plain run
runs for a scene (`labeler.driver.run_scene`: the scene's lock, the skip when committed, one atomic commit),
so a Ray run and a plain run write identical stores and a killed driver's rerun resumes like any other.

A scene whose actor died (its process killed, its node lost, out of memory) or whose task raised is
retried on another actor, at most `max_retries` times; an actor that died is replaced. A scene that still
fails is recorded with its reason in the run's summary, and the other scenes go on. A retried scene whose
lock a dead worker on another host still holds waits until that lock is stale (schemas.locks). Errors that
would fail on every worker (SceneFailedError under --on-error fail, SceneWriteError: disk full,
permissions) stop the run as in a plain run.

Ray is an optional extra (`pip install -e '.[ray]'`); `require_ray` makes its absence a clear error.
"""

from __future__ import annotations

import importlib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any, Generic, TypeVar

from tqdm import tqdm

from labeler.driver import DriverSummary, SceneFailedError, SceneOutcome, SceneWriteError, prepare_store
from labeler.driver import run_scene as _run_scene
from labeler.scans import OnError, ScanError, open_scan
from schemas.locks import STALE_AFTER_S
from schemas.store import SceneLock, Store

T = TypeVar("T")


class RayMissingError(ValueError):
    """`--ray` without Ray installed."""


def require_ray() -> ModuleType:
    """The `ray` module, or RayMissingError saying how to install it."""
    try:
        return importlib.import_module("ray")
    except ImportError as exc:
        raise RayMissingError(
            f"--ray needs Ray, which is not installed here ({exc}); install the extra with "
            "pip install -e '.[ray]' (or pip install 'ray>=2.40'), or run without --ray"
        ) from None


@dataclass(frozen=True)
class RayOptions:
    """How to run on Ray. address: None to join the cluster this machine runs (`ray start`) or else start
    a local one, "auto" to require a running cluster, or a cluster address ("head:6379", "ray://head:10001").
    actors: worker actors (0: as many as the cluster's CPUs / GPUs hold at num_cpus / num_gpus each, at
    most one per scene). num_gpus > 0 (fractions share a GPU) makes labeling actors use the CUDA provider.
    max_retries: further tries of a scene whose worker died or raised."""

    address: str | None = None
    actors: int = 0
    num_cpus: float = 1.0
    num_gpus: float = 0.0
    max_retries: int = 2

    def __post_init__(self) -> None:
        if self.num_cpus <= 0 and self.num_gpus <= 0:
            raise ValueError("--ray-cpus and --ray-gpus: an actor needs some CPU or GPU share")
        if self.num_cpus < 0 or self.num_gpus < 0 or self.actors < 0 or self.max_retries < 0:
            raise ValueError("--ray-cpus, --ray-gpus, --ray-actors and --ray-retries cannot be negative")

    def providers(self, requested: str) -> str:
        """The onnxruntime providers the labeling actors use: CUDA when they have a GPU share. CUDA without
        one is an error: Ray hides the GPUs from actors that did not ask for a share."""
        if requested == "cuda" and self.num_gpus <= 0:
            raise ValueError(
                "--providers cuda with --ray needs a GPU share per actor (--ray-gpus 1, or 0.5 for two "
                "actors per GPU): Ray hides the GPUs from actors that did not ask for one"
            )
        return "cuda" if self.num_gpus > 0 else requested

    def threads_per_actor(self) -> int:
        """onnxruntime intra-op threads per actor: its CPU share, at least 1 (all cores of a node would
        oversubscribe it as soon as two actors share the node)."""
        return max(1, math.ceil(self.num_cpus))

    def actor_count(self, resources: dict[str, float], scenes: int) -> int:
        """How many actors to start for `scenes` scenes on a cluster with `resources` (ray's totals)."""
        if self.actors:
            return max(1, min(self.actors, scenes))
        fits = []
        if self.num_gpus > 0:
            fits.append(int(resources.get("GPU", 0) // self.num_gpus))
        if self.num_cpus > 0:
            fits.append(int(resources.get("CPU", 0) // self.num_cpus))
        return max(1, min(min(fits), scenes))


class SceneWorker(Generic[T]):
    """What runs inside a Ray actor: its own copy of the stage, and `run_scene` per scene."""

    def __init__(
        self,
        store_root: str,
        part: str,
        stage: Callable[[Path, SceneLock], T],
        overwrite: bool,
        on_error: str,
    ):
        self.store = Store.open(store_root)
        self.part, self.stage, self.overwrite = part, stage, overwrite
        self.on_error: OnError = on_error  # type: ignore[assignment]

    def run(self, folder: str) -> SceneOutcome[T]:
        return _run_scene(
            Path(folder), self.store, self.part, self.stage, overwrite=self.overwrite, on_error=self.on_error
        )


@dataclass
class _Task:
    folder: Path
    frames: int
    tries: int = 0
    not_before: float = 0.0
    locked_since: float | None = None
    last_actor: Any = None


def _scene_frames(folder: Path, layout: str | None, frame_stride: int) -> int:
    """Frames the stage will read from a scan (0 when it cannot be opened: its worker reports why)."""
    try:
        return math.ceil(len(open_scan(folder, layout)) / max(1, frame_stride))
    except (ScanError, OSError):
        return 0


def run_scenes_on_ray(
    folders: list[Path],
    store: Store,
    part: str,
    stage: Callable[[Path, SceneLock], T],
    options: RayOptions,
    *,
    overwrite: bool = False,
    on_error: OnError = "skip",
    layout: str | None = None,
    frame_stride: int = 1,
    log: Callable[[str], None] = lambda _: None,
    stale_after: float = STALE_AFTER_S,
) -> DriverSummary[T]:
    """Run `stage` for every scan folder on Ray actors (see the module docstring); the same summary as
    labeler.driver.run_scenes, plus the scenes given up after retries in `summary.failed`."""
    ray = require_ray()
    summary: DriverSummary[T] = DriverSummary()
    prepare_store(store, log)
    todo: list[_Task] = []
    for folder in folders:
        if store.has_part(folder.name, part) and not overwrite:
            summary.already += 1
        else:
            todo.append(_Task(folder, _scene_frames(folder, layout, frame_stride)))
    if not todo:
        return summary
    todo.sort(key=lambda t: (-t.frames, t.folder.name))  # largest first: the long scenes never come last

    started_here = not ray.is_initialized()
    if started_here:
        ray.init(address=options.address, log_to_driver=False)
    try:
        return _schedule(
            ray, todo, summary, store, part, stage, options, overwrite, on_error, log, stale_after
        )
    finally:
        if started_here:
            ray.shutdown()


def _schedule(
    ray: Any,
    todo: list[_Task],
    summary: DriverSummary[T],
    store: Store,
    part: str,
    stage: Callable[[Path, SceneLock], T],
    options: RayOptions,
    overwrite: bool,
    on_error: OnError,
    log: Callable[[str], None],
    stale_after: float,
) -> DriverSummary[T]:
    from ray.exceptions import RayActorError, RayTaskError, WorkerCrashedError

    remote = ray.remote(num_cpus=options.num_cpus, num_gpus=options.num_gpus, max_restarts=0)(SceneWorker)

    def new_actor() -> Any:
        return remote.remote(str(store.root), part, stage, overwrite, on_error)

    count = options.actor_count(ray.cluster_resources(), len(todo))
    idle = [new_actor() for _ in range(count)]
    order = ", ".join(f"{t.folder.name} ({t.frames})" for t in todo[:5]) + (" ..." if len(todo) > 5 else "")
    log(
        f"ray: {count} actor(s) ({options.num_cpus:g} CPU, {options.num_gpus:g} GPU each) for "
        f"{len(todo)} scene(s) on a cluster of {ray.cluster_resources()}; largest first (frames): {order}"
    )
    running: dict[Any, tuple[Any, _Task]] = {}
    queue = list(todo)
    total_scenes = len(todo)
    finished = 0
    bar = tqdm(
        total=sum(t.frames for t in todo), unit="frame", desc=f"scenes 0/{total_scenes}", smoothing=0.1
    )

    def finish(task: _Task) -> None:
        nonlocal finished
        finished += 1
        bar.update(task.frames)
        bar.set_description(f"scenes {finished}/{total_scenes}")

    def retry(task: _Task, actor: Any, reason: str) -> None:
        task.tries += 1
        task.last_actor = actor
        if task.tries > options.max_retries:
            log(f"  {task.folder.name}: gave up after {task.tries} tries: {reason}")
            summary.failed.append((task.folder.name, reason))
            finish(task)
        else:
            log(f"  {task.folder.name}: try {task.tries} failed ({reason}); retrying on another worker")
            queue.insert(0, task)

    try:
        while queue or running:
            now = time.monotonic()
            ready = [t for t in queue if t.not_before <= now]
            while idle and ready:
                task = ready.pop(0)
                queue.remove(task)
                others = [a for a in idle if a is not task.last_actor] or idle  # a retry: another actor
                actor = others[0]
                idle.remove(actor)
                running[actor.run.remote(str(task.folder))] = (actor, task)
            if not running:
                time.sleep(max(0.0, min(t.not_before for t in queue) - now))
                continue
            done, _ = ray.wait(list(running), num_returns=1, timeout=5.0)
            for ref in done:
                actor, task = running.pop(ref)
                try:
                    outcome: SceneOutcome[T] = ray.get(ref)
                except (RayActorError, WorkerCrashedError) as exc:
                    ray.kill(actor, no_restart=True)
                    idle.append(new_actor())
                    retry(task, actor, f"its worker died: {_first_line(exc)}")
                    continue
                except RayTaskError as exc:
                    cause = getattr(exc, "cause", None)
                    if isinstance(cause, SceneFailedError | SceneWriteError):
                        raise cause from None  # would fail on every worker: stop, as a plain run does
                    idle.append(actor)
                    retry(
                        task,
                        actor,
                        f"{type(cause).__name__}: {_first_line(cause)}" if cause else _first_line(exc),
                    )
                    continue
                idle.append(actor)
                if outcome.status == "locked" and task.tries > 0:
                    # a retry of a scene whose dead worker ran on another host: its lock turns stale
                    task.locked_since = task.locked_since or time.monotonic()
                    if time.monotonic() - task.locked_since < stale_after + 30:
                        task.not_before = time.monotonic() + min(10.0, stale_after / 4)
                        queue.append(task)
                        continue
                summary.add(outcome, log)
                finish(task)
    finally:
        bar.close()
        for actor in idle + [a for a, _ in running.values()]:
            ray.kill(actor, no_restart=True)
    return summary


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0][:300] if text else type(exc).__name__
