"""`liftgs-export clip --open-clip` (#18): open_clip checkpoints to a CLIP bundle. The models are open_clip's
own `CLIP` class (tiny random ViTs, QuickGELU and GELU), saved the three ways users have them (a hub folder
with open_clip_config.json, a training checkpoint with "state_dict" and DataParallel's "module." prefix, a
safetensors file); references: that model's encode_image / encode_text and open_clip's own tokenizer.

open_clip imports torchvision when the package is imported (its image transforms). Where torchvision does not
import (this machine's CPU torch has no matching build), the `open_clip` fixture imports open_clip.model and
open_clip.tokenizer without the package's __init__ and stands in for torchvision's FrozenBatchNorm2d (used
by ResNet towers only, which neither the export nor these tests build)."""

from __future__ import annotations

import importlib
import importlib.util
import json
import shutil
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from liftgs.labeler.bundles import ClipImageTower
from liftgs.labeler.export.cli import main as export_main
from liftgs.labeler.export.common import ExportError
from liftgs.labeler.export.open_clip_checkpoint import (
    export_open_clip,
    find_config,
    read_arch,
    read_weights,
    to_clip_model,
)
from liftgs.schemas.text_tower import ClipTextTower

TEXTS = ["a red chair", "The lamp next to the bed!", "a café's 3 stools", "a very long description of " * 20]
VISION = {"image_size": 32, "layers": 2, "width": 64, "head_width": 32, "patch_size": 8}
TEXT = {"context_length": 77, "vocab_size": 49408, "width": 32, "heads": 2, "layers": 2}


class _StandIn:
    def __init__(self, *_args, **_kwargs):
        raise NotImplementedError("torchvision stand-in (tests/test_open_clip_checkpoint.py): not for use")


@pytest.fixture(scope="module")
def open_clip():
    """A namespace with open_clip's `model` and `tokenizer` modules (see the module docstring)."""
    spec = importlib.util.find_spec("open_clip")
    if spec is None:  # not imported: it would import torchvision
        pytest.skip("open_clip is not installed (make setup installs it without its torchvision dependency)")
    importlib.import_module("transformers")  # first: it looks for torchvision itself when imported
    stand_in = False
    with pytest.MonkeyPatch.context() as patch:  # the stand-ins live only while open_clip's modules import
        try:
            importlib.import_module("torchvision")
        except ImportError:
            stand_in = True
            for name in ("torchvision", "torchvision.ops", "torchvision.ops.misc"):
                patch.setitem(sys.modules, name, types.ModuleType(name))
            sys.modules["torchvision.ops.misc"].FrozenBatchNorm2d = _StandIn  # type: ignore[attr-defined]
            package = types.ModuleType("open_clip")
            package.__path__ = list(spec.submodule_search_locations or [])
            patch.setitem(sys.modules, "open_clip", package)
        model = importlib.import_module("open_clip.model")
        tokenizer = importlib.import_module("open_clip.tokenizer")
    yield types.SimpleNamespace(model=model, tokenizer=tokenizer)
    if stand_in:  # imported through the stand-ins: not for other tests
        for name in [m for m in sys.modules if m.startswith("open_clip.")]:
            del sys.modules[name]


def _config(quick_gelu: bool) -> dict:
    return {"embed_dim": 24, "quick_gelu": quick_gelu, "vision_cfg": dict(VISION), "text_cfg": dict(TEXT)}


def tiny_open_clip(open_clip, config: dict, seed: int = 0):
    """open_clip's CLIP of `config`, random weights (logit_scale moved off its init), eval mode."""
    torch.manual_seed(seed)
    model = open_clip.model.CLIP(**config).eval()
    with torch.no_grad():
        for p in model.parameters():  # open_clip zero-initialises nothing we rely on; spread every weight
            p.add_(torch.randn_like(p) * 0.02)
        model.logit_scale.fill_(3.0)
    return model


