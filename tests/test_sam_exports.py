"""SAM encoder exports as users have them: inputs named whatever the exporter chose, in both conventions,
from segment-anything's ImageEncoderViT shape (labeler.stubs.sam.TinySamImageEncoder, random weights).

The reference is the torch module itself on segment-anything's own preprocessing (resize the long side to
1024, normalise with the pixel mean/std, zero-pad bottom-right), written out here independently."""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from click.testing import CliRunner
from hf_models import accepted_line, rename_tensors

from liftgs.labeler.amg import AmgConfig, MaskGenerator
from liftgs.labeler.bundles import SamBundle
from liftgs.labeler.cli import main as label_main
from liftgs.labeler.stubs.sam import TinySamImageEncoder, export_sam_encoder
from liftgs.labeler.synth.scan import SynthOptions, write_synthetic_scan
from liftgs.schemas.bundles import SAM_PIXEL_MEAN, SAM_PIXEL_STD, BundleError
from liftgs.schemas.store import Store
from liftgs.schemas.text_tower import ClipTextTower

EXPORTS = [
    ("nchw", "x"),
    ("nchw", "input"),
    ("nchw", "pixel_values"),
    ("nchw", "image"),
    ("hwc", "input_image"),
    ("hwc", "x"),
    ("hwc", "image"),
]


def _reference_embeddings(rgb: np.ndarray) -> np.ndarray:
    h, w = rgb.shape[:2]
    scale = 1024 / max(h, w)
    nh, nw = int(h * scale + 0.5), int(w * scale + 0.5)
    x = cv2.resize(rgb, (nw, nh), interpolation=cv2.INTER_LINEAR).astype(np.float32)
    x = (x - np.float32(SAM_PIXEL_MEAN)) / np.float32(SAM_PIXEL_STD)
    padded = np.zeros((1024, 1024, 3), np.float32)
    padded[:nh, :nw] = x
    with torch.no_grad():
        return TinySamImageEncoder()(torch.from_numpy(padded.transpose(2, 0, 1)[None].copy())).numpy()


def _bundle(stub_bundles, folder: Path, **export) -> Path:
    """The stub bundle's decoder with a swapped-in encoder, without bundle.json (nothing to fix by hand)."""
    shutil.copytree(stub_bundles["sam"], folder)
    (folder / "bundle.json").unlink()
    export_sam_encoder(folder / "encoder.onnx", **export)
    return folder


@pytest.fixture(scope="module")
def frame() -> np.ndarray:
    return np.random.default_rng(5).integers(0, 255, (180, 240, 3), dtype=np.uint8)


@pytest.mark.parametrize(("convention", "name"), EXPORTS)
def test_an_encoder_export_is_used_whatever_its_input_is_called(
    stub_bundles, tmp_path: Path, frame: np.ndarray, convention: str, name: str
):
    folder = _bundle(
        stub_bundles, tmp_path / "sam", architecture="tiny-vit", convention=convention, input_name=name
    )
    bundle = SamBundle(folder)
    assert bundle.inferred and bundle.spec.encoder_input == name
    assert bundle.spec.encoder_convention == convention and bundle.spec.encoder_output == "image_embeddings"
    np.testing.assert_allclose(bundle.encode(frame).embeddings, _reference_embeddings(frame), atol=2e-4)
    # and it labels the frame: prompts through the decoder, masks at the frame's size
    masks = MaskGenerator(bundle, AmgConfig(points_per_side=4, pred_iou_thresh=0.0)).generate(frame)
    assert all(m.segmentation.shape == frame.shape[:2] for m in masks)
    assert not (folder / "bundle.json").exists()


@pytest.mark.parametrize(("convention", "name"), [("nchw", "x"), ("hwc", "pixel_values")])
def test_liftgs_label_labels_a_frame_with_such_an_export(
    stub_bundles, tmp_path: Path, convention: str, name: str
):
    scan = write_synthetic_scan(
        tmp_path / "scans" / "room",
        7,
        SynthOptions(frames=1, width=96, height=72, depth_width=96, depth_height=72, objects=3),
    )
    sam = _bundle(stub_bundles, tmp_path / "sam", convention=convention, input_name=name, output_name="emb")
    out = tmp_path / "s.zarr"
    args = [str(scan), "--sam", str(sam), "--clip", str(stub_bundles["clip"]), "--out", str(out)]
    result = CliRunner().invoke(label_main, [*args, "--set", "amg.points_per_side=8"])
    assert result.exit_code == 0, result.output
    assert f"no bundle.json in {sam}" in result.output and f"'encoder_input': '{name}'" in result.output
    scene = Store.open(out).scene("room")
    assert scene.num_frames == 1 and scene.array("labels", "segments/features").shape[0] > 0
    recorded = scene.part_attrs("labels")["provenance"]["bundles"]["sam"]
    assert recorded["encoder_input"] == name and recorded["encoder_convention"] == convention
    assert not (sam / "bundle.json").exists()
    # --print-bundle shows the inferred settings as bundle.json files to save; saved, they are used as is
    clip = tmp_path / "clip"
    shutil.copytree(stub_bundles["clip"], clip)
    (clip / "bundle.json").unlink()
    result = CliRunner().invoke(label_main, ["--sam", str(sam), "--clip", str(clip), "--print-bundle"])
    assert result.exit_code == 0, result.output
    printed = json.loads(result.output)
    assert printed["sam"]["encoder_input"] == name and printed["clip"]["token_output"] == "token_embeds"
    (sam / "bundle.json").write_text(json.dumps(printed["sam"]))
    (clip / "bundle.json").write_text(json.dumps(printed["clip"]))
    saved = SamBundle(sam)
    assert not saved.inferred and json.loads(json.dumps(asdict(saved.spec))) == printed["sam"]
    text = ClipTextTower(clip)
    assert not text.inferred and json.loads(json.dumps(asdict(text.spec))) == printed["clip"]


