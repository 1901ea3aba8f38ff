"""The Python API (liftgs.load / read_cloud / store_cloud, Model.encode / ask / write_gaussians) and
liftgs-query on cloud files: the README's example as written, a cloud exported from a store scene and one
written by open3d answered as the store scene is, the refusals, and the Gaussians as a 3DGS PLY read back
with plyfile (the reference implementation's reader) and re-rendered."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
import torch
from click.testing import CliRunner

import liftgs
from liftgs.inference.answer import QueryReport
from liftgs.inference.cli import main as query_main
from liftgs.schemas.ply import SH_C0, gaussian_ply_properties, write_ply
from liftgs.trainer.render import render

ROOT = Path(__file__).resolve().parents[1]
TEXTS = ["the red box", "the green ball", "the blue wall"]


@pytest.fixture(scope="module")
def model(trained_run, stub_bundles):
    return liftgs.load(trained_run, clip=stub_bundles["clip"], device="cpu")


@pytest.fixture(scope="module")
def scene_cloud(labeled_store):
    return liftgs.store_cloud(labeled_store, labeled_store.scenes()[0])


def _same_answers(ours: liftgs.Answers, reference: liftgs.Answers) -> None:
    for a, b in zip(ours, reference, strict=True):
        assert a.text == b.text and a.mask_index == b.mask_index and a.no_match == b.no_match
        np.testing.assert_array_equal(a.mask, b.mask)
        np.testing.assert_allclose(a.probabilities, b.probabilities, atol=1e-6)
        assert a.score == pytest.approx(b.score, abs=1e-6)


def test_the_api_answers_as_liftgs_query_does(model, scene_cloud, labeled_store, run_args, tmp_path):
    encoded = model.encode(scene_cloud)
    answers = model.ask(encoded, TEXTS)
    assert len(answers) == 3 and [a.text for a in answers] == TEXTS
    assert answers.text_s >= 0 and answers.decode_s > 0 and encoded.encode_s > 0
    out = tmp_path / "q"
    result = CliRunner().invoke(
        query_main, [*run_args, "--scene", labeled_store.scenes()[0], "--out", str(out), *TEXTS]
    )
    assert result.exit_code == 0, result.output
    masks = np.load(out / "masks.npz")["masks"]
    report = json.loads((out / "answers.json").read_text())
    for answer, mask, record in zip(answers, masks, report["answers"], strict=True):
        np.testing.assert_array_equal(answer.mask, mask)
        assert answer.score == pytest.approx(record["score"], abs=1e-6)
        assert answer.no_match == record["no_match"]
        if answer.mask.any():
            picked = scene_cloud.xyz[answer.mask]
            np.testing.assert_array_equal(answer.box_min, picked.min(0))
            assert record["box_max"] == pytest.approx(picked.max(0).tolist(), abs=1e-3)
        else:
            assert answer.box_min is None and record["box_min"] is None and answer.no_match
    # a second query set against the same encoding: as if asked alone
    again = model.ask(encoded, TEXTS[1:])
    _same_answers(again, model.ask(model.encode(scene_cloud), TEXTS[1:]))


def test_arrays_are_voxelised_as_fusion_voxelises(model, scene_cloud):
    """Raw points (each fused point p split into p, p + d, p - d inside its voxel; colours as floats):
    voxelised they are the fused cloud again, and the answers are the store scene's."""
    rng = np.random.default_rng(0)
    voxel = model.voxel
    p = scene_cloud.xyz.astype(np.float64)
    low = np.floor(p / voxel) * voxel
    room = np.minimum(p - low, low + voxel - p)  # distance to the voxel's nearer face, per axis
    d = 0.5 * room * rng.uniform(-1, 1, p.shape)
    xyz = np.concatenate([p, p + d, p - d])
    rgb = np.tile(scene_cloud.rgb.astype(np.float64) / 255, (3, 1))
    prepared = liftgs.prepare_cloud(xyz, rgb, voxel)
    np.testing.assert_allclose(prepared.xyz, scene_cloud.xyz, atol=1e-6)
    np.testing.assert_array_equal(prepared.rgb, scene_cloud.rgb)
    _same_answers(model.ask(model.encode(xyz, rgb), TEXTS), model.ask(model.encode(scene_cloud), TEXTS))


