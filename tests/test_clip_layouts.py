"""CLIP bundles in the layouts users download (#18): `liftgs-export clip --hf` on tiny random CLIPModel and
SiglipModel folders (tests/hf_models.py), the hubs' Transformers.js layout (onnx/ subfolder, configs at
the top, no bundle.json), one model.onnx with both towers, SigLIP's fixed-length padding and sigmoid
similarity. References: transformers' own models and tokenizer on the same inputs."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from hf_models import accepted_line, export_joint_clip, hub_layout, rename_tensors, tiny_clip, tiny_siglip

from liftgs.labeler.bundles import ClipImageTower
from liftgs.labeler.cli import main as label_main
from liftgs.labeler.export.cli import main as export_main
from liftgs.labeler.export.common import probe_image
from liftgs.labeler.jobs import label_scenes
from liftgs.labeler.synth.scan import SynthOptions, write_synthetic_scan
from liftgs.schemas.bundles import BundleError
from liftgs.schemas.store import Store
from liftgs.schemas.text_tower import ClipTextTower

TEXTS = ["a red chair", "The lamp next to the bed", "a very long description of " * 6]


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> dict[str, Path]:
    """{"clip": bundle, "siglip": bundle, "clip-src"/"siglip-src": checkpoints, "<name>-output": printed}."""
    root = tmp_path_factory.mktemp("clip-layouts")
    out: dict = {}
    for name, make in (("clip", tiny_clip), ("siglip", tiny_siglip)):
        source = make(root / f"{name}-checkpoint")
        result = CliRunner().invoke(export_main, ["clip", "--hf", str(source), "--out", str(root / name)])
        assert result.exit_code == 0, result.output
        out[name], out[f"{name}-src"], out[f"{name}-output"] = root / name, source, result.output
    return out


def _hf_model(source: Path):
    from transformers import AutoModel

    return AutoModel.from_pretrained(str(source), local_files_only=True).eval()


@pytest.mark.parametrize("name", ["clip", "siglip"])
def test_liftgs_export_clip_prints_parity_and_the_towers_match_the_model(exported, name):
    output = exported[f"{name}-output"]
    assert "parity on a test image" in output and "OVER" not in output
    assert "text_embeds" in output and "similarity" in output
    image, text = ClipImageTower(exported[name]), ClipTextTower(exported[name])
    assert image.spec.layout == text.spec.layout == "hf-clip"
    assert text.spec.similarity == ("sigmoid" if name == "siglip" else "softmax")
    assert text.spec.context_length == 16 and text.spec.text_mask_input == "attention_mask"
    assert image.spec.image_size == 32
    # independently of the exporter: the torch model on the same texts and crops
    model = _hf_model(exported[f"{name}-src"])
    ours, _ = text.encode_texts(TEXTS)
    feed = {k: torch.from_numpy(v) for k, v in text.feed(TEXTS).items()}
    with torch.no_grad():
        ref = model.get_text_features(**feed).pooler_output
    np.testing.assert_allclose(ours, torch.nn.functional.normalize(ref, dim=-1).numpy(), atol=1e-5)
    crops = [probe_image(40, s)[:, :40] for s in range(2)]
    with torch.no_grad():
        ref_img = model.get_image_features(
            pixel_values=torch.from_numpy(image.preprocess(crops))
        ).pooler_output
    np.testing.assert_allclose(
        image.encode_images(image.preprocess(crops)),
        torch.nn.functional.normalize(ref_img, dim=-1).numpy(),
        atol=1e-5,
    )


PROMPTS = ["a red chair", "The LAMP, next to the bed!", "  the   blue sofa... near (the) window? ", TEXTS[2]]


@pytest.mark.parametrize("name", ["clip", "siglip"])
def test_tokenization_matches_the_models_own_transformers_tokenizer(exported, name):
    """The ids liftgs feeds equal AutoTokenizer's of the checkpoint (CLIP's BPE CLIPTokenizer; SigLIP's
    SentencePiece SiglipTokenizer, whose lower-casing, punctuation removal and end token are not in the
    converted tokenizer.json) with padding="max_length", truncation=True, on punctuation, case, runs of
    whitespace and over-long text. CLIP: start + words + end, padded with its pad_token (the end token),
    the mask 1 on real tokens, as the tokenizer's. SigLIP: words + </s>, padded with its pad_token </s>
    (id 1 here; 0 before, read only from dict vocabularies), the mask all ones: SigLIP was trained without
    a padding mask (big_vision, open_clip); transformers' tokenizer returns one, but the model's pooled
    embedding of the ids alone is what liftgs' equals."""
    from transformers import AutoTokenizer

    tower = ClipTextTower(exported[name])
    reference = AutoTokenizer.from_pretrained(str(exported[f"{name}-src"]), local_files_only=True)
    assert type(reference).__name__ == ("SiglipTokenizer" if name == "siglip" else "CLIPTokenizer")
    expected = reference(PROMPTS, padding="max_length", max_length=16, truncation=True, return_tensors="np")
    feed = tower.feed(PROMPTS)
    np.testing.assert_array_equal(feed["input_ids"], expected["input_ids"])
    assert tower.spec.pad_id == reference.pad_token_id
    assert feed["input_ids"][-1, -1] == reference.eos_token_id  # truncation keeps the end token
    if name == "clip":
        np.testing.assert_array_equal(feed["attention_mask"], expected["attention_mask"])
        assert tower.spec.pad_id == reference.convert_tokens_to_ids("<|endoftext|>") == 49407
        return
    assert (
        (feed["attention_mask"] == 1).all() and tower.spec.pad_id == 1 and tower.spec.text_rules == "siglip"
    )
    model = _hf_model(exported["siglip-src"])
    with torch.no_grad():
        theirs = model.get_text_features(input_ids=torch.from_numpy(expected["input_ids"]))
    theirs = getattr(theirs, "pooler_output", theirs)
    cosine = (torch.nn.functional.normalize(theirs, dim=-1).numpy() * tower.encode_texts(PROMPTS)[0]).sum(-1)
    np.testing.assert_allclose(cosine, 1.0, atol=1e-5)


