"""The labeler's stages on a Ray cluster (`liftgs-label --ray`, `liftgs-fuse --ray`).

One Ray actor per worker slot, each holding one copy of the stage (so a labeling actor opens its ONNX
sessions once, on its first scene, and reuses them for every scene it gets). The driver hands out scenes
largest-first (frames in the scan), one at a time per actor, and each actor runs exactly what a plain run
runs for a scene (`labeler.driver.run_scene`: the scene's lock, the skip when committed, one atomic commit),
so a Ray run and a plain run write identical stores and a killed driver's rerun resumes like any other.

A scene whose actor died (its process killed, its node lost, out of memory), whose task raised, or that
ran past the per-scene time limit (`scene_timeout`, `--ray-scene-timeout`: the actor is killed, a hung
one included) is retried on another actor, at most `max_retries` times; an actor that died or was killed
is replaced. Progress moves per frame: each actor counts the frames of its current scene (a threaded
actor, so the driver can ask while the scene runs), and the driver adds them to its bar every second. A
scene that still fails is recorded with its reason in the run's summary, and the other scenes go on. A
retried scene whose lock a dead worker on another host still holds waits until that lock is stale
(schemas.locks). Errors that would fail on every worker (SceneFailedError under --on-error fail,
SceneWriteError: disk full, permissions) stop the run as in a plain run.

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

from liftgs.labeler.driver import (
    DriverSummary,
    FrameCounter,
    SceneFailedError,
    SceneOutcome,
    SceneWriteError,
    prepare_store,
)
from liftgs.labeler.driver import run_scene as _run_scene
from liftgs.labeler.scans import OnError, ScanError, open_scan
from liftgs.schemas.locks import stale_after_s
from liftgs.schemas.store import SceneLock, Store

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


SCENE_TIMEOUT_S = 4 * 3600.0  # default per-scene time limit on Ray


@dataclass(frozen=True)
class RayOptions:
    """How to run on Ray. address: None to join the cluster this machine runs (`ray start`) or else start
    a local one, "auto" to require a running cluster, or a cluster address ("head:6379", "ray://head:10001").
    actors: worker actors (0: as many as the cluster's CPUs / GPUs hold at num_cpus / num_gpus each, at
    most one per scene). num_gpus > 0 (fractions share a GPU) makes labeling actors use the CUDA provider.
    max_retries: further tries of a scene whose worker died, raised or ran out of time. scene_timeout:
    seconds one try of a scene may take before its actor is killed and the scene retried (0: no limit);
    the default, 4 hours, is generous: a 2,000-frame scene labels in well under an hour on one CPU."""

    address: str | None = None
    actors: int = 0
    num_cpus: float = 1.0
    num_gpus: float = 0.0
    max_retries: int = 2
    scene_timeout: float = SCENE_TIMEOUT_S

    def __post_init__(self) -> None:
        if self.num_cpus <= 0 and self.num_gpus <= 0:
            raise ValueError("--ray-cpus and --ray-gpus: an actor needs some CPU or GPU share")
        if self.num_cpus < 0 or self.num_gpus < 0 or self.actors < 0 or self.max_retries < 0:
            raise ValueError("--ray-cpus, --ray-gpus, --ray-actors and --ray-retries cannot be negative")
        if self.scene_timeout < 0:
            raise ValueError("--ray-scene-timeout cannot be negative (0: no limit)")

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
    """What runs inside a Ray actor: its own copy of the stage, and `run_scene` per scene. The actor is
    threaded (two calls at once), so `frames_done` answers while `run` works on a scene."""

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
        self.counter = FrameCounter()
        if hasattr(stage, "frames"):
            stage.frames = self.counter  # type: ignore[attr-defined]

    def run(self, folder: str) -> SceneOutcome[T]:
        self.counter.reset()
        return _run_scene(
            Path(folder), self.store, self.part, self.stage, overwrite=self.overwrite, on_error=self.on_error
        )

    def frames_done(self) -> int:
        """Frames of the current scene processed so far."""
        return self.counter.value


@dataclass
class _Task:
    folder: Path
    frames: int
    tries: int = 0
    not_before: float = 0.0
    locked_since: float | None = None
    last_actor: Any = None
    started: float = 0.0  # when its current try began (monotonic)
    reported: int = 0  # frames of its current try already on the progress bar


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
    stale_after: float | None = None,
) -> DriverSummary[T]:
    """Run `stage` for every scan folder on Ray actors (see the module docstring); the same summary as
    labeler.driver.run_scenes, plus the scenes given up after retries in `summary.failed`."""
    ray = require_ray()
    stale_after = stale_after_s() if stale_after is None else stale_after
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
        scheduler = _Scheduler(
            ray, summary, store, part, stage, options, overwrite, on_error, log, stale_after
        )
        return scheduler.run(todo)
    finally:
        if started_here:
            ray.shutdown()


class _Scheduler(Generic[T]):
    """Hands scenes to idle actors, collects outcomes, retries what died, raised or ran past the time
    limit, and moves the progress bar per frame (see the module docstring)."""

    POLL_S = 1.0  # how often the actors' frame counts are read

    def __init__(
        self,
        ray: Any,
        summary: DriverSummary[T],
        store: Store,
        part: str,
        stage: Callable[[Path, SceneLock], T],
        options: RayOptions,
        overwrite: bool,
        on_error: OnError,
        log: Callable[[str], None],
        stale_after: float,
    ):
        self.ray, self.summary, self.options, self.log, self.stale_after = (
            ray,
            summary,
            options,
            log,
            stale_after,
        )
        remote = ray.remote(
            num_cpus=options.num_cpus, num_gpus=options.num_gpus, max_restarts=0, max_concurrency=2
        )(SceneWorker)
        self.new_actor = lambda: remote.remote(str(store.root), part, stage, overwrite, on_error)
        self.idle: list[Any] = []
        self.running: dict[Any, tuple[Any, _Task]] = {}
        self.queue: list[_Task] = []
        self.finished = 0
        self.total = 0
        self.bar: tqdm | None = None

    def run(self, todo: list[_Task]) -> DriverSummary[T]:
        ray, options = self.ray, self.options
        count = options.actor_count(ray.cluster_resources(), len(todo))
        self.idle = [self.new_actor() for _ in range(count)]
        order = ", ".join(f"{t.folder.name} ({t.frames})" for t in todo[:5]) + (
            " ..." if len(todo) > 5 else ""
        )
        limit = f"{options.scene_timeout:g} s per scene" if options.scene_timeout else "no time limit"
        self.log(
            f"ray: {count} actor(s) ({options.num_cpus:g} CPU, {options.num_gpus:g} GPU each) for "
            f"{len(todo)} scene(s) on a cluster of {ray.cluster_resources()}; {limit}; largest first "
            f"(frames): {order}"
        )
        self.queue, self.total = list(todo), len(todo)
        self.bar = tqdm(total=sum(t.frames for t in todo), unit="frame", desc=f"scenes 0/{self.total}")
        try:
            while self.queue or self.running:
                self._hand_out()
                if not self.running:
                    time.sleep(max(0.0, min(t.not_before for t in self.queue) - time.monotonic()))
                    continue
                done, _ = ray.wait(list(self.running), num_returns=1, timeout=self.POLL_S)
                for ref in done:
                    self._collect(ref)
                self._expire()
                self._show_progress()
        finally:
            self.bar.close()
            for actor in self.idle + [a for a, _ in self.running.values()]:
                ray.kill(actor, no_restart=True)
        return self.summary

    def _hand_out(self) -> None:
        now = time.monotonic()
        ready = [t for t in self.queue if t.not_before <= now]
        while self.idle and ready:
            task = ready.pop(0)
            self.queue.remove(task)
            others = [a for a in self.idle if a is not task.last_actor] or self.idle  # a retry: another actor
            actor = others[0]
            self.idle.remove(actor)
            task.started, task.reported = time.monotonic(), 0
            self.running[actor.run.remote(str(task.folder))] = (actor, task)

    def _collect(self, ref: Any) -> None:
        from ray.exceptions import RayActorError, RayTaskError, WorkerCrashedError

        actor, task = self.running.pop(ref)
        try:
            outcome: SceneOutcome[T] = self.ray.get(ref)
        except (RayActorError, WorkerCrashedError) as exc:
            self._replace(actor)
            self._retry(task, actor, f"its worker died: {_first_line(exc)}")
            return
        except RayTaskError as exc:
            cause = getattr(exc, "cause", None)
            if isinstance(cause, SceneFailedError | SceneWriteError):
                raise cause from None  # would fail on every worker: stop, as a plain run does
            self.idle.append(actor)
            self._retry(
                task, actor, f"{type(cause).__name__}: {_first_line(cause)}" if cause else _first_line(exc)
            )
            return
        self.idle.append(actor)
        if outcome.status == "locked" and task.tries > 0:
            # a retry of a scene whose dead worker ran on another host: its lock turns stale
            task.locked_since = task.locked_since or time.monotonic()
            if time.monotonic() - task.locked_since < self.stale_after + 30:
                task.not_before = time.monotonic() + min(10.0, self.stale_after / 4)
                self._unreport(task)
                self.queue.append(task)
                return
        self.summary.add(outcome, self.log)
        self._finish(task)

    def _expire(self) -> None:
        """Kill the actors whose scene ran past the time limit (hung or just slow) and retry the scene."""
        limit = self.options.scene_timeout
        if not limit:
            return
        now = time.monotonic()
        for ref, (actor, task) in list(self.running.items()):
            if now - task.started > limit:
                del self.running[ref]
                self._replace(actor)
                self._retry(
                    task, actor, f"timed out after {limit:g} s (--ray-scene-timeout); its actor was killed"
                )

    def _replace(self, actor: Any) -> None:
        self.ray.kill(actor, no_restart=True)
        self.idle.append(self.new_actor())

    def _retry(self, task: _Task, actor: Any, reason: str) -> None:
        task.tries += 1
        task.last_actor = actor
        self._unreport(task)
        if task.tries > self.options.max_retries:
            self.log(f"  {task.folder.name}: gave up after {task.tries} tries: {reason}")
            self.summary.failed.append((task.folder.name, reason))
            self._finish(task)
        else:
            self.log(f"  {task.folder.name}: try {task.tries} failed ({reason}); retrying on another worker")
            self.queue.insert(0, task)

    def _show_progress(self) -> None:
        """Add the frames the running scenes processed since the last look to the bar."""
        assert self.bar is not None
        tasks = list(self.running.values())
        counts = [actor.frames_done.remote() for actor, _ in tasks]
        ready, _ = self.ray.wait(counts, num_returns=len(counts), timeout=self.POLL_S)
        ready_set = set(ready)
        for (_, task), ref in zip(tasks, counts, strict=True):
            if ref in ready_set:
                try:
                    frames = min(int(self.ray.get(ref)), task.frames)
                except Exception:  # its actor died: `_collect` retries the scene
                    continue
                self.bar.update(max(0, frames - task.reported))
                task.reported = max(task.reported, frames)

    def _unreport(self, task: _Task) -> None:
        assert self.bar is not None
        self.bar.update(-task.reported)  # the frames of a failed try come off the bar
        task.reported = 0

    def _finish(self, task: _Task) -> None:
        assert self.bar is not None
        self.finished += 1
        self.bar.update(task.frames - task.reported)
        task.reported = task.frames
        self.bar.set_description(f"scenes {self.finished}/{self.total}")


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0][:300] if text else type(exc).__name__
