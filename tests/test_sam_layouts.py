"""SAM bundles in the layouts users download (#18): Hugging Face / Transformers.js SamModel and Sam2Model
folders made by `liftgs-export sam --hf` from tiny random models of the real architectures
(tests/hf_models.py), the same files laid out as the hubs do (onnx/ subfolder, no bundle.json), and
samexporter's SAM 2 layout. References: transformers' own forward on the same pixels (the exporter's parity
check), the image processors' defaults, and one SAM 2 model agreeing with itself across two layouts."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from hf_models import (
    accepted_line,
    export_sam2_like_samexporter,
    hub_layout,
    rename_tensors,
    tiny_sam,
    tiny_sam2,
)

from liftgs.labeler.amg import AmgConfig, MaskGenerator
from liftgs.labeler.bundles import SamBundle
from liftgs.labeler.cli import main as label_main
from liftgs.labeler.export.cli import main as export_main
from liftgs.labeler.export.common import probe_image
from liftgs.labeler.synth.scan import SynthOptions, write_synthetic_scan
from liftgs.schemas.bundles import SAM_PIXEL_MEAN, SAM_PIXEL_STD, BundleError
from liftgs.schemas.store import Store


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> dict[str, Path]:
    """{"hf-sam": bundle, "hf-sam2": bundle, "sam2": samexporter-style folder, "cli": liftgs-export's output}
    (each model exported once)."""
    root = tmp_path_factory.mktemp("sam-layouts")
    out = {}
    for name, make in (("hf-sam", tiny_sam), ("hf-sam2", tiny_sam2)):
        source = make(root / f"{name}-checkpoint")
        result = CliRunner().invoke(export_main, ["sam", "--hf", str(source), "--out", str(root / name)])
        assert result.exit_code == 0, result.output
        out[name], out[f"{name}-output"] = root / name, result.output  # type: ignore[assignment]
    out["sam2"] = export_sam2_like_samexporter(root / "hf-sam2-checkpoint", root / "sam2")
    return out


@pytest.mark.parametrize("layout", ["hf-sam", "hf-sam2"])
def test_liftgs_export_sam_prints_a_parity_check_and_writes_a_bundle_the_labeler_opens(exported, layout):
    output = exported[f"{layout}-output"]
    assert "parity on a test image" in output and "pred_masks max |onnx - torch|" in output
    assert "OVER" not in output
    diffs = [float(line.rsplit("= ", 1)[1]) for line in output.splitlines() if "max |onnx - torch|" in line]
    assert len(diffs) >= 4 and max(diffs) < 1e-3
    bundle = SamBundle(exported[layout])
    assert bundle.spec.layout == layout and bundle.batched  # the point-batch axis is dynamic
    assert bundle.spec.resize == ("square" if layout == "hf-sam2" else "longest")
    preprocessor = json.loads((exported[layout] / "preprocessor_config.json").read_text())
    np.testing.assert_allclose(np.array(preprocessor["image_mean"]) * 255, SAM_PIXEL_MEAN)
    np.testing.assert_allclose(bundle.spec.pixel_std, SAM_PIXEL_STD)


@pytest.mark.parametrize("layout", ["hf-sam", "hf-sam2"])
def test_a_hub_folder_without_bundle_json_is_detected_and_gives_the_same_masks(exported, tmp_path, layout):
    hub = hub_layout(exported[layout], tmp_path / "hub")
    ours, theirs = SamBundle(exported[layout]), SamBundle(hub)
    assert theirs.inferred and theirs.spec.layout == layout
    assert theirs.spec.encoder == "onnx/vision_encoder.onnx"
    rgb = probe_image(120)
    a, b = ours.encode(rgb), theirs.encode(rgb)
    points = np.array([[20.0, 30.0], [100.0, 60.0]], np.float32)
    low_a, iou_a = ours.decode_points(a, points)
    low_b, iou_b = theirs.decode_points(b, points)
    assert low_a.shape == (2, 3, 256, 256) and iou_a.shape == (2, 3)
    np.testing.assert_array_equal(low_a, low_b)
    np.testing.assert_array_equal(iou_a, iou_b)


def test_sam2_through_samexporter_and_through_hugging_face_give_the_same_masks(exported):
    samexporter, hf = SamBundle(exported["sam2"]), SamBundle(exported["hf-sam2"])
    assert samexporter.inferred and samexporter.spec.layout == "sam2" and samexporter.batched
    assert samexporter.spec.encoder == "sam2.1_hiera_tiny.encoder.onnx"  # found by its name
    rgb = probe_image(90, seed=3)
    a, b = samexporter.encode(rgb), hf.encode(rgb)
    assert a.input_size == (1024, 1024)  # SAM 2 resizes to the square, no padding
    assert sorted(a.extra) == ["high_res_feats_0", "high_res_feats_1"]
    assert a.extra["high_res_feats_0"].shape == (1, 32, 256, 256)
    np.testing.assert_allclose(a.embeddings, b.embeddings, atol=1e-5)
    points = np.array([[5.0, 5.0], [60.0, 40.0], [110.0, 85.0]], np.float32)
    low_a, iou_a = samexporter.decode_points(a, points)
    low_b, iou_b = hf.decode_points(b, points)
    np.testing.assert_allclose(low_a, low_b, atol=1e-5)
    np.testing.assert_allclose(iou_a, iou_b, atol=1e-5)
    # one prompt per call gives what the batch gave (the batched path is not a different model)
    single = samexporter.decode_points(a, points[1:2])[0]
    np.testing.assert_allclose(single, low_a[1:2], atol=1e-5)


def test_sam2_bundles_run_with_sam2s_amg_defaults(exported):
    """SAM2AutomaticMaskGenerator's predicted-IoU filter is 0.8 (SAM 1's 0.88): a SAM 2 bundle uses
    amg.sam2_pred_iou_thresh, a SAM 1 bundle amg.pred_iou_thresh."""
    rgb = probe_image(64)
    for layout, uses in (("hf-sam2", "sam2_pred_iou_thresh"), ("hf-sam", "pred_iou_thresh")):
        bundle = SamBundle(exported[layout])
        counts = {}
        for name, value in (("open", 0.0), ("shut", 1.0)):
            config = AmgConfig(points_per_side=4, stability_score_thresh=0.0, **{uses: value})
            counts[name] = len(MaskGenerator(bundle, config).generate(rgb))
        assert counts["open"] > 0 and counts["shut"] == 0, (layout, counts)
    assert AmgConfig().sam2_pred_iou_thresh == 0.8 and AmgConfig().pred_iou_thresh == 0.88


@pytest.mark.parametrize("layout", ["hf-sam", "sam2"])
def test_liftgs_label_labels_a_scan_with_a_downloaded_layout(exported, tmp_path, stub_bundles, layout):
    scan = write_synthetic_scan(
        tmp_path / "scans" / "room",
        4,
        SynthOptions(frames=2, width=96, height=72, depth_width=96, depth_height=72, objects=3),
    )
    sam = exported[layout]
    if layout == "hf-sam":
        sam = hub_layout(sam, tmp_path / "hub")
    out = tmp_path / "s.zarr"
    # random weights: every filter open, so that segments exist
    settings = ["amg.points_per_side=6", "amg.pred_iou_thresh=0", "amg.sam2_pred_iou_thresh=0"]
    settings += ["amg.stability_score_thresh=0", "min_segment_pixels=1"]
    args = [str(scan), "--sam", str(sam), "--clip", str(stub_bundles["clip"]), "--out", str(out)]
    flags = [flag for s in settings for flag in ("--set", s)]
    result = CliRunner().invoke(label_main, [*args, *flags])
    assert result.exit_code == 0, result.output
    scene = Store.open(out).scene("room")
    assert scene.num_frames == 2 and scene.array("labels", "segments/features").shape[0] > 0
    recorded = scene.part_attrs("labels")["provenance"]["bundles"]["sam"]
    assert recorded["layout"] == layout


RENAMES = {
    "hf-sam": {"input_points": "points", "iou_scores": "scores"},
    "hf-sam2": {"input_points": "points", "iou_scores": "scores"},
    "sam2": {"point_coords": "coords", "masks": "low_res"},
}


@pytest.mark.parametrize("layout", sorted(RENAMES))
def test_decoder_renames_work_for_every_layout_and_the_refusal_prints_them(exported, tmp_path, layout):
    """A decoder whose tensors are named its own way: the refusal prints the bundle.json (decoder_inputs /
    decoder_outputs from the layout's official names); written back, it opens and gives the same masks."""
    folder = tmp_path / layout
    shutil.copytree(exported[layout], folder)
    (decoder,) = [p for p in folder.rglob("*.onnx") if "decoder" in p.name]
    rename_tensors(decoder, RENAMES[layout])
    with pytest.raises(BundleError, match="ONNX signature does not match") as err:
        SamBundle(folder)
    line = accepted_line(str(err.value), folder / "bundle.json")
    spec = json.loads(line)
    official_in, official_out = list(RENAMES[layout].items())
    assert spec["layout"] == layout
    assert spec["decoder_inputs"] == dict([official_in]) and spec["decoder_outputs"] == dict([official_out])
    (folder / "bundle.json").write_text(line)
    renamed, original = SamBundle(folder), SamBundle(exported[layout])
    image = original.encode(probe_image(96)[:, :80])
    points = np.array([[20.0, 30.0], [60.0, 50.0]])
    for a, b in zip(renamed.decode_points(image, points), original.decode_points(image, points), strict=True):
        np.testing.assert_array_equal(a, b)


def test_a_decoder_of_another_layout_is_refused_with_expected_and_found(exported, tmp_path):
    folder = tmp_path / "mixed"
    folder.mkdir()
    shutil.copy(exported["hf-sam"] / "vision_encoder.onnx", folder / "vision_encoder.onnx")
    shutil.copy(
        exported["hf-sam2"] / "prompt_encoder_mask_decoder.onnx", folder / "prompt_encoder_mask_decoder.onnx"
    )
    with pytest.raises(BundleError) as err:
        SamBundle(folder)
    text = str(err.value)
    assert (
        "prompt_encoder_mask_decoder.onnx" in text and "missing input 'image_positional_embeddings'" in text
    )
    assert "expected inputs:" in text and "found inputs:" in text and "image_embeddings.0" in text
    # a layout stated against the files
    (folder / "bundle.json").write_text(json.dumps({"kind": "sam", "layout": "sam2"}))
    with pytest.raises(BundleError, match="missing output 'high_res_feats_0'"):
        SamBundle(folder)


def test_a_sam2_decoder_with_an_input_liftgs_cannot_feed_is_refused_at_open(exported, tmp_path):
    """Some SAM 2 exports (not samexporter's) take orig_im_size too; refused when opened, not at the first
    frame."""
    import onnx

    folder = tmp_path / "sam2-odd"
    shutil.copytree(exported["sam2"], folder)
    decoder = folder / "sam2.1_hiera_tiny.decoder.onnx"
    model = onnx.load(str(decoder))
    model.graph.input.append(onnx.helper.make_tensor_value_info("orig_im_size", onnx.TensorProto.INT32, [2]))
    onnx.save(model, str(decoder))
    with pytest.raises(BundleError, match=r"input\(s\) orig_im_size rank 1 int32 .* cannot feed"):
        SamBundle(folder)


def test_a_folder_without_a_sam_pair_names_every_layout_it_looked_for(tmp_path):
    folder = tmp_path / "empty"
    folder.mkdir()
    (folder / "model.onnx").write_bytes(b"")
    with pytest.raises(BundleError) as err:
        SamBundle(folder)
    text = str(err.value)
    assert "hf-sam: vision_encoder.onnx + prompt_encoder_mask_decoder.onnx" in text
    assert "segment-anything: encoder.onnx + decoder.onnx" in text and "found ['model.onnx']" in text


def test_liftgs_export_refuses_a_folder_that_is_not_a_sam_checkpoint(tmp_path):
    folder = tmp_path / "clip"
    folder.mkdir()
    (folder / "config.json").write_text(json.dumps({"model_type": "clip"}))
    result = CliRunner().invoke(export_main, ["sam", "--hf", str(folder), "--out", str(tmp_path / "o")])
    assert result.exit_code != 0 and "model_type 'clip', expected one of ['sam', 'sam2']" in result.output


def test_frames_are_preprocessed_as_transformers_sam_image_processor_does(exported):
    """SamImageProcessor: long side to 1024 (PIL bilinear, antialiased), rescale, ImageNet mean/std,
    zero padding bottom-right; liftgs' input for a frame smaller and one larger than 1024."""
    from transformers.models.sam.image_processing_pil_sam import SamImageProcessorPil

    bundle = SamBundle(exported["hf-sam"])
    for side in (300, 1200):
        rgb = probe_image(side)
        theirs = SamImageProcessorPil()(images=rgb, return_tensors="np")["pixel_values"]
        diff = np.abs(bundle.pixels(rgb)[0] - theirs)
        assert diff.mean() < 0.002 and diff.max() < 0.4, (side, diff.mean(), diff.max())
