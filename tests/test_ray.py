"""`liftgs-label --ray` / `liftgs-fuse --ray` on a local 2-CPU Ray cluster: the same store as a plain run,
a worker killed mid-scene retried on another, a killed driver's rerun resuming, Ray's absence a clear
error."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from click.testing import CliRunner
from faults import store_digest

from liftgs.labeler.cli import main as label_main
from liftgs.labeler.fuse_cli import main as fuse_main
from liftgs.labeler.fusion.fuse import FuseOptions
from liftgs.labeler.jobs import FuseStage
from liftgs.labeler.ray_runner import RayOptions, run_scenes_on_ray
from liftgs.labeler.synth.scan import SynthOptions, write_synthetic_scan
from liftgs.schemas.locks import _read_holder
from liftgs.schemas.store import Store

ray = pytest.importorskip("ray")

FAST = ["--set", "amg.points_per_side=4", "--set", "min_segment_pixels=10"]
RAY = ["--ray", "--ray-cpus", "0.5", "--ray-actors", "2"]  # 2 actors fit the 2-CPU cluster with room


@pytest.fixture(scope="module")
def cluster():
    if ray.is_initialized():
        ray.shutdown()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def scans(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three rooms of different lengths (largest-first scheduling has something to order)."""
    root = tmp_path_factory.mktemp("ray_scans")
    for i, frames in enumerate((3, 6, 4)):
        opts = SynthOptions(frames=frames, width=160, height=120, depth_width=80, depth_height=60, objects=4)
        write_synthetic_scan(root / f"room{i}", 700 + i, opts)
    return root


def _label(scans: Path, out: Path, stub_bundles, *extra: str) -> list[str]:
    bundles = ["--sam", str(stub_bundles["sam-batched"]), "--clip", str(stub_bundles["clip"])]
    return [str(scans), *bundles, *FAST, "--out", str(out), *extra]


def _fuse(scans: Path, out: Path, *extra: str) -> list[str]:
    return [str(scans), "--out", str(out), "--window", "2", *extra]