@pytest.mark.parametrize("writer", ["liftgs", "open3d-pcd", "open3d-ply"])
def test_a_cloud_file_is_answered_as_its_store_scene(
    writer, model, scene_cloud, run_args, labeled_store, tmp_path
):
    """The scene cloud exported by liftgs (the PLY fusion writes) and by open3d (binary PCD and PLY), asked
    with liftgs-query --cloud: the same masks as the store scene (voxelising a fused cloud again keeps
    every point in its voxel, in the same order)."""
    if writer == "liftgs":
        path = tmp_path / "scene.ply"
        write_ply(path, scene_cloud.xyz, scene_cloud.rgb)
    else:
        path = tmp_path / ("scene.pcd" if writer == "open3d-pcd" else "scene.ply")
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scene_cloud.xyz.astype(np.float64)))
        pcd.colors = o3d.utility.Vector3dVector(scene_cloud.rgb.astype(np.float64) / 255)
        assert o3d.io.write_point_cloud(str(path), pcd)
    cloud = liftgs.read_cloud(path, voxel=model.voxel)
    np.testing.assert_allclose(cloud.xyz, scene_cloud.xyz, atol=1e-6)
    np.testing.assert_array_equal(cloud.rgb, scene_cloud.rgb)
    out = tmp_path / "q"
    args = [a for a in run_args if a not in ("--store", str(labeled_store.root))]
    result = CliRunner().invoke(query_main, [*args, "--cloud", str(path), "--out", str(out), *TEXTS])
    assert result.exit_code == 0, result.output
    report = QueryReport.read(out / "answers.json")  # the one reader of answers.json
    assert report.scene is None and report.source == str(path) and report.points == len(scene_cloud.xyz)
    assert all(a.png is None for a in report.answers)  # no labeled frame to draw from
    expected = model.ask(model.encode(scene_cloud), TEXTS)
    masks = np.load(out / "masks.npz")["masks"]
    np.testing.assert_array_equal(masks, np.stack([a.mask for a in expected]))
    assert [a.points for a in report.answers] == masks.sum(1).tolist()


def test_millimetres_are_refused_and_scaled_back(model, scene_cloud, tmp_path, run_args, labeled_store):
    path = tmp_path / "mm.ply"
    write_ply(path, scene_cloud.xyz * 1000, scene_cloud.rgb)
    with pytest.raises(liftgs.CloudError, match=r"mm.ply: points are a median .* look like millimetres"):
        liftgs.read_cloud(path, voxel=model.voxel)
    cloud = liftgs.read_cloud(path, voxel=model.voxel, scale=0.001)
    np.testing.assert_allclose(cloud.xyz, scene_cloud.xyz, atol=1e-5)
    args = [a for a in run_args if a not in ("--store", str(labeled_store.root))]
    result = CliRunner().invoke(
        query_main, [*args, "--cloud", str(path), "--out", str(tmp_path / "q"), "red box"]
    )
    assert result.exit_code == 2 and "--cloud-scale" in result.output and "mm.ply" in result.output
    scaled = [*args, "--cloud", str(path), "--cloud-scale", "0.001", "--out", str(tmp_path / "q"), "red box"]
    assert CliRunner().invoke(query_main, scaled).exit_code == 0


