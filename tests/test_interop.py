"""Files written by the exporting tools users run, not by liftgs (#41 item 2): optimum-cli ONNX exports of
tiny random transformers models built here (CLIPModel, SiglipModel, SamModel, a ViT + GPT-2
VisionEncoderDecoderModel captioner), each opened by liftgs and checked against transformers' own outputs
on the same inputs (text and image features, masks for a point prompt, greedy captions); and samexporter's
SAM 2 export of a random-weight checkpoint of the `sam2` package, against sam2's own model. optimum-onnx
pins transformers<4.58, so it lives in its own virtualenv (scripts/setup_interop.sh); `make test-interop`
makes it and runs these with LIFTGS_INTEROP_PYTHON set. Skipped without it."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
from hf_models import tiny_clip, tiny_sam, tiny_siglip

from liftgs.labeler.bundles import ClipImageTower, SamBundle
from liftgs.labeler.export.common import probe_image
from liftgs.schemas.bundles import BundleError
from liftgs.schemas.text_tower import ClipTextTower

pytestmark = pytest.mark.interop
PROMPTS = ["a red chair", "The LAMP, next to the bed!", "the blue sofa near the window"]


@pytest.fixture(scope="module")
def optimum_cli() -> Path:
    python = os.environ.get("LIFTGS_INTEROP_PYTHON")
    if not python:
        pytest.skip("no LIFTGS_INTEROP_PYTHON: run `make test-interop` (makes .venv-interop with optimum)")
    cli = Path(python).parent / "optimum-cli"
    assert cli.is_file(), f"{cli}: optimum-cli is not installed in the interop virtualenv"
    return cli


def optimum_export(cli: Path, source: Path, task: str, out: Path) -> Path:
    """optimum-cli export onnx --model SOURCE --task TASK OUT, as a user runs it."""
    result = subprocess.run(
        [str(cli), "export", "onnx", "--model", str(source), "--task", task, str(out)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    return out


def _model(source: Path):
    from transformers import AutoModel

    return AutoModel.from_pretrained(str(source), local_files_only=True).eval()


def _unit(x) -> np.ndarray:
    x = getattr(x, "pooler_output", x)
    return torch.nn.functional.normalize(x, dim=-1).numpy()


def test_an_optimum_clip_export_embeds_as_transformers(optimum_cli, tmp_path):
    """optimum's one model.onnx with both towers (and the tokenizer files it copies): liftgs' text and
    image features equal CLIPModel's get_text_features / get_image_features on the same inputs."""
    from transformers import AutoTokenizer

    source = tiny_clip(tmp_path / "clip-src")
    folder = optimum_export(optimum_cli, source, "zero-shot-image-classification", tmp_path / "clip")
    assert (folder / "model.onnx").is_file() and (folder / "tokenizer.json").is_file()
    text, image = ClipTextTower(folder), ClipImageTower(folder)
    assert image.spec.image_size == 32  # no preprocessor_config.json: config.json's vision_config
    model = _model(source)
    ids = AutoTokenizer.from_pretrained(str(source))(
        PROMPTS, padding="max_length", max_length=16, truncation=True, return_tensors="pt"
    )
    np.testing.assert_array_equal(text.feed(PROMPTS)["input_ids"], ids["input_ids"].numpy())
    with torch.no_grad():
        theirs_text = _unit(model.get_text_features(**ids))
        pixels = image.preprocess([probe_image(32, s)[:, :32] for s in range(3)])
        theirs_image = _unit(model.get_image_features(pixel_values=torch.from_numpy(pixels)))
    np.testing.assert_allclose((text.encode_texts(PROMPTS)[0] * theirs_text).sum(-1), 1.0, atol=1e-5)
    np.testing.assert_allclose(image.encode_images(pixels), theirs_image, atol=1e-5)