def test_a_tokenizer_liftgs_cannot_match_is_refused(exported, tmp_path):
    folder = tmp_path / "siglip2"
    shutil.copytree(exported["siglip"], folder)
    config = json.loads((folder / "tokenizer_config.json").read_text())
    (folder / "tokenizer_config.json").write_text(json.dumps({**config, "tokenizer_class": "GemmaTokenizer"}))
    with pytest.raises(BundleError, match=r"tokenizer_class 'GemmaTokenizer' is SigLIP 2"):
        ClipTextTower(folder)
    (folder / "tokenizer_config.json").write_text(json.dumps({**config, "pad_token": "<nothing>"}))
    with pytest.raises(
        BundleError, match=r"tokenizer.json: the pad token '<nothing>' .* is not in the vocabulary"
    ):
        ClipTextTower(folder)


def test_similarity_is_softmax_for_clip_and_a_sigmoid_per_pair_for_siglip(exported):
    for name in ("clip", "siglip"):
        tower = ClipTextTower(exported[name])
        model = _hf_model(exported[f"{name}-src"])
        image = ClipImageTower(exported[name])
        pixels = image.preprocess([probe_image(32, s)[:, :32] for s in range(3)])
        feed = {k: torch.from_numpy(v) for k, v in tower.feed(TEXTS).items()}
        with torch.no_grad():
            logits = model(pixel_values=torch.from_numpy(pixels), **feed).logits_per_image
        expected = torch.sigmoid(logits) if name == "siglip" else logits.softmax(-1)
        got = tower.similarity(image.encode_images(pixels), tower.encode_texts(TEXTS)[0])
        np.testing.assert_allclose(got, expected.numpy(), atol=1e-5)
        rows = got.sum(axis=1)
        if name == "clip":
            np.testing.assert_allclose(rows, 1.0, atol=1e-5)