def test_bad_clouds_are_refused_with_the_file_and_what_was_expected(model, scene_cloud, tmp_path, run_args):
    bare = tmp_path / "bare.ply"
    assert o3d.io.write_point_cloud(
        str(bare), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scene_cloud.xyz.astype(np.float64)))
    )
    with pytest.raises(liftgs.CloudError, match=r"bare.ply: the points have no colours"):
        liftgs.read_cloud(bare, voxel=model.voxel)
    with pytest.raises(liftgs.CloudError, match=r"missing.ply: no such file"):
        liftgs.read_cloud(tmp_path / "missing.ply", voxel=model.voxel)
    with pytest.raises(liftgs.CloudError, match=r"arrays: expected colours rgb of shape \[5, 3\]"):
        model.encode(np.zeros((5, 3), np.float32), np.zeros((5, 4), np.uint8))
    with pytest.raises(liftgs.CloudError, match="finite"):
        model.encode(np.full((5, 3), np.nan, np.float32), np.zeros((5, 3), np.uint8))
    fine = liftgs.prepare_cloud(scene_cloud.xyz, scene_cloud.rgb, 0.02)
    refused = r"voxelised at 0.02 m, .* trained on 0.05 m voxels; .*--voxel 0.05, or pass --rebin"
    with pytest.raises(liftgs.CloudError, match=refused):
        model.encode(fine)
    rebinned = model.encode(fine, rebin=True)  # the encoder groups the 2 cm points into its 5 cm voxels
    assert "re-binned into 0.05 m voxels" in rebinned.voxel_note
    assert model.encode(scene_cloud).voxel_note is None
    assert model.ask(rebinned, ["red box"])[0].mask.shape == (len(fine.xyz),)
    with pytest.raises(ValueError, match="non-empty texts"):
        model.ask(model.encode(scene_cloud), [])
    with pytest.raises(liftgs.RunError, match="no checkpoint"):
        liftgs.load(tmp_path, clip=run_args[3])
    both = [*run_args, "--scene", "x", "--cloud", str(bare), "--out", str(tmp_path / "q"), "red box"]
    result = CliRunner().invoke(query_main, both)
    assert result.exit_code == 2 and "not both or neither" in result.output
    assert not (tmp_path / "q").exists()  # refused before anything is written


def test_library_calls_print_nothing(model, scene_cloud, capfd):
    encoded = model.encode(scene_cloud)
    model.ask(encoded, TEXTS)
    captured = capfd.readouterr()
    assert captured.out == "" and captured.err == ""


def test_importing_liftgs_loads_no_model_code():
    code = "import sys, liftgs; print(sorted(m for m in sys.modules if m.startswith(('torch', 'liftgs.'))))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "[]", out.stdout


def test_the_gaussians_ply_has_the_reference_layout_and_renders_the_same(
    model, scene_cloud, labeled_store, tmp_path
):
    """Read back with plyfile (what the reference implementation's loader uses), activated as it
    activates them (exp scales, sigmoid opacity, normalised quaternion, SH DC to RGB), and rendered by the
    project's renderer from a labeled frame's pose: the model's own render, within one Gaussian at the
    1/255 alpha cut-off per channel (max 1/255) and 2e-5 on average."""
    plyfile = pytest.importorskip("plyfile")
    encoded = model.encode(scene_cloud)
    path = model.write_gaussians(encoded, tmp_path / "splat.ply")
    vertex = plyfile.PlyData.read(str(path))["vertex"]
    names = [p.name for p in vertex.properties]
    assert names == gaussian_ply_properties(3) and len(names) == 62
    assert all(p.val_dtype in ("f4", "float32", "float") for p in vertex.properties)
    assert vertex.count == len(scene_cloud.xyz)

    def column(*keys: str) -> torch.Tensor:
        return torch.from_numpy(np.stack([np.asarray(vertex[k]) for k in keys], axis=1).astype(np.float32))

    means = column("x", "y", "z")
    scales = torch.exp(column("scale_0", "scale_1", "scale_2"))
    opacities = torch.sigmoid(column("opacity")[:, 0])
    quats = torch.nn.functional.normalize(column("rot_0", "rot_1", "rot_2", "rot_3"), dim=-1)
    rgb = column("f_dc_0", "f_dc_1", "f_dc_2") * SH_C0 + 0.5
    assert torch.all(column(*(f"f_rest_{i}" for i in range(45))) == 0)
    g = encoded.gaussians
    torch.testing.assert_close(means, g.means, atol=1e-6, rtol=0)
    torch.testing.assert_close(scales, g.scales, atol=0, rtol=1e-5)
    torch.testing.assert_close(opacities, g.opacities.clamp(1e-7, 1 - 1e-7), atol=1e-6, rtol=0)
    frame = labeled_store.scene(labeled_store.scenes()[0]).frame(0)
    h, w = frame.color.shape[:2]
    pose = torch.from_numpy(frame.cam_to_world.astype(np.float32))[None]
    K = torch.from_numpy(frame.K_color.astype(np.float32))[None]
    theirs = render(means, quats, scales, opacities, rgb, pose, K, w, h, backend="torch").values
    ours = render(g.means, g.quats, g.scales, g.opacities, g.rgb, pose, K, w, h, backend="torch").values
    assert ours.std() > 0.01  # the view sees the cloud
    # float32 log / logit round trips move a Gaussian's alpha by ~1e-7; one that sits at 3DGS's 1/255
    # alpha cut-off then drops in or out of a pixel (about 1% of the channels here move by more than 1e-4)
    diff = (theirs - ours).abs()
    assert float(diff.max()) <= 1 / 255 and float(diff.mean()) < 2e-5