def test_an_optimum_siglip_export_needs_its_tokenizer_and_then_embeds_as_transformers(optimum_cli, tmp_path):
    """optimum writes a SigLIP export without any tokenizer file (SiglipTokenizer is SentencePiece-only):
    liftgs refuses it naming the missing tokenizer.json; with the checkpoint's tokenizer files copied in
    (tokenizer.json, tokenizer_config.json), the text features equal SiglipModel's on transformers' ids
    (SigLIP was trained without a padding mask) and the image features its get_image_features."""
    from transformers import AutoTokenizer

    source = tiny_siglip(tmp_path / "siglip-src")
    folder = optimum_export(optimum_cli, source, "zero-shot-image-classification", tmp_path / "siglip")
    if not (folder / "tokenizer.json").is_file():
        with pytest.raises(BundleError, match=r"tokenizer\.json is missing"):
            ClipTextTower(folder)
        for name in ("tokenizer.json", "tokenizer_config.json"):
            shutil.copy(source / name, folder / name)
    text, image = ClipTextTower(folder), ClipImageTower(folder)
    assert text.spec.similarity == "sigmoid" and text.spec.pad_id == 1 and text.spec.text_rules == "siglip"
    assert image.spec.image_size == 32 and image.spec.mean == (0.5, 0.5, 0.5)  # SiglipImageProcessor's
    model = _model(source)
    ids = AutoTokenizer.from_pretrained(str(source))(
        PROMPTS, padding="max_length", max_length=16, truncation=True, return_tensors="pt"
    )["input_ids"]
    np.testing.assert_array_equal(text.feed(PROMPTS)["input_ids"], ids.numpy())
    with torch.no_grad():
        theirs_text = _unit(model.get_text_features(input_ids=ids))
        pixels = image.preprocess([probe_image(32, s)[:, :32] for s in range(3)])
        theirs_image = _unit(model.get_image_features(pixel_values=torch.from_numpy(pixels)))
    np.testing.assert_allclose((text.encode_texts(PROMPTS)[0] * theirs_text).sum(-1), 1.0, atol=1e-5)
    np.testing.assert_allclose(image.encode_images(pixels), theirs_image, atol=1e-5)


def point_prompts(bundle: SamBundle) -> tuple:
    """liftgs on two point prompts of a probe image: (the encoded image, low-res mask logits, IoU, the
    encoder's pixels, the points in the input frame [2,2]), for a reference on the same pixels."""
    rgb = probe_image(96)[:, :80]
    image = bundle.encode(rgb)
    points = np.array([[20.0, 30.0], [60.0, 50.0]])
    low, iou = bundle.decode_points(image, points)
    pixels, (nh, nw) = bundle.pixels(rgb)
    h, w = rgb.shape[:2]
    return image, low, iou, pixels, points * np.array([nw / w, nh / h])


def test_an_optimum_sam_export_gives_transformers_masks_for_a_point_prompt(optimum_cli, tmp_path):
    """optimum's vision_encoder.onnx + prompt_encoder_mask_decoder.onnx (the hf-sam layout): liftgs'
    low-res mask logits and IoU scores for point prompts equal SamModel's on the same pixels and points."""
    source = tiny_sam(tmp_path / "sam-src")
    folder = optimum_export(optimum_cli, source, "feature-extraction", tmp_path / "sam")
    bundle = SamBundle(folder)
    assert bundle.spec.layout == "hf-sam" and bundle.batched
    _, low, iou, pixels, scaled = point_prompts(bundle)
    with torch.no_grad():
        out = _model(source)(
            pixel_values=torch.from_numpy(pixels),
            input_points=torch.from_numpy(scaled[None, :, None, :].astype(np.float32)),
            input_labels=torch.ones(1, len(scaled), 1, dtype=torch.int64),
        )
    np.testing.assert_allclose(low, out.pred_masks[0].numpy(), atol=1e-4)
    np.testing.assert_allclose(iou, out.iou_scores[0].numpy(), atol=1e-5)