@pytest.mark.parametrize("name", ["clip", "siglip"])
def test_a_hub_folder_without_bundle_json_is_read_from_its_own_configs(
    exported, tmp_path, name, stub_bundles
):
    hub = hub_layout(exported[name], tmp_path / "hub")
    text, image = ClipTextTower(hub), ClipImageTower(hub)
    assert text.inferred and text.spec.text == "onnx/text_model.onnx"
    assert text.spec.similarity == ("sigmoid" if name == "siglip" else "softmax")  # config.json's model_type
    assert text.spec.context_length == 16 and image.spec.image_size == 32
    expected = json.loads((hub / "preprocessor_config.json").read_text())["image_mean"]
    np.testing.assert_allclose(image.spec.mean, expected)
    np.testing.assert_allclose(
        text.encode_texts(TEXTS)[0], ClipTextTower(exported[name]).encode_texts(TEXTS)[0]
    )
    settings = image.bundle_settings()
    assert settings["text_input"] == "input_ids" and settings["text_mask_input"] == "attention_mask"
    assert settings["pad_id"] == text.spec.pad_id == (1 if name == "siglip" else 49407)
    # what liftgs-label logs for a folder without bundle.json, and records, is the same
    options = SynthOptions(frames=1, width=64, height=48, depth_width=64, depth_height=48, objects=2)
    scan = write_synthetic_scan(tmp_path / "scans" / "room", 2, options)
    lines: list[str] = []
    sam = stub_bundles["sam-batched"]
    label_scenes(
        [str(scan)], tmp_path / "s.zarr", sam, hub, overrides=("amg.points_per_side=4",), log=lines.append
    )
    recorded = (
        Store.open(tmp_path / "s.zarr").scene("room").part_attrs("labels")["provenance"]["bundles"]["clip"]
    )
    assert recorded == json.loads(json.dumps(settings))  # (tuples are JSON lists)
    logged = [line for line in lines if line.startswith(f"no bundle.json in {hub}")]
    assert len(logged) == 1 and "'text_input': 'input_ids'" in logged[0] and "'text': 'text'" not in logged[0]


def test_one_model_onnx_with_both_towers_is_split_into_its_two_towers(exported, tmp_path):
    hub = hub_layout(exported["clip"], tmp_path / "hub")
    for f in (hub / "onnx").iterdir():
        f.unlink()
    export_joint_clip(_hf_model(exported["clip-src"]), hub / "onnx" / "model.onnx", 16, 32)
    text, image = ClipTextTower(hub), ClipImageTower(hub)
    assert text.spec.text == image.spec.image == "onnx/model.onnx" and not text.has_tokens
    separate_text, separate_image = ClipTextTower(exported["clip"]), ClipImageTower(exported["clip"])
    np.testing.assert_allclose(text.encode_texts(TEXTS)[0], separate_text.encode_texts(TEXTS)[0], atol=1e-5)
    pixels = image.preprocess([probe_image(32)[:, :32]])
    np.testing.assert_allclose(image.encode_images(pixels), separate_image.encode_images(pixels), atol=1e-5)


def test_liftgs_label_labels_a_scan_with_an_exported_clip(exported, tmp_path, stub_bundles):
    scan = write_synthetic_scan(
        tmp_path / "scans" / "room",
        2,
        SynthOptions(frames=1, width=96, height=72, depth_width=96, depth_height=72, objects=3),
    )
    out = tmp_path / "s.zarr"
    args = [str(scan), "--sam", str(stub_bundles["sam-batched"]), "--clip", str(exported["siglip"])]
    result = CliRunner().invoke(label_main, [*args, "--out", str(out), "--set", "amg.points_per_side=8"])
    assert result.exit_code == 0, result.output
    scene = Store.open(out).scene("room")
    features = scene.array("labels", "segments/features")
    assert features.shape[0] > 0 and features.shape[1] == 32
    recorded = scene.part_attrs("labels")["provenance"]["bundles"]["clip"]
    assert recorded["similarity"] == "sigmoid" and recorded["layout"] == "hf-clip"
    # the provenance names what the towers run with: the text tower's real inputs, pad and end ids
    text = ClipTextTower(exported["siglip"]).spec
    assert (recorded["text_input"], recorded["text_mask_input"]) == ("input_ids", "attention_mask")
    assert (recorded["pad_id"], recorded["eos_id"], recorded["text_rules"]) == (1, 1, "siglip")
    assert {k: recorded[k] for k in ("image_input", "image_output", "text_output")} == {
        "image_input": "pixel_values",
        "image_output": "image_embeds",
        "text_output": text.text_output,
    }