def _save(model, config: dict, form: str, root: Path) -> tuple[Path, list[str]]:
    """(the path to pass to --open-clip, extra CLI arguments) for one way users hold a checkpoint."""
    state = model.state_dict()
    root.mkdir(parents=True)
    if form == "hub":
        preprocess = {"mean": [0.5, 0.4, 0.3], "std": [0.2, 0.25, 0.3]}
        (root / "open_clip_config.json").write_text(
            json.dumps({"model_cfg": config, "preprocess_cfg": preprocess})
        )
        torch.save(state, root / "open_clip_pytorch_model.bin")
        return root, []
    (root / "arch.json").write_text(json.dumps(config))
    if form == "training":
        path = root / "epoch_32.pt"
        torch.save({"epoch": 32, "state_dict": {f"module.{k}": v for k, v in state.items()}}, path)
    else:
        from safetensors.torch import save_file

        path = root / "model.safetensors"
        save_file({k: v.contiguous() for k, v in state.items()}, str(path))
    return path, ["--arch", str(root / "arch.json")]


@pytest.fixture(scope="module")
def exported(open_clip, tmp_path_factory) -> tuple:
    """(open_clip model, bundle folder, printed output): `liftgs-export clip --open-clip` on a hub folder."""
    root = tmp_path_factory.mktemp("open-clip")
    model = tiny_open_clip(open_clip, _config(quick_gelu=True))
    source, extra = _save(model, _config(quick_gelu=True), "hub", root / "hub-checkpoint")
    result = CliRunner().invoke(
        export_main, ["clip", "--open-clip", str(source), *extra, "--out", str(root / "b")]
    )
    assert result.exit_code == 0, result.output
    return model, root / "b", result.output


def test_the_bundle_embeds_images_and_texts_as_open_clips_own_model(open_clip, exported):
    model, bundle, output = exported
    assert "parity on a test image" in output and "over tolerance" not in output and "QuickGELU" in output
    image, text = ClipImageTower(bundle), ClipTextTower(bundle)
    assert image.spec.layout == text.spec.layout == "hf-clip" and text.spec.similarity == "softmax"
    assert image.spec.image_size == 32 and text.spec.context_length == 77
    rng = np.random.default_rng(0)
    crops = [rng.integers(0, 255, (40, 40, 3), dtype=np.uint8) for _ in range(3)]
    pixels = image.preprocess(crops)
    tokens = open_clip.tokenizer.SimpleTokenizer()(TEXTS, context_length=77)
    with torch.no_grad():
        ref_image = model.encode_image(torch.from_numpy(pixels), normalize=True).numpy()
        ref_text = model.encode_text(tokens, normalize=True).numpy()
        scale = float(model.logit_scale.exp())
    np.testing.assert_allclose(image.encode_images(pixels), ref_image, atol=1e-4)
    ours_text, _ = text.encode_texts(TEXTS)
    np.testing.assert_allclose(ours_text, ref_text, atol=1e-4)
    probs = torch.from_numpy(ref_image @ ref_text.T * scale).softmax(-1).numpy()
    np.testing.assert_allclose(text.similarity(image.encode_images(pixels), ours_text), probs, atol=1e-4)


@pytest.mark.parametrize("form", ["training", "safetensors"])
def test_every_checkpoint_form_converts_to_the_same_network(open_clip, tmp_path, form):
    """GELU models saved as a training checkpoint or safetensors: the converted torch CLIPModel (what the
    ONNX towers are exported from, checked above) against open_clip's model on the same inputs."""
    config = _config(quick_gelu=False)
    model = tiny_open_clip(open_clip, config, seed=1)
    source, extra = _save(model, config, form, tmp_path / form)
    state, _ = read_weights(source)
    assert set(state) == set(model.state_dict())
    config_read, _, _ = find_config(source, extra[1])
    converted = to_clip_model(state, read_arch(config_read, "test"), source)
    assert converted.config.vision_config.hidden_act == "gelu"
    pixels = torch.randn(2, 3, 32, 32)
    tokens = open_clip.tokenizer.SimpleTokenizer()(TEXTS, context_length=77)
    with torch.no_grad():
        ours_image = converted.get_image_features(pixel_values=pixels).pooler_output
        ours_text = converted.get_text_features(input_ids=tokens).pooler_output
        torch.testing.assert_close(ours_image, model.encode_image(pixels), atol=1e-5, rtol=1e-4)
        torch.testing.assert_close(ours_text, model.encode_text(tokens), atol=1e-5, rtol=1e-4)