def test_an_optimum_captioner_export_decodes_as_transformers_generate(optimum_cli, tmp_path):
    """optimum's image-to-text-with-past export of a VisionEncoderDecoderModel (ViT + GPT-2:
    encoder_model.onnx + decoder_model.onnx + decoder_with_past_model.onnx, the tokenizer and processor
    files copied from the checkpoint folder): liftgs' greedy captions are transformers' greedy `generate`
    on the same pixels, token for token."""
    import json

    from hf_captioner import tiny_model, word_tokenizer

    from liftgs.labeler.captioner.hf_onnx import OnnxCaptioner

    model = tiny_model()
    source = tmp_path / "captioner-src"
    model.save_pretrained(str(source))
    model.generation_config.save_pretrained(str(source))
    (source / "tokenizer.json").write_text(json.dumps(word_tokenizer(model.config.decoder.vocab_size)))
    (source / "tokenizer_config.json").write_text(
        json.dumps(
            {
                "tokenizer_class": "PreTrainedTokenizerFast",
                "bos_token": "<s>",
                "eos_token": "</s>",
                "pad_token": "<pad>",
            }
        )
    )
    image = model.config.encoder.image_size
    (source / "preprocessor_config.json").write_text(
        json.dumps(
            {
                "image_processor_type": "ViTImageProcessor",
                "do_resize": True,
                "size": {"height": image, "width": image},
                "do_rescale": True,
                "rescale_factor": 1 / 255,
                "do_normalize": True,
                "image_mean": [0.5] * 3,
                "image_std": [0.5] * 3,
            }
        )
    )
    folder = optimum_export(optimum_cli, source, "image-to-text-with-past", tmp_path / "captioner")
    assert (folder / "encoder_model.onnx").is_file() and (folder / "tokenizer.json").is_file()
    captioner = OnnxCaptioner(folder)
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (image, image, 3), dtype=np.uint8) for _ in range(4)]
    pixels = captioner.pixels(images)
    ours = captioner.generate(captioner.encode(pixels), max_tokens=10)
    with torch.no_grad():
        theirs = model.generate(pixel_values=torch.from_numpy(pixels), max_new_tokens=10, do_sample=False)
    for row, expected in zip(ours, theirs.tolist(), strict=True):
        expected = expected[1:]  # the start token
        cut = next((i for i, t in enumerate(expected) if t == model.config.eos_token_id), len(expected))
        assert row == expected[:cut]
    assert sum(len(r) for r in ours) > 10  # it decodes several tokens, not EOS at once


def test_a_samexporter_sam2_export_gives_sam2s_own_masks_for_a_point_prompt(optimum_cli, tmp_path):
    """samexporter's export_sam2 (run as its README says, over a random-weight SAM 2 Hiera-T checkpoint of
    the `sam2` package): liftgs opens its encoder.onnx + decoder.onnx as the sam2 layout, and the image
    embedding, low-res mask logits and IoU scores for point prompts equal sam2's own model on the same
    pixels (tests/sam2_reference.py runs it in the interop virtualenv)."""
    python = str(optimum_cli.parent / "python")
    helper = str(Path(__file__).with_name("sam2_reference.py"))

    def run(*args: str) -> None:
        result = subprocess.run([python, *args], capture_output=True, text=True, timeout=900)
        assert result.returncode == 0, result.stderr[-3000:]

    checkpoint, folder = tmp_path / "random.pt", tmp_path / "sam2"
    run(helper, "checkpoint", str(checkpoint))
    run(
        "-m",
        "samexporter.export_sam2",
        "--checkpoint",
        str(checkpoint),
        "--output_encoder",
        str(folder / "encoder.onnx"),
        "--output_decoder",
        str(folder / "decoder.onnx"),
        "--model_type",
        "sam2_hiera_tiny",
    )
    bundle = SamBundle(folder)
    assert bundle.spec.layout == "sam2" and not bundle.batched  # its graph takes one prompt a call
    image, low, iou, pixels, scaled = point_prompts(bundle)
    np.save(tmp_path / "pixels.npy", pixels)
    np.save(tmp_path / "points.npy", scaled.astype(np.float32))
    run(
        helper,
        "predict",
        str(checkpoint),
        *(str(tmp_path / n) for n in ("pixels.npy", "points.npy", "ref.npz")),
    )
    ref = np.load(tmp_path / "ref.npz")
    np.testing.assert_allclose(image.embeddings, ref["image_embed"], atol=1e-4)
    np.testing.assert_allclose(low, ref["low_res_masks"], atol=1e-3)
    np.testing.assert_allclose(iou, ref["iou"], atol=1e-4)
