"""The process's CPU share (schemas.cpu): cores from the affinity and the cgroup quota, the LIFTGS_THREADS
override, threads that follow other processes' load, the allocator setting, and the training loop using
them."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from liftgs.schemas import cpu


def test_cgroup_quota_reads_v2_and_v1_files(tmp_path: Path):
    (tmp_path / "cpu.max").write_text("150000 100000\n")
    assert cpu.cgroup_quota(tmp_path) == 1.5
    (tmp_path / "cpu.max").write_text("max 100000\n")
    assert cpu.cgroup_quota(tmp_path) is None
    (tmp_path / "cpu.max").unlink()
    (tmp_path / "cpu").mkdir()
    (tmp_path / "cpu" / "cpu.cfs_quota_us").write_text("300000\n")
    (tmp_path / "cpu" / "cpu.cfs_period_us").write_text("100000\n")
    assert cpu.cgroup_quota(tmp_path) == 3.0
    (tmp_path / "cpu" / "cpu.cfs_quota_us").write_text("-1\n")
    assert cpu.cgroup_quota(tmp_path) is None
    assert cpu.cgroup_quota(tmp_path / "absent") is None


def test_available_cores_is_the_affinity_capped_by_the_quota(monkeypatch):
    affinity = len(os.sched_getaffinity(0))
    monkeypatch.setattr(cpu, "cgroup_quota", lambda: None)
    assert cpu.available_cores() == affinity
    monkeypatch.setattr(cpu, "cgroup_quota", lambda: 0.5)  # half a core: still one thread
    assert cpu.available_cores() == 1
    monkeypatch.setattr(cpu, "cgroup_quota", lambda: affinity + 8.0)
    assert cpu.available_cores() == affinity


def test_liftgs_threads_overrides_and_is_checked(monkeypatch):
    monkeypatch.setenv(cpu.THREADS_ENV, "3")
    assert cpu.thread_limit() == 3
    share = cpu.FairShare()
    monkeypatch.setattr(cpu, "others_running", lambda cores: 5)
    assert [share.threads() for _ in range(4)] == [3, 3, 3, 3]  # fixed: never follows the load
    for bad in ("0", "two", "-1"):
        monkeypatch.setenv(cpu.THREADS_ENV, bad)
        with pytest.raises(ValueError, match="LIFTGS_THREADS"):
            cpu.thread_limit()
    monkeypatch.delenv(cpu.THREADS_ENV)
    assert cpu.thread_limit() == cpu.available_cores()


def test_onnx_sessions_take_the_cores_this_process_may_use_not_the_machines(monkeypatch, stub_bundles):
    """threads=0 (every labeler default) is schemas.cpu's limit, not onnxruntime's own default (the
    machine's physical cores, blind to affinity and cgroup quota); an explicit count is kept."""
    from liftgs.schemas.onnx_runtime import open_session

    model = next(stub_bundles["clip"].glob("*.onnx"))
    monkeypatch.setattr(cpu, "available_cores", lambda: 1)  # a container limited to 1 CPU
    monkeypatch.delenv(cpu.THREADS_ENV, raising=False)
    assert open_session(model).get_session_options().intra_op_num_threads == 1
    monkeypatch.setenv(cpu.THREADS_ENV, "3")
    assert open_session(model).get_session_options().intra_op_num_threads == 3
    assert open_session(model, threads=2).get_session_options().intra_op_num_threads == 2


def test_fair_share_follows_a_sustained_load_not_a_passing_one(monkeypatch):
    monkeypatch.delenv(cpu.THREADS_ENV, raising=False)
    monkeypatch.setattr(cpu, "available_cores", lambda: 4)
    load = iter([0, 3, 0, 2, 2, 2, 5, 0, 0, 0])
    monkeypatch.setattr(cpu, "others_running", lambda cores: next(load))
    share = cpu.FairShare(window=3)
    assert [share.threads() for _ in range(10)] == [4, 4, 4, 4, 4, 2, 2, 4, 4, 4]
    assert cpu.FairShare(share_of=2).limit == 2  # two ranks of one CPU job split the cores


@pytest.mark.skipif(not Path("/proc/stat").exists(), reason="Linux /proc")
def test_others_running_sees_a_busy_process():
    if (os.cpu_count() or 1) > cpu.available_cores():
        pytest.skip("the machine has more cores than this process: the count is scaled, not exact")
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.3)
        seen = [cpu.others_running(cpu.available_cores()) for _ in range(20)]
    finally:
        busy.kill()
        busy.wait()
    assert max(seen) >= 1


def test_keep_freed_memory_respects_the_users_settings(monkeypatch):
    monkeypatch.setenv(cpu.MALLOC_ENV, "system")
    assert cpu.keep_freed_memory() is False
    monkeypatch.delenv(cpu.MALLOC_ENV)
    monkeypatch.setenv("MALLOC_MMAP_THRESHOLD_", "65536")
    assert cpu.keep_freed_memory() is False
    monkeypatch.delenv("MALLOC_MMAP_THRESHOLD_")
    glibc = os.confstr("CS_GNU_LIBC_VERSION") if hasattr(os, "confstr") else None
    assert cpu.keep_freed_memory() is bool(glibc and glibc.startswith("glibc"))


def test_training_follows_the_load_and_restores_the_thread_count(labeled_store, tmp_path, monkeypatch):
    """Beside a sustained load of one other thread the loop trains with one thread fewer, and the
    process's thread count is what it was afterwards."""
    from liftgs.trainer.data.dataset import DataConfig
    from liftgs.trainer.train import TrainConfig, train

    monkeypatch.delenv(cpu.THREADS_ENV, raising=False)
    monkeypatch.setattr(cpu, "available_cores", lambda: 2)
    monkeypatch.setattr(cpu, "others_running", lambda cores: 1)
    seen: list[int] = []
    real = torch.set_num_threads
    monkeypatch.setattr(torch, "set_num_threads", lambda n: (seen.append(n), real(n))[1])
    before = torch.get_num_threads()
    config = TrainConfig(steps=4, checkpoint_every=4, warmup=1, data=DataConfig(width=32, height=24))
    train([labeled_store], tmp_path / "run", config, progress=False)
    assert 1 in seen  # one thread fewer once the load lasted 3 samples
    assert torch.get_num_threads() == before