def test_tokenization_matches_open_clips_tokenizer(open_clip, exported):
    text = ClipTextTower(exported[1])
    ids, lengths = text.tokenize(TEXTS)
    ref = open_clip.tokenizer.SimpleTokenizer()(TEXTS, context_length=77).numpy()
    for row, n, expected in zip(ids, lengths, ref, strict=True):
        real = int((expected != 0).sum())  # open_clip pads with 0, CLIP's tokenizer with its end token
        assert n == real and list(row[:n]) == list(expected[:real])
    assert lengths[-1] == 77 and ids[-1, -1] == 49407  # truncated keeping the end token, as open_clip does


def test_the_preprocessing_is_the_hub_folders_mean_and_std(exported):
    hub = json.loads((exported[1] / "preprocessor_config.json").read_text())
    assert hub["image_mean"] == [0.5, 0.4, 0.3] and hub["image_std"] == [0.2, 0.25, 0.3]
    assert hub["size"] == {"shortest_edge": 32} and hub["crop_size"] == {"height": 32, "width": 32}


def test_a_hub_folders_own_tokenizer_is_used(open_clip, exported, tmp_path):
    """LAION's hub folders hold a tokenizer.json beside the weights: without --tokenizer, that one."""
    model, bundle, output = exported
    assert "OpenAI's BPE" in output  # the fixture's folder has none
    source, _ = _save(model, _config(quick_gelu=True), "hub", tmp_path / "hub")
    shutil.copy(bundle / "tokenizer.json", source / "tokenizer.json")
    result = CliRunner().invoke(
        export_main, ["clip", "--open-clip", str(source), "--out", str(tmp_path / "b")]
    )
    assert result.exit_code == 0, result.output
    assert f"tokenizer from {source}: copied tokenizer.json" in result.output and "BPE" not in result.output
    assert (tmp_path / "b" / "tokenizer.json").read_bytes() == (source / "tokenizer.json").read_bytes()


def test_arch_names_resolve_from_the_installed_open_clip(open_clip, tmp_path):
    config, _, where = find_config(tmp_path, "ViT-B-32-quickgelu")
    assert (
        config["embed_dim"] == 512
        and config["quick_gelu"] is True
        and where.endswith("ViT-B-32-quickgelu.json")
    )
    with pytest.raises(ExportError, match=r"not an open_clip model name.*ViT-B-32"):
        find_config(tmp_path, "ViT-Q-99")


def test_the_standard_vit_configs_convert_and_the_others_are_refused_by_setting(open_clip):
    """Over open_clip's own model configs: the CLIP ViTs users hold (OpenAI's and LAION's B/L/H/g/bigG) are
    read with their shapes; SigLIP, CLIPA, the multilingual text towers, layer-scale and timm towers are
    refused naming the setting that differs."""
    folder = Path(importlib.util.find_spec("open_clip").submodule_search_locations[0]) / "model_configs"

    def arch(name: str):
        return read_arch(json.loads((folder / f"{name}.json").read_text()), name)

    big = arch("ViT-bigG-14")
    assert (big.vision_width, big.vision_heads, big.vision_mlp, big.text_heads) == (1664, 16, 8192, 20)
    assert arch("ViT-L-14-336-quickgelu").quick_gelu and arch("ViT-L-14-336").image_size == 336
    for name in ("ViT-B-32", "ViT-B-16", "ViT-H-14", "ViT-g-14", "ViT-B-16-plus-240"):
        assert arch(name).embed_dim > 0
    for name, setting in (
        ("ViT-B-16-SigLIP", "init_logit_bias"),
        ("ViT-L-14-CLIPA", "no_ln_pre"),
        ("ViT-H-14-worldwide", "hf_tokenizer_name"),
        ("ViT-M-16-alt", "ls_init_value"),
        ("ViTamin-S", "timm_model_name"),
        ("coca_ViT-B-32", "multimodal_cfg"),
        ("RN50", "ModifiedResNet"),
    ):
        with pytest.raises(ExportError, match=setting):
            arch(name)


class _Payload:
    def __reduce__(self):
        return (print, ("this ran",))


