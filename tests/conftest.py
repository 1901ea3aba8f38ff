"""Shared fixtures: stub bundles and synthetic scans are built once per test session."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# A fixed thread count: the bit-for-bit training tests must not follow a passing load (schemas.cpu);
# tests/test_cpu.py lifts it where it tests the following.
os.environ.setdefault("LIFTGS_THREADS", str(len(os.sched_getaffinity(0))))

SHARED_DATA = Path(
    os.environ.get("LIFTGS_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data")
)
SEVEN_SCENES = SHARED_DATA / "7scenes-sample"


@pytest.fixture(scope="session")
def seven_scenes() -> Path:
    if not (SEVEN_SCENES / "camera-intrinsics.txt").exists():
        pytest.skip(f"real 7-Scenes sample not found at {SEVEN_SCENES}")
    return SEVEN_SCENES


@pytest.fixture(scope="session")
def stub_bundles(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    from liftgs.labeler.stubs.build import build_stubs

    return build_stubs(tmp_path_factory.mktemp("stubs"))


@pytest.fixture(scope="session")
def synth_scan(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One synthetic room, 6 frames, colour 320x240 and depth/ground truth 160x120."""
    from liftgs.labeler.synth.scan import SynthOptions, write_synthetic_scan

    opts = SynthOptions(frames=6, width=320, height=240, depth_width=160, depth_height=120, objects=6)
    return write_synthetic_scan(tmp_path_factory.mktemp("synth") / "synth0000_00", 0, opts)


@pytest.fixture(scope="session")
def unseen_rooms(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Three synthetic rooms no stub was calibrated on (seeds 300-302): 6 frames, colour, depth and
    ground truth at 320x240, 8 objects each."""
    from liftgs.labeler.synth.scan import SynthOptions, write_synthetic_scan

    opts = SynthOptions(frames=6, width=320, height=240, depth_width=320, depth_height=240, objects=8)
    folder = tmp_path_factory.mktemp("unseen")
    return [write_synthetic_scan(folder / f"synth{seed}_00", seed, opts) for seed in (300, 301, 302)]


@pytest.fixture(scope="session")
def synth_scan_full_res(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Colour and 2D ground truth at the same 640x480 resolution (for mask IoU checks)."""
    from liftgs.labeler.synth.scan import SynthOptions, write_synthetic_scan

    opts = SynthOptions(frames=4, width=640, height=480, depth_width=640, depth_height=480, objects=6)
    return write_synthetic_scan(tmp_path_factory.mktemp("synth_full") / "synth0001_00", 1, opts)


@pytest.fixture(scope="session")
def labeled_store(stub_bundles, synth_scan, tmp_path_factory):
    """The synthetic scan labeled with the stub bundles, fused with training windows (3 frames, stride 2)."""
    from click.testing import CliRunner

    from liftgs.labeler.cli import main as label_main
    from liftgs.labeler.fuse_cli import main as fuse_main
    from liftgs.schemas.store import Store

    out = tmp_path_factory.mktemp("labeled") / "store.zarr"
    args = [str(synth_scan), "--out", str(out)]
    result = CliRunner().invoke(
        label_main,
        [
            *args,
            "--sam",
            str(stub_bundles["sam-batched"]),
            "--clip",
            str(stub_bundles["clip"]),
            "--set",
            "amg.points_per_side=16",
        ],
    )
    assert result.exit_code == 0, result.output
    result = CliRunner().invoke(fuse_main, [*args, "--window", "3", "--window-stride", "2"])
    assert result.exit_code == 0, result.output
    return Store.open(out)


@pytest.fixture(scope="session")
def lifted_room(labeled_store, stub_bundles, synth_scan):
    """The labeled room for the training-free methods (evaluation.lifting, evaluation.ceiling): its
    whole-scene cloud, its points' lifted features, "the <colour> <category>" with the instance id of each
    object, and the stub CLIP's text tower as an encode function (texts -> [Q,F])."""
    from types import SimpleNamespace

    from liftgs.evaluation.lifting import lift_features
    from liftgs.labeler.synth.scan import read_ground_truth
    from liftgs.schemas.text_tower import ClipTextTower

    scene = labeled_store.scene(synth_scan.name)
    cloud = scene.chunk(0)
    objects = read_ground_truth(synth_scan)["instances"]
    clip = ClipTextTower(stub_bundles["clip"])
    return SimpleNamespace(
        scene=scene,
        cloud=cloud,
        features=lift_features(scene, cloud.xyz),
        queries=[(f"the {o['color']} {o['category']}", o["instance_id"]) for o in objects],
        encode=lambda texts: clip.encode_texts(texts)[0],
    )


@pytest.fixture(scope="session")
def trained_run(labeled_store, tmp_path_factory) -> Path:
    """A run folder: the small model trained for 20 steps on labeled_store (fewer leave every mask below
    0.5 everywhere: no instance predictions to test the writers on)."""
    from liftgs.trainer.data.dataset import DataConfig
    from liftgs.trainer.train import TrainConfig, train

    run = tmp_path_factory.mktemp("trained") / "run"
    config = TrainConfig(
        steps=20, warmup=1, lr=1e-3, preview_every=0, data=DataConfig(width=32, height=24, min_pixels=20)
    )
    train([labeled_store], run, config, progress=False)
    return run


@pytest.fixture(scope="session")
def run_args(trained_run, stub_bundles, labeled_store) -> list[str]:
    """The arguments liftgs-query and liftgs-eval share: trained_run, the stub CLIP, labeled_store."""
    clip, store = str(stub_bundles["clip"]), str(labeled_store.root)
    return ["--ckpt", str(trained_run), "--clip", clip, "--store", store]
