"""A store fused at another voxel size than the checkpoint's: liftgs-query, liftgs-eval and liftgs-view
refuse it before any work, naming both sizes and the fix; with --rebin they answer and say so."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from liftgs.evaluation.cli import main as eval_main
from liftgs.inference.cli import main as query_main
from liftgs.labeler.fuse_cli import main as fuse_main
from liftgs.schemas.store import Store
from liftgs.schemas.voxel import FUSION_VOXEL, VoxelMismatchError, check_voxel
from liftgs.viewer import cli as view_cli


@pytest.fixture(scope="module")
def fine_store(labeled_store, synth_scan, tmp_path_factory) -> Path:
    """labeled_store's labels with the scan fused again at 2 cm (the model was trained on 5 cm)."""
    out = tmp_path_factory.mktemp("fine") / "store.zarr"
    shutil.copytree(labeled_store.root, out)
    result = CliRunner().invoke(
        fuse_main, [str(synth_scan), "--out", str(out), "--voxel", "0.02", "--overwrite"]
    )
    assert result.exit_code == 0, result.output
    return out


def test_check_voxel_is_the_one_rule():
    assert check_voxel(FUSION_VOXEL, 0.05, "a", "m") is None
    assert check_voxel(0.05 + 1e-12, 0.05, "a", "m") is None  # a float round trip is not a mismatch
    with pytest.raises(VoxelMismatchError, match=r"a: voxelised at 0.1 m, the model m was trained on 0.05 m"):
        check_voxel(0.1, 0.05, "a", "m")
    assert "re-binned into 0.05 m voxels" in check_voxel(0.1, 0.05, "a", "m", rebin=True)


def test_query_refuses_another_voxel_size_unless_rebin(run_args, fine_store, tmp_path: Path):
    args = [*run_args[:-1], str(fine_store)]
    scene = Store.open(fine_store).scenes()[0]
    refused = CliRunner().invoke(
        query_main, [*args, "--scene", scene, "--out", str(tmp_path / "q"), "red box"]
    )
    assert refused.exit_code == 2 and "0.02 m" in refused.output and "--rebin" in refused.output
    assert not (tmp_path / "q").exists()  # refused before anything was written
    out = tmp_path / "r"
    rebinned = CliRunner().invoke(
        query_main, [*args, "--scene", scene, "--out", str(out), "--rebin", "red box"]
    )
    assert rebinned.exit_code == 0, rebinned.output
    assert "re-binned into 0.05 m voxels" in rebinned.output.splitlines()[0]
    report = json.loads((out / "answers.json").read_text())
    assert "re-binned" in report["voxel_note"]
    cloud = Store.open(fine_store).scene(scene).chunk(0)  # answers stay per point of the 2 cm cloud
    assert np.load(out / "masks.npz")["masks"].shape == (1, len(cloud.xyz))


def test_eval_refuses_another_voxel_size_unless_rebin(run_args, fine_store, tmp_path: Path):
    args = [*run_args[:-1], str(fine_store), "--task", "instseg"]
    refused = CliRunner().invoke(eval_main, [*args, "--out", str(tmp_path / "e")])
    assert refused.exit_code == 2 and "0.02 m" in refused.output and "--rebin" in refused.output
    assert not (tmp_path / "e" / "instseg.json").exists()
    rebinned = CliRunner().invoke(eval_main, [*args, "--out", str(tmp_path / "r"), "--rebin"])
    assert rebinned.exit_code == 0, rebinned.output
    assert "note: " in rebinned.output and "re-binned into 0.05 m voxels" in rebinned.output
    assert json.loads((tmp_path / "r" / "instseg.json").read_text())["voxel_notes"]


def test_viewer_refuses_another_voxel_size_unless_rebin(run_args, fine_store, stub_bundles, monkeypatch):
    ckpt, clip = run_args[1], str(stub_bundles["clip"])
    args = [str(fine_store), "--ckpt", ckpt, "--clip", clip, "--port", "0"]
    refused = CliRunner().invoke(view_cli.main, args)
    assert refused.exit_code == 2 and "0.02 m" in refused.output and "--rebin" in refused.output
    served = []
    monkeypatch.setattr(view_cli, "serve_forever", lambda viewer: served.append(viewer) or viewer.close())
    rebinned = CliRunner().invoke(view_cli.main, [*args, "--rebin"])
    assert rebinned.exit_code == 0, rebinned.output
    assert "re-binned into 0.05 m voxels" in rebinned.output and len(served) == 1