@pytest.fixture(scope="module")
def plain_store(scans: Path, stub_bundles, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("plain") / "store.zarr"
    assert CliRunner().invoke(label_main, _label(scans, out, stub_bundles)).exit_code == 0
    assert CliRunner().invoke(fuse_main, _fuse(scans, out)).exit_code == 0
    return out


def test_a_ray_run_writes_the_store_a_plain_run_writes(cluster, scans, stub_bundles, plain_store, tmp_path):
    out = tmp_path / "ray.zarr"
    result = CliRunner().invoke(label_main, _label(scans, out, stub_bundles, *RAY))
    assert result.exit_code == 0, result.output
    assert "ray: 2 actor(s) (0.5 CPU, 0 GPU each) for 3 scene(s)" in result.output
    assert "labeled 3 scene(s)" in result.output and "13 frames labeled" in result.output
    result = CliRunner().invoke(fuse_main, _fuse(scans, out, *RAY))
    assert result.exit_code == 0, result.output
    assert store_digest(out) == store_digest(plain_store)
    result = CliRunner().invoke(label_main, _label(scans, out, stub_bundles, *RAY))  # nothing left to do
    assert result.exit_code == 0 and "3 already done" in result.output, result.output


def _kill_first_worker_mid_scene(store_root: Path, killed: list[int], stop: threading.Event) -> None:
    """Kill -9 the first actor seen holding a scene lock while that scene's part is being staged."""
    while not stop.is_set() and not killed:
        for lock in (store_root / ".locks").glob("*.lock") if (store_root / ".locks").is_dir() else []:
            holder = _read_holder(lock)
            staged = list((store_root / ".staging").glob(f"{lock.stem}~labels~*"))
            if holder and holder.pid != os.getpid() and staged:
                os.kill(holder.pid, signal.SIGKILL)
                killed.append(holder.pid)
                return
        time.sleep(0.005)


def test_a_worker_killed_mid_scene_is_retried_on_another_and_the_store_is_identical(
    cluster, scans, stub_bundles, plain_store, tmp_path
):
    out = tmp_path / "ray.zarr"
    killed: list[int] = []
    stop = threading.Event()
    watcher = threading.Thread(target=_kill_first_worker_mid_scene, args=(out, killed, stop))
    watcher.start()
    try:
        result = CliRunner().invoke(label_main, _label(scans, out, stub_bundles, *RAY))
    finally:
        stop.set()
        watcher.join()
    assert killed, "no worker was caught mid-scene"
    assert result.exit_code == 0, result.output
    assert "its worker died" in result.output and "retrying on another worker" in result.output
    assert "labeled 3 scene(s)" in result.output, result.output
    assert CliRunner().invoke(fuse_main, _fuse(scans, out)).exit_code == 0
    assert store_digest(out) == store_digest(plain_store)


class FailingFor:
    """A stage that raises for one scene and runs `stage` for the others (pickled by value to the actors)."""

    def __init__(self, scene: str, stage):
        self.scene, self.stage = scene, stage

    def __call__(self, folder: Path, lock):
        if folder.name == self.scene:
            raise RuntimeError(f"cannot do {folder.name}")
        return self.stage(folder, lock)


def test_a_scene_that_fails_on_every_try_is_recorded_and_the_others_go_on(cluster, scans, tmp_path):
    """A scene whose stage raises is tried 1 + max_retries times, each on another actor, then named with its
    reason in the summary; the other scenes are committed."""
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    store = Store.create(tmp_path / "ray.zarr")
    fuse = FuseStage(store.root, FuseOptions(window=2), progress=False)
    stage = FailingFor("room1", fuse)
    lines: list[str] = []
    folders = sorted(scans.iterdir())
    summary = run_scenes_on_ray(
        folders, store, "points", stage, RayOptions(num_cpus=0.5, actors=2, max_retries=1), log=lines.append
    )
    assert len(summary.done) == 2
    assert any("largest first (frames): room1 (6), room2 (4), room0 (3)" in line for line in lines), lines
    assert summary.failed == [("room1", "RuntimeError: cannot do room1")]
    assert any("room1: try 1 failed (RuntimeError: cannot do room1)" in line for line in lines), lines
    assert any("room1: gave up after 2 tries" in line for line in lines), lines
    assert store.scenes() == ["room0", "room2"]
    assert "1 failed: room1: RuntimeError: cannot do room1" in summary.skipped_text()


class HangsOnce:
    """A stage whose first try of `scene` never returns (and never dies), the next ones run `stage`."""

    def __init__(self, scene: str, stage, marker: Path):
        self.scene, self.stage, self.marker = scene, stage, marker

    def __call__(self, folder: Path, lock):
        if folder.name == self.scene and not self.marker.exists():
            self.marker.write_text(str(os.getpid()))
            while True:
                time.sleep(1)
        return self.stage(folder, lock)


@pytest.mark.slow  # 15 s: a 5 s limit, then the retry (make test-slow)
def test_a_hung_worker_is_killed_at_the_scene_time_limit_and_the_scene_retried(cluster, scans, tmp_path):
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    store = Store.create(tmp_path / "ray.zarr")
    fuse = FuseStage(store.root, FuseOptions(window=2), progress=False)
    stage = HangsOnce("room1", fuse, tmp_path / "hung")
    lines: list[str] = []
    options = RayOptions(num_cpus=0.5, actors=2, max_retries=1, scene_timeout=5.0)
    start = time.monotonic()
    summary = run_scenes_on_ray(sorted(scans.iterdir()), store, "points", stage, options, log=lines.append)
    assert time.monotonic() - start < 90
    hung_pid = int((tmp_path / "hung").read_text())
    with pytest.raises(ProcessLookupError):
        os.kill(hung_pid, 0)  # the hung actor's process was killed, not left behind
    assert len(summary.done) == 3 and summary.failed == [], lines
    assert any(
        "room1: try 1 failed (timed out after 5 s (--ray-scene-timeout); its actor was killed)" in line
        for line in lines
    ), lines
    assert any("5 s per scene" in line for line in lines), lines
    assert store.scenes() == ["room0", "room1", "room2"]
    assert not list((store.root / ".staging").iterdir())


class SlowFrames:
    """A stage that reports its frames one by one, slowly, before running `stage`."""

    frames = None  # set by the Ray worker: its frame counter

    def __init__(self, stage, count: int):
        self.stage, self.count = stage, count

    def __call__(self, folder: Path, lock):
        for _ in range(self.count):
            time.sleep(0.4)
            self.frames.update(1)
        return self.stage(folder, lock)


def test_progress_on_ray_moves_per_frame_while_a_scene_runs(cluster, scans, tmp_path, capsys):
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    store = Store.create(tmp_path / "ray.zarr")
    fuse = FuseStage(store.root, FuseOptions(window=2), progress=False)
    room = scans / "room1"  # 6 frames
    summary = run_scenes_on_ray(
        [room], store, "points", SlowFrames(fuse, 6), RayOptions(num_cpus=0.5, actors=1)
    )
    assert len(summary.done) == 1
    bar = capsys.readouterr().err
    seen = {n for n in range(7) if f"| {n}/6 [" in bar}
    assert seen & {1, 2, 3, 4, 5}, bar  # frames appeared on the bar before the scene was done
    assert 6 in seen and "scenes 1/1" in bar


@pytest.mark.slow  # 25-29 s (two Ray clusters of its own); the resume protocol: tests/test_faults.py
def test_a_killed_driver_is_resumed_by_a_rerun(scans, stub_bundles, plain_store, tmp_path):
    """The driver (with the local cluster it started) is killed after its first commit; the rerun skips
    what was committed, labels the rest, and the store equals the plain run's."""
    out = tmp_path / "ray.zarr"
    one_actor = ["--ray", "--ray-cpus", "0.5", "--ray-actors", "1"]  # at most one scene in flight
    argv = [sys.executable, "-m", "liftgs.labeler.cli", *_label(scans, out, stub_bundles, *one_actor)]
    env = {**os.environ, "RAY_ADDRESS": ""}  # start a cluster of its own, not the tests'
    driver = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    rows = out / "manifests" / "scenes"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and driver.poll() is None:
        if rows.is_dir() and any(p.suffix == ".json" for p in rows.iterdir()):
            break
        time.sleep(0.02)
    driver.send_signal(signal.SIGKILL)
    driver.wait()
    assert 1 <= len(Store.open(out).scenes()) < 3
    time.sleep(2)  # scenes in flight when the driver died may still commit: their actors die after them
    committed = len(Store.open(out).scenes())
    assert committed < 3
    rerun = subprocess.run(argv, capture_output=True, text=True, env=env, timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    assert f"labeled {3 - committed} scene(s) ({committed} already done" in rerun.stdout, rerun.stdout
    assert "ray: 1 actor(s)" in rerun.stderr
    assert CliRunner().invoke(fuse_main, _fuse(scans, out)).exit_code == 0
    assert store_digest(out) == store_digest(plain_store)


def test_without_ray_the_flag_is_a_clear_error(scans, stub_bundles, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed
    result = CliRunner().invoke(label_main, _label(scans, tmp_path / "s.zarr", stub_bundles, "--ray"))
    assert result.exit_code == 2
    assert "--ray needs Ray" in result.output and "pip install -e '.[ray]'" in result.output
    assert not (tmp_path / "s.zarr").exists()
    result = CliRunner().invoke(fuse_main, _fuse(scans, tmp_path / "s.zarr", "--ray", "auto"))
    assert result.exit_code == 2 and "--ray needs Ray" in result.output


def test_ray_options_size_the_actors_to_the_cluster_and_the_flag_takes_an_optional_address():
    from liftgs.labeler.cli_options import ray_options_from

    cluster = {"CPU": 64.0, "GPU": 8.0}
    assert RayOptions(num_gpus=0.5, num_cpus=2).actor_count(cluster, scenes=1513) == 16  # 2 per GPU
    assert RayOptions(num_cpus=4).actor_count(cluster, scenes=1513) == 16
    assert RayOptions(num_cpus=1).actor_count(cluster, scenes=3) == 3  # never more actors than scenes
    assert RayOptions(actors=5).actor_count(cluster, scenes=1513) == 5
    assert RayOptions(num_gpus=0.5).providers("cpu") == "cuda" and RayOptions().providers("cpu") == "cpu"
    assert (
        RayOptions(num_cpus=0.5).threads_per_actor() == 1 and RayOptions(num_cpus=3).threads_per_actor() == 3
    )
    with pytest.raises(ValueError, match="needs a GPU share per actor"):
        RayOptions().providers("cuda")
    with pytest.raises(ValueError, match="needs some CPU or GPU"):
        RayOptions(num_cpus=0, num_gpus=0)
    assert ray_options_from(None, 0, 1.0, 2) is None
    assert ray_options_from("local-or-running", 0, 1.0, 2).address is None  # `--ray` alone
    assert ray_options_from("auto", 0, 1.0, 2).address == "auto"
    assert ray_options_from("ray://head:10001", 3, 0.5, 1, 60.0, 0.25) == RayOptions(
        "ray://head:10001", 3, 0.5, 0.25, 1, 60.0
    )
    with pytest.raises(ValueError, match="--ray-scene-timeout cannot be negative"):
        RayOptions(scene_timeout=-1)


def test_a_label_stage_opens_its_sessions_once_and_does_not_ship_them(
    scans, stub_bundles, tmp_path, monkeypatch
):
    """What each Ray actor holds: a pickled LabelStage arrives without sessions and opens them on its
    first scene, then keeps them for every further scene."""
    import pickle

    import liftgs.labeler.jobs as jobs
    from liftgs.labeler.config import load_label_config
    from liftgs.labeler.label import LabelOptions
    from liftgs.schemas.provenance import LabelsProvenance

    opened: list[str] = []
    real = jobs.SamBundle

    def counting(*args, **kwargs):
        opened.append("sam")
        return real(*args, **kwargs)

    monkeypatch.setattr(jobs, "SamBundle", counting)
    store = Store.create(tmp_path / "s.zarr")
    stage = jobs.LabelStage(
        store.root,
        stub_bundles["sam-batched"],
        stub_bundles["clip"],
        load_label_config(None, ("amg.points_per_side=4", "min_segment_pixels=10")),
        LabelsProvenance(providers="cpu"),
        LabelOptions(captioner=str(stub_bundles["captioner"])),  # an ONNX captioner travels as its folder
        progress=False,
    )
    stage.models()
    shipped = pickle.loads(pickle.dumps(stage))
    assert shipped._models is None and opened == ["sam"]
    for name in ("room0", "room2"):
        with store.lock_scene(name) as lock:
            shipped(scans / name, lock)
    assert opened == ["sam", "sam"] and store.scenes() == ["room0", "room2"]
    assert all(store.scene(name).has_captions for name in ("room0", "room2"))