def test_clip_folders_that_cannot_be_used_get_errors_naming_what_was_expected(exported, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(BundleError, match=r"hf-clip: vision_model.onnx \+ text_model.onnx"):
        ClipTextTower(empty)
    folder = tmp_path / "odd"
    shutil.copytree(exported["clip"], folder)
    (folder / "bundle.json").write_text(json.dumps({"kind": "clip", "similarity": "cosine"}))
    with pytest.raises(BundleError, match=r"similarity 'cosine', expected one of \['sigmoid', 'softmax'\]"):
        ClipImageTower(folder)
    source = tmp_path / "no-tokenizer"
    shutil.copytree(exported["clip-src"], source)
    for name in (
        "tokenizer.json",
        "tokenizer_config.json",
        "special_tokens_map.json",
        "vocab.json",
        "merges.txt",
    ):
        (source / name).unlink(missing_ok=True)
    result = CliRunner().invoke(export_main, ["clip", "--hf", str(source), "--out", str(tmp_path / "o")])
    assert (
        result.exit_code != 0
        and "no tokenizer files (tokenizer.json, or one of spiece.model" in result.output
    )


def test_per_token_queries_keep_every_real_token_whatever_the_pad_id(exported):
    """CLIP pads with its end token: padding is told apart by length, not by id, so the end token (the one
    CLIP pools) stays among a query's tokens."""
    from liftgs.inference.query import embed_queries

    tower = ClipTextTower(exported["siglip"])  # as wide as its embeddings: has per-token output
    assert tower.has_tokens
    lengths = tower.tokenize(TEXTS[:2])[1]
    queries = embed_queries(tower, TEXTS[:2], per_token=True)
    assert queries.spans == [(0, lengths[0]), (lengths[0], lengths[0] + lengths[1])]
    clip = ClipTextTower(exported["clip"])
    clip_ids, clip_lengths = clip.tokenize(TEXTS[:1])
    assert clip_ids[0, clip_lengths[0] - 1] == clip.spec.pad_id  # the end token is the pad token


def test_crops_are_preprocessed_as_transformers_image_processors_do(exported):
    """CLIPImageProcessor (bicubic) and SiglipImageProcessor (bilinear) resize with PIL's antialiased
    filters; liftgs' area averaging (shrinking) and bicubic (enlarging) stay within a few intensity levels
    on average, and within 0.3 normalised units (~20 levels) at the worst edge pixel."""
    from transformers.models.clip.image_processing_pil_clip import CLIPImageProcessorPil
    from transformers.models.siglip.image_processing_pil_siglip import SiglipImageProcessorPil

    for name, processor in (("clip", CLIPImageProcessorPil), ("siglip", SiglipImageProcessorPil)):
        tower = ClipImageTower(exported[name])
        reference = processor.from_pretrained(str(exported[name]))
        for side in (90, 20):  # shrunk to 32, enlarged to 32
            crop = probe_image(side)[:, :side]
            theirs = reference(images=crop, return_tensors="np")["pixel_values"]
            diff = np.abs(tower.preprocess([crop]) - theirs)
            assert diff.mean() < 0.02 and diff.max() < 0.3, (name, side, diff.mean(), diff.max())


def test_a_clip_export_with_its_own_tensor_names_is_refused_with_the_bundle_json_that_opens_it(
    stub_bundles, tmp_path
):
    """Both towers' refusals print the bundle.json naming the export's tensors; written back (one tower
    after the other), the bundle opens and embeds as the original."""
    folder = tmp_path / "clip"
    shutil.copytree(stub_bundles["clip"], folder)
    rename_tensors(folder / "text.onnx", {"text": "tokens", "text_embeds": "pooled"})
    rename_tensors(folder / "image.onnx", {"image_embeds": "embeds"})
    with pytest.raises(BundleError, match="missing input 'text'") as err:
        ClipTextTower(folder)
    line = accepted_line(str(err.value), folder / "bundle.json")
    assert json.loads(line)["text_input"] == "tokens" and json.loads(line)["text_output"] == "pooled"
    (folder / "bundle.json").write_text(line)
    with pytest.raises(BundleError, match="missing output 'image_embeds'") as err:
        ClipImageTower(folder)
    line = accepted_line(str(err.value), folder / "bundle.json")
    assert json.loads(line)["image_output"] == "embeds" and json.loads(line)["text_input"] == "tokens"
    (folder / "bundle.json").write_text(line)
    text, original_text = ClipTextTower(folder), ClipTextTower(stub_bundles["clip"])
    np.testing.assert_array_equal(text.encode_texts(TEXTS)[0], original_text.encode_texts(TEXTS)[0])
    image, original_image = ClipImageTower(folder), ClipImageTower(stub_bundles["clip"])
    pixels = image.preprocess([probe_image(224)[:, :224]])
    np.testing.assert_array_equal(image.encode_images(pixels), original_image.encode_images(pixels))
