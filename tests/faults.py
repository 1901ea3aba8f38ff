"""Deterministic kill points for the fault-injection tests (tests/test_faults.py).

A job dies as `kill -9` would (os._exit: no `finally`, no atexit, no flush) just before (or just after)
its k-th *visible* store mutation: an os.rename / os.replace / os.link / os.unlink / os.mkdir whose source
or destination lies outside `.staging/`. Mutations inside `.staging/` (Zarr's chunk writes, scratch) are
invisible by design, so the kill points between two visible ones are all equivalent to the one before.
A job run without a kill point counts them, which gives a campaign its kill points.

Jobs run in children forked by a `KillServer`: a fresh `python tests/faults.py` process that has imported
the stages but started no thread pool, because forking the test process itself (torch's and
onnxruntime's threads running) deadlocks the child. A job is `[module, function, args...]`, e.g.
`["faults", "cli", "liftgs.labeler.fuse_cli", [argv...]]`.

`store_digest(root)` is what "identical" means: every array's dtype, shape and bytes, the part attributes
without their commit id and timestamps, the frame table without timings, the scene manifest, and the
store's own bookkeeping (no leftovers in `.staging/`, one frame table per committed part).
"""

from __future__ import annotations

import hashlib
import importlib
import json
import os
import subprocess
import sys
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from liftgs.schemas.layout import ATTR_KEY, PART_LAYOUTS, PARTS
from liftgs.schemas.store import Store

MUTATIONS = ("rename", "replace", "link", "unlink", "mkdir")
KILLED = 137
Job = list[Any]


# ---- in the server's children ----------------------------------------------------------------------
def cli(module: str, argv: list[str]) -> None:
    """Run a click CLI's `main` as its console script would (exits with SystemExit)."""
    importlib.import_module(module).main.main(argv, standalone_mode=True)


def kill_on_call(target: str, nth: int, module: str, function: str, *args: Any) -> None:
    """Run `module.function(*args)`, dying at the `nth` call of `target` ("module:Class.method")."""
    mod_name, _, attr = target.partition(":")
    owner: Any = importlib.import_module(mod_name)
    *path, name = attr.split(".")
    for part in path:
        owner = getattr(owner, part)
    original = getattr(owner, name)
    calls = iter(range(1, 1_000_000))

    def dying(*a: Any, **k: Any) -> Any:
        if next(calls) == nth:
            os._exit(KILLED)
        return original(*a, **k)

    setattr(owner, name, dying)
    getattr(importlib.import_module(module), function)(*args)


def create_and_write_points(out: str, scene: str, seed: int) -> None:
    """Store.create then one points part (a racing first writer)."""
    from store_fixtures import write_points

    write_points(Store.create(out), scene, seed=seed)


def _visible(args: tuple[Any, ...], kwargs: dict[str, Any]) -> bool:
    if "dir_fd" in kwargs or "src_dir_fd" in kwargs:  # shutil.rmtree's inner calls: staging only
        return False
    paths = [a for a in args[:2] if isinstance(a, str | os.PathLike)]
    return any(".staging" not in Path(p).parts for p in paths)


def _run_job(job: Job, kill_at: int, when: str, report: int) -> None:
    """In a forked child: patch the mutations, run the job, write the count to `report`, exit."""
    count = 0

    def wrap(real: Callable[..., Any]) -> Callable[..., Any]:
        def call(*args: Any, **kwargs: Any) -> Any:
            nonlocal count
            visible = _visible(args, kwargs)
            if visible:
                count += 1
                if count == kill_at and when == "before":
                    os._exit(KILLED)
            try:
                return real(*args, **kwargs)
            finally:  # also when it raised (mkdir of an existing folder, link onto a file)
                if visible and count == kill_at and when == "after":
                    os._exit(KILLED)

        return call

    for name in MUTATIONS:
        setattr(os, name, wrap(getattr(os, name)))
    code = 0
    try:
        module, function, *args = job
        getattr(importlib.import_module(module), function)(*args)
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    except BaseException:
        traceback.print_exc()
        code = 1
    os.write(report, str(count).encode())
    os._exit(code)


def _fork(job: Job, kill_at: int, when: str, gate: int | None = None) -> tuple[int, int]:
    """(pid, read end of the child's report); with `gate`, the child waits for a byte on it first."""
    read_end, write_end = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(read_end)
        if gate is not None:
            os.read(gate, 1)
        _run_job(job, kill_at, when, write_end)
    os.close(write_end)
    return pid, read_end


def _wait(pid: int, read_end: int) -> tuple[int, int]:
    _, status = os.waitpid(pid, 0)
    with os.fdopen(read_end, "rb") as f:
        data = f.read()
    return os.waitstatus_to_exitcode(status), int(data) if data else -1