class _Odd(torch.nn.Module):
    def __init__(self, out_channels: int = 256) -> None:
        super().__init__()
        self.out_channels = out_channels

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return torch.nn.functional.avg_pool2d(image[:, :1], 16).repeat(1, self.out_channels, 1, 1)


def _export_odd(path: Path, example: torch.Tensor, out_channels: int = 256, names=("x",)) -> None:
    from liftgs.labeler.stubs import export_onnx

    export_onnx(_Odd(out_channels), (example,), path, input_names=list(names), output_names=["emb"])


def test_wrongly_shaped_exports_get_errors_that_say_what_was_found_expected_and_how_to_fix(
    stub_bundles, tmp_path: Path
):
    folder = _bundle(stub_bundles, tmp_path / "sam")
    # four channels: no bundle.json can change what the graph takes
    _export_odd(folder / "encoder.onnx", torch.zeros(1, 4, 1024, 1024))
    with pytest.raises(BundleError) as err:
        SamBundle(folder)
    text = str(err.value)
    assert str(folder / "encoder.onnx") in text and "x rank 4 float32 shape [1, 4, 1024, 1024]" in text
    assert "[batch, 3, S, S]" in text and "no bundle.json can change" in text
    # 128 embedding channels
    _export_odd(folder / "encoder.onnx", torch.zeros(1, 3, 1024, 1024), out_channels=128)
    with pytest.raises(BundleError, match=r"0 outputs look like image embeddings \[batch, 256, h, w\]"):
        SamBundle(folder)
    # a convention stated against the shape: the message gives a bundle.json that is accepted
    export_sam_encoder(folder / "encoder.onnx", input_name="x")
    (folder / "bundle.json").write_text(json.dumps({"kind": "sam", "encoder_convention": "hwc"}))
    with pytest.raises(BundleError) as err:
        SamBundle(folder)
    suggested = str(err.value).split("write ", 1)[1].split(" or leave", 1)[0]
    (folder / "bundle.json").write_text(suggested)
    assert SamBundle(folder).spec.encoder_convention == "nchw"
    # a name that is not there: the found inputs and a bundle.json naming one of them
    (folder / "bundle.json").write_text(json.dumps({"kind": "sam", "encoder_input": "image"}))
    with pytest.raises(BundleError) as err:
        SamBundle(folder)
    text = str(err.value)
    assert "no input named 'image'" in text and "found inputs: x rank 4" in text
    (folder / "bundle.json").write_text(text.split(f"{folder / 'bundle.json'}: ")[-1])
    assert SamBundle(folder).spec.encoder_input == "x"
    # a misspelt setting is named, not ignored
    (folder / "bundle.json").write_text(json.dumps({"kind": "sam", "encoder_input_name": "x"}))
    with pytest.raises(BundleError, match=r"unknown setting\(s\) \['encoder_input_name'\]"):
        SamBundle(folder)


def test_a_decoder_with_renamed_tensors_is_mapped_by_bundle_json(stub_bundles, tmp_path: Path, frame):
    """The refusal prints the bundle.json that maps the official names to the export's; written back, it
    is accepted and the masks are the official export's."""
    folder = tmp_path / "sam"
    shutil.copytree(stub_bundles["sam-batched"], folder)
    rename_tensors(folder / "decoder.onnx", {"point_coords": "coords", "iou_predictions": "scores"})
    with pytest.raises(BundleError, match="missing input 'point_coords'") as err:
        SamBundle(folder)
    line = accepted_line(str(err.value), folder / "bundle.json")
    spec = json.loads(line)
    assert spec["decoder_inputs"] == {"point_coords": "coords"}
    assert spec["decoder_outputs"] == {"iou_predictions": "scores"}
    (folder / "bundle.json").write_text(line)
    renamed, official = SamBundle(folder), SamBundle(stub_bundles["sam-batched"])
    points = np.array([[40.0, 30.0], [200.0, 150.0]])
    image = official.encode(frame)
    for a, b in zip(renamed.decode_points(image, points), official.decode_points(image, points), strict=True):
        np.testing.assert_array_equal(a, b)
