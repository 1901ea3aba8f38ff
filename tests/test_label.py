"""liftgs-label end to end: labels against ground truth, resume after SIGKILL, shards, locks, faults."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from liftgs.labeler.cli import main as label_main
from liftgs.labeler.synth.room import LABEL_IDS
from liftgs.labeler.synth.scan import SynthOptions, read_ground_truth, write_synthetic_scan
from liftgs.schemas.inspect_cli import main as inspect_main
from liftgs.schemas.part_writer import PartWriter
from liftgs.schemas.store import Store
from liftgs.schemas.text_tower import ClipTextTower
from liftgs.schemas.validate import validate_store

SMALL = SynthOptions(frames=3, width=160, height=120, depth_width=160, depth_height=120, objects=4)
FAST = ["--set", "amg.points_per_side=8", "--set", "min_segment_pixels=30"]


def _bundles(stub_bundles) -> list[str]:
    return ["--sam", str(stub_bundles["sam-batched"]), "--clip", str(stub_bundles["clip"])]


def _valid(store_path: Path) -> None:
    result = CliRunner().invoke(inspect_main, [str(store_path)])
    assert result.exit_code == 0 and "valid" in result.output, result.output


def _label_arrays(store: Store) -> dict[str, np.ndarray]:
    out = {}
    for scene in store.scenes():
        reader = store.scene(scene)
        for name in (
            "frames/frame_index",
            "frames/color",
            "frames/depth",
            "semantics",
            "segments/features",
            "segments/frame_offset",
            "segments/area",
            "segments/box",
        ):
            out[f"{scene}/{name}"] = np.asarray(reader.array("labels", name)[:])
    return out


def test_pseudo_labels_cover_objects_and_match_colour_words(stub_bundles, synth_scan: Path, tmp_path: Path):
    out = tmp_path / "store.zarr"
    result = CliRunner().invoke(
        label_main,
        [
            str(synth_scan),
            *_bundles(stub_bundles),
            "--out",
            str(out),
            "--frame-stride",
            "2",
            "--set",
            "amg.points_per_side=16",
        ],
    )
    assert result.exit_code == 0, result.output
    assert (
        "3 frames labeled" in result.output
        and "segments/frame" in result.output
        and "model calls" in result.output
    )
    _valid(out)
    store = Store.open(out)
    scene = store.scene(synth_scan.name)
    prov = scene.part_attrs("labels")["provenance"]
    assert prov["config"]["amg"]["points_per_side"] == 16 and len(prov["models"]["sam"]["decoder.onnx"]) == 64
    clip = ClipTextTower(stub_bundles["clip"])
    gt = {i["instance_id"]: i["color"] for i in read_ground_truth(synth_scan)["instances"]}
    words = sorted(set(gt.values()))
    text, _ = clip.encode_texts(words)
    from liftgs.labeler.scans import open_scan

    reader = open_scan(synth_scan)
    checked = surfaces = 0
    for t in range(scene.num_frames):
        frame = scene.frame(t)
        truth = reader.load(reader.records[frame.frame_index])
        instance = truth.instance  # 160x120, labels at 320x240
        semantics = frame.semantics[::2, ::2]
        segs = scene.segments(t)
        assert segs.features.dtype == np.float16 and len(segs.features) == semantics.max() + 1
        np.testing.assert_allclose(np.linalg.norm(segs.features.astype(np.float32), axis=1), 1.0, atol=2e-3)
        for iid, color in gt.items():
            target = instance == iid
            if target.sum() < 400:
                continue
            ious = [
                ((semantics == s) & target).sum() / ((semantics == s) | target).sum()
                for s in range(len(segs.features))
            ]
            best = int(np.argmax(ious))
            assert ious[best] >= 0.8, f"frame {t} instance {iid}: best IoU {ious[best]:.2f}"
            assert words[int(np.argmax(segs.features[best].astype(np.float32) @ text.T))] == color
            checked += 1
        for surface in ("wall", "floor", "ceiling"):  # one segment each, not one for all three
            target = truth.label == LABEL_IDS[surface]
            if target.sum() < 400:
                continue
            covered = [((semantics == s) & target).sum() for s in range(len(segs.features))]
            best = int(np.argmax(covered))
            purity = covered[best] / (semantics == best).sum()
            assert purity >= 0.95 and covered[best] >= 0.8 * target.sum(), f"frame {t} {surface}"
            surfaces += 1
    assert checked >= 6 and surfaces >= 6


def test_real_7scenes_sample_labels(stub_bundles, seven_scenes: Path, tmp_path: Path):
    """Real sensor frames (noise, blur, holes) through the whole labeler. The stub SAM is no trained model:
    its IoU and stability estimates on real photographs sit below SAM's thresholds, so this run lowers them
    through the config, as a user would for a weaker model."""
    out = tmp_path / "real.zarr"
    relaxed = [
        "--set",
        "amg.points_per_side=12",
        "--set",
        "amg.pred_iou_thresh=0.5",
        "--set",
        "amg.stability_score_thresh=0.8",
    ]
    result = CliRunner().invoke(
        label_main,
        [str(seven_scenes), *_bundles(stub_bundles), "--out", str(out), "--frame-stride", "34", *relaxed],
    )
    assert result.exit_code == 0, result.output
    assert "3 frames labeled, 0 failed" in result.output
    _valid(out)
    scene = Store.open(out).scene("7scenes-sample")
    assert scene.num_frames == 3 and list(scene.frame_indices) == [0, 34, 68]
    per_frame = np.diff(scene.segment_offsets)
    assert np.all(per_frame >= 1) and np.all(per_frame <= 256), per_frame
    for t in range(3):
        frame = scene.frame(t)
        assert frame.color.shape == (480, 640, 3) and frame.semantics.shape == (480, 640)
        assert (frame.semantics >= 0).mean() > 0.2
        assert frame.depth.shape == (480, 640) and frame.depth.max() < 6.0


def _small_scans(root: Path, n: int) -> Path:
    for i in range(n):
        write_synthetic_scan(root / f"synth{i:04d}_00", 200 + i, SMALL)
    return root


@pytest.mark.slow  # 12 s (make test-slow); resumes are held by tests/test_faults.py and the kill campaigns
def test_killed_run_resumes_to_the_same_store(stub_bundles, tmp_path: Path):
    scans = _small_scans(tmp_path / "scans", 4)
    args = [str(scans), *_bundles(stub_bundles), *FAST]
    assert CliRunner().invoke(label_main, [*args, "--out", str(tmp_path / "ref.zarr")]).exit_code == 0
    target = tmp_path / "killed.zarr"
    proc = subprocess.Popen(
        [sys.executable, "-m", "liftgs.labeler.cli", *args, "--out", str(target)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env={**os.environ},
    )
    deadline = time.time() + 120
    while time.time() < deadline and not (target / "scenes" / "synth0000_00" / "labels").exists():
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    partial = Store.open(target)
    assert 1 <= len(partial.scenes()) < 4 and validate_store(partial) == []
    result = CliRunner().invoke(label_main, [*args, "--out", str(target)])
    assert result.exit_code == 0 and "already done" in result.output, result.output
    reference, resumed = _label_arrays(Store.open(tmp_path / "ref.zarr")), _label_arrays(Store.open(target))
    assert resumed.keys() == reference.keys()
    for key, value in reference.items():
        np.testing.assert_array_equal(resumed[key], value, err_msg=key)
    _valid(target)


def test_shards_in_parallel_and_a_locked_scene(stub_bundles, tmp_path: Path):
    scans = _small_scans(tmp_path / "scans", 3)
    out = tmp_path / "s.zarr"
    Store.create(out)
    args = [str(scans), *_bundles(stub_bundles), *FAST, "--out", str(out)]
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "liftgs.labeler.cli", *args, "--shard", f"{i}/2"],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for i in range(2)
    ]
    outputs = [p.communicate(timeout=300)[0] for p in procs]
    assert all(p.returncode == 0 for p in procs), outputs
    assert Store.open(out).scenes() == ["synth0000_00", "synth0001_00", "synth0002_00"]
    _valid(out)
    # another process holds scene synth0000_00: a second writer refuses it and leaves it alone
    store = Store.open(out)
    before = _label_arrays(store)
    with store.lock_scene("synth0000_00"):
        result = CliRunner().invoke(label_main, [*args, "--overwrite"])
    assert result.exit_code == 0 and "1 locked elsewhere" in result.output, result.output
    after = _label_arrays(Store.open(out))
    np.testing.assert_array_equal(after["synth0000_00/semantics"], before["synth0000_00/semantics"])


def test_disk_full_ends_with_a_message_and_a_valid_store(stub_bundles, tmp_path: Path, monkeypatch):
    scans = _small_scans(tmp_path / "scans", 2)
    out = tmp_path / "s.zarr"
    args = [str(scans), *_bundles(stub_bundles), *FAST, "--out", str(out)]
    original = PartWriter.commit
    calls = {"n": 0}

    def commit_then_fill_the_disk(self, provenance):
        calls["n"] += 1
        if calls["n"] == 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        return original(self, provenance)

    monkeypatch.setattr(PartWriter, "commit", commit_then_fill_the_disk)
    result = CliRunner().invoke(label_main, args)
    assert result.exit_code == 1 and "No space left on device" in result.output
    assert "free space and rerun to resume" in result.output
    store = Store.open(out)
    assert store.scenes() == ["synth0000_00"] and validate_store(store) == []
    assert not list((out / ".staging").iterdir())
    monkeypatch.setattr(PartWriter, "commit", original)
    assert CliRunner().invoke(label_main, args).exit_code == 0
    assert Store.open(out).scenes() == ["synth0000_00", "synth0001_00"]


def test_bad_bundle_fails_before_any_frame_and_bad_frames_are_recorded(stub_bundles, tmp_path: Path):
    scans = _small_scans(tmp_path / "scans", 1)
    bad = tmp_path / "clip-bad"
    bad.mkdir()
    for f in Path(stub_bundles["clip"]).iterdir():
        (bad / f.name).write_bytes(f.read_bytes())
    spec = json.loads((bad / "bundle.json").read_text())
    spec["image_input"] = "pixel_values"
    (bad / "bundle.json").write_text(json.dumps(spec))
    result = CliRunner().invoke(
        label_main,
        [
            str(scans),
            "--sam",
            str(stub_bundles["sam"]),
            "--clip",
            str(bad),
            "--out",
            str(tmp_path / "s.zarr"),
        ],
    )
    assert (
        result.exit_code == 2
        and "missing input 'pixel_values'" in result.output
        and "found inputs" in result.output
    )
    assert not (tmp_path / "s.zarr").exists()

    (scans / "synth0000_00" / "color" / "1.jpg").write_bytes(b"\xff\xd8\xff\xe0 truncated")
    args = [str(scans), *_bundles(stub_bundles), *FAST, "--out", str(tmp_path / "k.zarr")]
    result = CliRunner().invoke(label_main, args)
    assert result.exit_code == 0 and "2 frames labeled, 1 failed" in result.output, result.output
    rows = Store.open(tmp_path / "k.zarr").frame_table().to_pylist()
    assert [(r["frame_id"], r["status"]) for r in rows] == [("0", "ok"), ("1", "failed"), ("2", "ok")]
    assert "truncated JPEG" in rows[1]["reason"]
    failed = CliRunner().invoke(label_main, [*args[:-1], str(tmp_path / "f.zarr"), "--on-error", "fail"])
    assert failed.exit_code == 1 and "color/1.jpg" in failed.output
    assert Store.open(tmp_path / "f.zarr").scenes() == []


@pytest.mark.parametrize("providers", ["cuda"])
def test_cuda_provider_without_onnxruntime_gpu_is_a_clear_error(stub_bundles, tmp_path: Path, providers):
    import onnxruntime as ort

    if "CUDAExecutionProvider" in ort.get_available_providers():
        pytest.skip("onnxruntime-gpu is installed here")
    result = CliRunner().invoke(
        label_main,
        [str(tmp_path), *_bundles(stub_bundles), "--out", str(tmp_path / "s"), "--providers", providers],
    )
    assert result.exit_code == 2 and "onnxruntime-gpu" in result.output


def test_a_bad_frame_stride_is_refused_before_the_bundles_load(synth_scan, tmp_path: Path):
    for stride in ("0", "-2"):
        args = [str(synth_scan), "--sam", "nowhere", "--clip", "nowhere", "--out", str(tmp_path / "s.zarr")]
        result = CliRunner().invoke(label_main, [*args, "--frame-stride", stride])
        assert result.exit_code == 2 and "--frame-stride" in result.output, result.output
    assert not (tmp_path / "s.zarr").exists()


def test_a_bad_setting_is_refused_before_any_frame(synth_scan, stub_bundles, tmp_path: Path):
    out = tmp_path / "s.zarr"
    args = [
        str(synth_scan),
        "--sam",
        str(stub_bundles["sam"]),
        "--clip",
        str(stub_bundles["clip"]),
        "--out",
        str(out),
    ]
    result = CliRunner().invoke(label_main, [*args, "--set", "amg.pred_iou_thresh=high"])
    assert result.exit_code == 2 and "amg.pred_iou_thresh must be a number, got 'high'" in result.output
    assert not out.exists()