def test_checkpoints_that_cannot_be_converted_get_errors_naming_what_was_expected(open_clip, tmp_path):
    config = _config(False)
    model = tiny_open_clip(open_clip, config)
    (tmp_path / "arch.json").write_text(json.dumps(config))
    arch = str(tmp_path / "arch.json")
    state = model.state_dict()

    def refused(state_or_obj, match: str, arch: str | None = arch, name: str = "c.pt") -> None:
        path = tmp_path / name
        torch.save(state_or_obj, path)
        with pytest.raises(ExportError, match=match):
            export_open_clip(path, tmp_path / "out", arch)
        assert not (tmp_path / "out").exists()  # nothing written before the checks pass

    refused(_Payload(), "weights_only=True")
    refused(state, "no open_clip_config.json beside it; name the architecture", arch=None)
    refused({k: v for k, v in state.items() if k != "ln_final.weight"}, r"ln_final.weight: missing")
    refused({**state, "visual.attn_pool.query": torch.zeros(4)}, r"does not have: visual.attn_pool.query")
    wider = {**config, "text_cfg": {**TEXT, "width": 48}}
    (tmp_path / "wide.json").write_text(json.dumps(wider))
    refused(
        state,
        r"token_embedding.weight: \[49408, 32\], expected \[49408, 48\]",
        arch=str(tmp_path / "wide.json"),
    )
    for key, value in (("ls_init_value", 1e-5), ("attentional_pool", True), ("timm_model_name", "vit_base")):
        odd = {**config, "vision_cfg": {**VISION, key: value}}
        (tmp_path / "odd.json").write_text(json.dumps(odd))
        refused(state, f"vision_cfg has {key}=", arch=str(tmp_path / "odd.json"))
    scripted = tmp_path / "openai.pt"
    torch.jit.save(torch.jit.script(torch.nn.Linear(2, 2)), scripted)
    with pytest.raises(ExportError, match="TorchScript archive"):
        export_open_clip(scripted, tmp_path / "out", arch)


def test_the_cli_says_what_it_needs(tmp_path):
    result = CliRunner().invoke(export_main, ["clip", "--out", str(tmp_path / "b")])
    assert result.exit_code != 0 and "--hf DIR or --open-clip" in result.output
    (tmp_path / "c.pt").write_bytes(b"")
    result = CliRunner().invoke(
        export_main, ["clip", "--open-clip", str(tmp_path / "c.pt"), "--out", str(tmp_path / "b")]
    )
    assert result.exit_code != 0 and "c.pt" in result.output and "Traceback" not in result.output


def test_the_exports_own_parity_check_compares_open_clips_token_ids(open_clip, tmp_path, monkeypatch):
    """liftgs-export's parity check holds liftgs' ids to open_clip's own tokenizer when open_clip imports
    (here, as where torchvision does, a module whose `tokenize` is open_clip's), and says so when not."""
    model = tiny_open_clip(open_clip, _config(quick_gelu=True))
    source, extra = _save(model, _config(quick_gelu=True), "hub", tmp_path / "hub")
    tokenizer = open_clip.tokenizer.SimpleTokenizer()
    importable = types.ModuleType("open_clip")  # the installed package's spec: its BPE file is found there
    importable.__spec__ = importlib.util.find_spec("open_clip")
    importable.tokenize = lambda texts, context_length: tokenizer(texts, context_length)  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "open_clip", importable)
    args = ["clip", "--open-clip", str(source), *extra]
    result = CliRunner().invoke(export_main, [*args, "--out", str(tmp_path / "a")])
    assert result.exit_code == 0, result.output
    line = next(x for x in result.output.splitlines() if "input_ids vs open_clip's own" in x)
    assert "over tolerance" not in result.output and float(line.split()[-1].rstrip(")")) == 0.0, line
    monkeypatch.setitem(sys.modules, "open_clip", None)  # import open_clip raises ImportError
    own = ["--tokenizer", str(tmp_path / "a")]  # the BPE file is not found either: the first bundle's
    result = CliRunner().invoke(export_main, [*args, *own, "--out", str(tmp_path / "b")])
    assert result.exit_code == 0, result.output
    assert "tokenizer ids not compared with open_clip's: open_clip does not import here" in result.output