def _serve() -> None:
    """Read one JSON request per line from stdin, answer one JSON line on stdout:
    {"job": JOB, "kill_at": K, "when": W} -> {"code": C, "count": N}
    {"together": [JOB, ...]} -> {"codes": [C, ...]}: all forked first, then released at once."""
    out = sys.stdout
    sys.stdout = sys.stderr  # the jobs' prints must not mix with the answers
    for line in sys.stdin:
        request = json.loads(line)
        if "together" in request:
            gate_read, gate_write = os.pipe()
            children = [_fork(job, 0, "before", gate_read) for job in request["together"]]
            os.write(gate_write, b"x" * len(children))
            answer: dict[str, Any] = {"codes": [_wait(*child)[0] for child in children]}
            os.close(gate_read)
            os.close(gate_write)
        else:
            code, count = _wait(
                *_fork(request["job"], request.get("kill_at", 0), request.get("when", "before"))
            )
            answer = {"code": code, "count": count}
        out.write(json.dumps(answer) + "\n")
        out.flush()


# ---- in the test process ---------------------------------------------------------------------------
class KillServer:
    """The fork server (a `python tests/faults.py` subprocess); use as a context manager."""

    def __enter__(self) -> KillServer:
        here = Path(__file__).resolve().parent
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(here), str(here.parent)])}
        self.proc = subprocess.Popen(
            [sys.executable, str(Path(__file__).resolve())],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env=env,
        )
        return self

    def __exit__(self, *exc: object) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        self.proc.wait(timeout=60)

    def _ask(self, request: dict[str, Any]) -> dict[str, Any]:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(json.dumps(request) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"the kill server died (exit {self.proc.poll()})")
        return json.loads(line)

    def run(self, job: Job, kill_at: int = 0, when: str = "before") -> tuple[int, int]:
        """Run `job` killed at its `kill_at`-th visible mutation (0: never), `when` in ("before",
        "after"). Returns (exit code: 0 done, 137 killed, 1 raised, or a SystemExit code; the number of
        visible mutations made)."""
        answer = self._ask({"job": job, "kill_at": kill_at, "when": when})
        return answer["code"], answer["count"]

    def together(self, jobs: list[Job]) -> list[int]:
        """Start all `jobs` at the same moment; their exit codes."""
        return self._ask({"together": jobs})["codes"]


def _array_digest(array: zarr.Array) -> tuple[str, tuple[int, ...], str]:
    values = np.asarray(array[...])
    if values.dtype.kind in "OTU":
        data = "\0".join(map(str, values.ravel().tolist())).encode()
    else:
        data = values.tobytes()
    return str(values.dtype), tuple(values.shape), hashlib.sha256(data).hexdigest()


def part_digest(store: Store, scene: str, part: str) -> dict[str, Any] | None:
    """One committed part's content (None when the part is not committed)."""
    if not store.has_part(scene, part):
        return None
    group = zarr.open_group(str(store.scene_dir(scene) / part), mode="r")
    arrays = {}
    for name in PART_LAYOUTS[part]:
        try:
            arrays[name] = _array_digest(group[name])  # type: ignore[arg-type]
        except KeyError:
            continue
    attrs = dict(group.attrs[ATTR_KEY])  # type: ignore[arg-type]
    for key in ("commit", "committed_at"):
        attrs.pop(key, None)
    rows = [
        {k: v for k, v in row.items() if k != "seconds"}
        for row in store.frame_table().to_pylist()
        if row["scene"] == scene and row["part"] == part
    ]
    return {"arrays": arrays, "attrs": attrs, "frames": rows}


def store_digest(root: Path) -> dict[str, Any]:
    """What must be equal between an interrupted-then-resumed store and an uninterrupted one."""
    store = Store.open(root)
    scenes = {scene: {part: part_digest(store, scene, part) for part in PARTS} for scene in store.scenes()}
    frame_tables = sorted(tuple(p.name.rsplit(".", 3)[:2]) for p in (root / "manifests" / "frames").iterdir())
    return {
        "attrs": {k: v for k, v in store.attrs.items() if k != "created_at"},
        "scenes": scenes,
        "scene_table": store.scene_table().to_pylist(),
        "scene_table_problem": store.scene_table_problem(),
        "staging_leftovers": sorted(p.name for p in (root / ".staging").iterdir()),
        "frame_table_files": frame_tables,
        "scene_folders": sorted(p.name for p in (root / "scenes").iterdir() if p.is_dir()),
    }


if __name__ == "__main__":
    import liftgs.labeler.cli
    import liftgs.labeler.fuse_cli  # noqa: F401

    _serve()
