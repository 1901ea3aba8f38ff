"""`make test-faults`: real `kill -9` of liftgs-label, liftgs-fuse and liftgs-train at random moments, then
a rerun (a resume for training), compared with an uninterrupted run. Prints "<stage>: N/N identical, N/N
killed mid-run"; a campaign in which a planned kill did not land (the job finished first) fails.

N kills per stage: LIFTGS_KILLS (default 5); the moments are uniform over the uninterrupted run's wall
time, drawn from LIFTGS_KILL_SEED (default 0), and printed so a failure can be replayed.
"""

from __future__ import annotations

import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from faults import store_digest

from liftgs.labeler.synth.scan import SynthOptions, write_synthetic_scan

pytestmark = pytest.mark.slow

KILLS = int(os.environ.get("LIFTGS_KILLS", "5"))
RNG = random.Random(int(os.environ.get("LIFTGS_KILL_SEED", "0")))
BIN = Path(sys.executable).parent
FAST = ["--set", "amg.points_per_side=8", "--set", "min_segment_pixels=30"]
OPTS = SynthOptions(frames=6, width=160, height=120, depth_width=160, depth_height=120, objects=4)


def _run(cmd: list[str], kill_after: float | None = None) -> tuple[int, float]:
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    if kill_after is not None:
        try:
            proc.wait(timeout=kill_after)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGKILL)
    _, err = proc.communicate()
    code = proc.returncode
    if kill_after is None and code != 0:
        raise AssertionError(f"{cmd} exited {code}: {err.decode()[-2000:]}")
    return code, time.perf_counter() - start


def _campaign(stage: str, command, digest, fresh) -> None:
    """command(out) -> argv; digest(out) -> what must match; fresh() -> a new output path. Every planned
    kill must land while the job runs: a run that finished before its moment is tried again at half the
    moment (at most 4 times), and a campaign with a kill that never landed fails."""
    reference = fresh()
    _, seconds = _run(command(reference))
    expected = digest(reference)
    moments = sorted(RNG.uniform(0.05, 0.9) * seconds for _ in range(KILLS))
    identical, landed = 0, []
    problems = []
    for moment in moments:
        for _try in range(4):
            out = fresh()
            code, _ = _run(command(out), kill_after=moment)
            if code == -signal.SIGKILL:
                break
            moment /= 2  # it finished first (this run was faster than the reference)
        else:
            problems.append(f"no kill landed: each run finished before its moment (last {moment:.2f} s)")
            continue
        landed.append(moment)
        _run(command(out))  # the rerun (the commands resume)
        if digest(out) == expected:
            identical += 1
        else:
            problems.append(f"killed at {moment:.2f} s: differs")
    print(
        f"\n{stage}: {identical}/{KILLS} identical, {len(landed)}/{KILLS} killed mid-run (at "
        f"{', '.join(f'{m:.2f}' for m in landed)} s of a {seconds:.2f} s run)"
    )
    assert len(landed) == KILLS > 0, problems
    assert identical == KILLS, problems


@pytest.fixture(scope="module")
def scans(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("campaign_scans")
    for i in range(3):
        write_synthetic_scan(root / f"room{i}", 400 + i, OPTS)
    return root


def _fresh(tmp_path: Path):
    trials = iter(range(1000))
    return lambda: tmp_path / f"t{next(trials)}" / "store.zarr"


def test_fuse_killed_at_random_moments(scans: Path, tmp_path: Path):
    _campaign(
        "liftgs-fuse",
        lambda out: [str(BIN / "liftgs-fuse"), str(scans), "--out", str(out), "--window", "3"],
        store_digest,
        _fresh(tmp_path),
    )


def test_label_killed_at_random_moments(stub_bundles, scans: Path, tmp_path: Path):
    bundles = ["--sam", str(stub_bundles["sam-batched"]), "--clip", str(stub_bundles["clip"])]
    _campaign(
        "liftgs-label",
        lambda out: [str(BIN / "liftgs-label"), str(scans), *bundles, *FAST, "--out", str(out)],
        store_digest,
        _fresh(tmp_path),
    )


def test_train_killed_at_random_moments(labeled_store, tmp_path: Path):
    config = tmp_path / "train.json"
    config.write_text(
        '{"steps": 8, "checkpoint_every": 2, "warmup": 1, "lr": 0.001, "preview_every": 0, '
        '"data": {"width": 32, "height": 24, "min_pixels": 20}}'
    )
    trials = iter(range(1000))

    def command(out: Path) -> list[str]:
        return [
            str(BIN / "liftgs-train"),
            "--store",
            str(labeled_store.root),
            "--out",
            str(out),
            "--config",
            str(config),
            "--resume",
        ]

    def digest(run: Path) -> tuple[object, ...]:
        state = torch.load(run / "checkpoint.pt", weights_only=True)
        weights = {k: v.numpy().tobytes() for k, v in state["model"].items()}
        leftovers = sorted(p.name for p in run.iterdir() if p.name.endswith(".tmp"))
        return state["step"], weights, (run / "scalars.csv").read_text(), leftovers

    def fresh() -> Path:
        run = tmp_path / f"run{next(trials)}"
        shutil.rmtree(run, ignore_errors=True)
        return run

    _campaign("liftgs-train", command, digest, fresh)