def test_the_readme_example_runs_as_written(trained_run, stub_bundles, scene_cloud, tmp_path):
    """The README's Python API block, run in a folder laid out as `make demo` leaves demo-out/."""
    text = (ROOT / "README.md").read_text()
    section = text[text.index("## Python API") :]
    (block,) = re.findall(r"```python\n(.*?)```", section[: section.index("\n## ", 5)], flags=re.S)
    demo = tmp_path / "demo-out"
    (demo / "bundles").mkdir(parents=True)
    (demo / "run").symlink_to(trained_run)
    (demo / "bundles" / "clip").symlink_to(stub_bundles["clip"])
    write_ply(demo / "ply" / "synth0000_00.ply", scene_cloud.xyz, scene_cloud.rgb)
    out = subprocess.run([sys.executable, "-c", block], cwd=tmp_path, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-3000:]
    lines = out.stdout.splitlines()
    assert [line.split(" ")[:3] for line in lines[:2]] == [["the", "red", "box"], ["the", "yellow", "lamp"]]
    assert lines[2].startswith("encode ") and (demo / "gaussians.ply").stat().st_size > 62 * 4 * 100


def test_read_gaussian_ply_activates_as_the_reference_loader(model, scene_cloud, tmp_path):
    """liftgs' reader of any tool's 3DGS PLY (the viewer's) against the encoded Gaussians it came from;
    its covariances against scipy's rotation matrices."""
    from scipy.spatial.transform import Rotation

    from liftgs.schemas.ply import read_gaussian_ply

    encoded = model.encode(scene_cloud)
    g = read_gaussian_ply(model.write_gaussians(encoded, tmp_path / "splat.ply"))
    ref = encoded.gaussians
    np.testing.assert_allclose(g.means, ref.means.numpy(), atol=1e-6)
    np.testing.assert_allclose(g.scales, ref.scales.numpy(), rtol=1e-5)
    np.testing.assert_allclose(g.opacities, ref.opacities.numpy().clip(1e-7, 1 - 1e-7), atol=1e-6)
    np.testing.assert_allclose(g.rgb, ref.rgb.numpy(), atol=1e-6)
    np.testing.assert_allclose(np.abs((g.quats * ref.quats.numpy()).sum(1)), 1, atol=1e-6)
    R = Rotation.from_quat(g.quats[:, [1, 2, 3, 0]].astype(np.float64)).as_matrix()
    expected = R @ (np.eye(3) * g.scales[:, None, :].astype(np.float64) ** 2) @ R.transpose(0, 2, 1)
    np.testing.assert_allclose(g.covariances(), expected, atol=1e-9)
    with pytest.raises(ValueError, match=r"scene.ply: not a 3D Gaussian Splatting PLY: no vertex properties"):
        write_ply(tmp_path / "scene.ply", scene_cloud.xyz, scene_cloud.rgb)
        read_gaussian_ply(tmp_path / "scene.ply")
