"""`liftgs-export clip --open-clip CKPT`: an open_clip (or OpenAI CLIP) ViT checkpoint to a CLIP bundle in the
hubs' layout (schemas.clip_layouts.CLIP_LAYOUTS "hf-clip"), through transformers' `CLIPModel`, the same
network: OpenAI's fused q/k/v projections are split in three and every weight is renamed onto CLIPModel's.

open_clip is not imported (it imports torchvision, whose build must match the user's torch): the weights are
read with torch.load(weights_only=True) or safetensors, the architecture comes from open_clip's model config
(`--arch NAME` read from an installed open_clip's model_configs/ folder, or a JSON file, or the checkpoint
folder's open_clip_config.json, as open_clip's hub folders have), and every weight's shape is checked
against it. Anything beyond the standard CLIP ViT (timm or Hugging Face towers, layer scale, attentional
pooling, custom blocks, CoCa) is refused by name. The tokenizer is `--tokenizer` (a tokenizer.json or a
folder with one), else the hub folder's own tokenizer.json, else built from open_clip's own BPE vocabulary
file when open_clip is installed.
"""

from __future__ import annotations

import gzip
import importlib.util
import json
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from liftgs.labeler.export.common import ExportError, Parity, copy_if_present, load_weights_only, need
from liftgs.labeler.export.hf_clip import export_clip_towers, image_processor_config

# the files open_clip's hub folders hold (open_clip.constants), safetensors first as open_clip reads them
WEIGHT_FILES = ("open_clip_model.safetensors", "open_clip_pytorch_model.bin")
CONFIG_FILE = "open_clip_config.json"
BPE_FILE = "bpe_simple_vocab_16e6.txt.gz"  # open_clip's (and OpenAI CLIP's) tokenizer vocabulary
BPE_MERGES = 49152 - 256 - 2  # the merges OpenAI's SimpleTokenizer keeps
SOT, EOT = "<|startoftext|>", "<|endoftext|>"

# config keys that shape the network (read), that only matter for training (ignored), and that must keep
# open_clip's default: any other value is a variant CLIPModel is not
SHAPE_KEYS = {
    "vision": {"image_size", "layers", "width", "head_width", "mlp_ratio", "patch_size"},
    "text": {"context_length", "vocab_size", "width", "heads", "layers", "mlp_ratio"},
    "model": {"embed_dim", "quick_gelu", "vision_cfg", "text_cfg"},
}
TRAINING_KEYS = {
    "vision": {"patch_dropout", "output_tokens", "timm_model_pretrained", "timm_drop", "timm_drop_path"},
    "text": {"output_tokens", "hf_model_pretrained"},
    "model": {"cast_dtype", "init_logit_scale", "custom_text", "nonscalar_logit_scale"},
}
# open_clip's custom attention-block switches (vision_cfg and text_cfg alike): all off in a standard CLIP
BLOCK_DEFAULTS: dict[str, Any] = {
    "block_type": None,
    "qk_norm": False,
    "scaled_cosine_attn": False,
    "scale_heads": False,
    "scale_attn_inner": False,
    "scale_attn": False,
    "scale_fc": False,
}
DEFAULTS: dict[str, dict[str, Any]] = {
    "vision": {
        "ls_init_value": None,
        "attentional_pool": False,
        "no_ln_pre": False,
        "pos_embed_type": "learnable",
        "final_ln_after_pool": False,
        "pool_type": "tok",
        "act_kwargs": None,
        "norm_kwargs": None,
        **BLOCK_DEFAULTS,
        "timm_model_name": None,
        "image_seq_len": None,
    },
    "text": {
        "text_arch": "clip",
        "variable_text": False,
        "hf_model_name": None,
        "hf_tokenizer_name": None,
        "tokenizer_mode": None,
        "tokenizer_kwargs": None,
        "tokenizer_type": "",
        "ls_init_value": None,
        "embed_cls": False,
        "pad_id": 0,
        "bos_id": None,
        "eos_id": None,
        "no_causal_mask": False,
        "final_ln_after_pool": False,
        "pool_type": "argmax",
        "proj_bias": False,
        "proj_type": "linear",
        "act_kwargs": None,
        "norm_kwargs": None,
        **BLOCK_DEFAULTS,
    },
    "model": {"init_logit_bias": None},
}
# what OpenAI's own state dicts carry besides the weights (open_clip's load_openai_model drops them)
EXTRA_KEYS = {"attn_mask", "input_resolution", "context_length", "vocab_size"}


@dataclass(frozen=True)
class OpenClipArch:
    """A standard CLIP ViT as open_clip's model config describes it."""

    name: str
    embed_dim: int
    quick_gelu: bool
    image_size: int
    patch_size: int
    vision_width: int
    vision_layers: int
    vision_heads: int
    vision_mlp: int
    text_width: int
    text_layers: int
    text_heads: int
    text_mlp: int
    context_length: int
    vocab_size: int


def _check_keys(part: str, config: dict[str, Any], where: str) -> None:
    unsupported = []
    for key, value in config.items():
        if key in SHAPE_KEYS[part] or key in TRAINING_KEYS[part]:
            continue
        default = DEFAULTS[part].get(key, KeyError)
        if default is KeyError or (value != default and not (key == "block_type" and value == "default")):
            unsupported.append(f"{key}={value!r}")
    if unsupported:
        section = {"vision": "vision_cfg", "text": "text_cfg", "model": "the model config"}[part]
        raise ExportError(
            f"{where}: {section} has {', '.join(unsupported)}: liftgs-export --open-clip converts the "
            "standard CLIP ViT (open_clip's CLIP class with its default blocks and pooling) only; export it "
            "with open_clip and torch.onnx.export (the table's open-clip layout)"
        )


def read_arch(config: dict[str, Any], where: str) -> OpenClipArch:
    """OpenClipArch from an open_clip model config (the model_configs/*.json format, or the "model_cfg" of
    open_clip_config.json); ExportError naming `where` and any setting CLIPModel cannot represent."""
    config = config.get("model_cfg", config)
    missing = [k for k in ("embed_dim", "vision_cfg", "text_cfg") if k not in config]
    if missing:
        raise ExportError(f"{where}: not an open_clip model config (no {', '.join(missing)})")
    vision, text = dict(config["vision_cfg"]), dict(config["text_cfg"])
    if "multimodal_cfg" in config:
        raise ExportError(f"{where}: a CoCa model (multimodal_cfg): not a CLIP liftgs-export converts")
    if isinstance(vision.get("layers", 12), list | tuple):
        raise ExportError(
            f"{where}: a ModifiedResNet image tower (layers is a list): only ViT towers convert"
        )
    _check_keys("model", config, where)
    _check_keys("vision", vision, where)
    _check_keys("text", text, where)
    size = vision.get("image_size", 224)
    if isinstance(size, list | tuple):
        if len(set(size)) != 1:
            raise ExportError(f"{where}: image_size {size}: only square inputs convert")
        size = size[0]
    v_width, t_width = int(vision.get("width", 768)), int(text.get("width", 512))
    return OpenClipArch(
        name=where,
        embed_dim=int(config["embed_dim"]),
        quick_gelu=bool(config.get("quick_gelu", False)),
        image_size=int(size),
        patch_size=int(vision.get("patch_size", 16)),
        vision_width=v_width,
        vision_layers=int(vision.get("layers", 12)),
        vision_heads=v_width // int(vision.get("head_width", 64)),
        vision_mlp=int(v_width * float(vision.get("mlp_ratio", 4.0))),
        text_width=t_width,
        text_layers=int(text.get("layers", 12)),
        text_heads=int(text.get("heads", 8)),
        text_mlp=int(t_width * float(text.get("mlp_ratio", 4.0))),
        context_length=int(text.get("context_length", 77)),
        vocab_size=int(text.get("vocab_size", 49408)),
    )


def _open_clip_package() -> Path | None:
    """The installed open_clip package's folder, found without importing it (it imports torchvision)."""
    spec = importlib.util.find_spec("open_clip")
    if spec is None or not spec.submodule_search_locations:
        return None
    return Path(next(iter(spec.submodule_search_locations)))


def _read_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ExportError(f"{path}: not readable as JSON: {exc}") from None


def find_config(source: Path, arch: str | None) -> tuple[dict[str, Any], dict[str, Any], str]:
    """(open_clip model config, preprocess config, where it came from) for a checkpoint file or hub folder:
    --arch as a JSON file or an open_clip model name, else the folder's open_clip_config.json."""
    folder = source if source.is_dir() else source.parent
    hub = _read_json(folder / CONFIG_FILE) if (folder / CONFIG_FILE).is_file() else {}
    preprocess = dict(hub.get("preprocess_cfg", {}))
    if arch is None:
        if "model_cfg" not in hub:
            raise ExportError(
                f"{source}: no {CONFIG_FILE} beside it; name the architecture: --arch ViT-B-32 (an open_clip "
                "model name, with open_clip installed) or --arch model_config.json (open_clip's format)"
            )
        return hub["model_cfg"], preprocess, str(folder / CONFIG_FILE)
    if arch.endswith(".json"):
        return _read_json(Path(arch)), preprocess, arch
    package = _open_clip_package()
    if package is None:
        raise ExportError(
            f"--arch {arch}: open_clip is not installed, so its model configs are not here; give its "
            "model_configs/<name>.json file instead (--arch path/to/ViT-B-32.json)"
        )
    path = package / "model_configs" / f"{arch}.json"
    if not path.is_file():
        names = sorted(p.stem for p in (package / "model_configs").glob("ViT-*.json"))
        raise ExportError(f"--arch {arch}: not an open_clip model name (ViT models: {', '.join(names)})")
    return _read_json(path), preprocess, str(path)


def read_weights(source: Path) -> tuple[dict[str, torch.Tensor], Path]:
    """(state dict, the file read) of a checkpoint file or an open_clip hub folder: safetensors, or a torch
    pickle loaded weights-only; a training checkpoint's "state_dict" and DataParallel's "module." prefix are
    unwrapped as open_clip's load_state_dict does."""
    path = source
    if source.is_dir():
        found = [source / n for n in WEIGHT_FILES if (source / n).is_file()]
        if not found:
            raise ExportError(
                f"{source}: none of {', '.join(WEIGHT_FILES)} (an open_clip hub folder's weights)"
            )
        path = found[0]
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        try:
            state: Any = load_file(str(path))
        except Exception as exc:
            raise ExportError(f"{path}: not a safetensors file: {exc}") from None
    else:
        if _is_torchscript(path):
            raise ExportError(
                f"{path}: a TorchScript archive (OpenAI's original CLIP .pt files are), which liftgs does "
                "not load; convert it once where open_clip is installed: open_clip.create_model(NAME, "
                "pretrained='openai') then torch.save(model.state_dict(), FILE)"
            )
        state = load_weights_only(path)
    if isinstance(state, dict) and isinstance(state.get("state_dict"), dict):
        state = state["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ExportError(
            f"{path}: expected a state dict of tensors (open_clip's), found {type(state).__name__}"
        )
    if state and next(iter(state)).startswith("module."):
        state = {k.removeprefix("module."): v for k, v in state.items()}
    return state, path


def _is_torchscript(path: Path) -> bool:
    """A TorchScript archive: a zip holding constants.pkl (torch.save's zip has none)."""
    if not zipfile.is_zipfile(path):
        return False
    with zipfile.ZipFile(path) as archive:
        return any(n.endswith("/constants.pkl") for n in archive.namelist())


def _rename(
    state: dict[str, torch.Tensor], arch: OpenClipArch, path: Path
) -> tuple[dict[str, tuple[str, Any]], dict[str, str]]:
    """({CLIPModel key: (source key, tensor)} for the weights found, {CLIPModel key: the source key it is read
    from}); ExportError listing the checkpoint's keys that a standard CLIP ViT does not have."""
    out: dict[str, tuple[str, Any]] = {}
    sources: dict[str, str] = {}
    used: set[str] = set()

    def take(src: str, dst: str, fn=lambda t: t) -> None:  # type: ignore[no-untyped-def]
        sources[dst] = src
        if src in state:
            out[dst] = (src, fn(state[src]))
            used.add(src)

    def blocks(src: str, dst: str, layers: int) -> None:
        for i in range(layers):
            s, d = f"{src}transformer.resblocks.{i}.", f"{dst}encoder.layers.{i}."
            for part, name in (("weight", "in_proj_weight"), ("bias", "in_proj_bias")):
                for proj in "qkv":
                    sources[d + f"self_attn.{proj}_proj.{part}"] = s + f"attn.{name}"
                if s + f"attn.{name}" in state:
                    q, k, v = state[s + f"attn.{name}"].chunk(3)
                    for proj, t in zip("qkv", (q, k, v), strict=True):
                        out[d + f"self_attn.{proj}_proj.{part}"] = (s + f"attn.{name}", t)
                    used.add(s + f"attn.{name}")
            for a, b in (
                ("attn.out_proj", "self_attn.out_proj"),
                ("ln_1", "layer_norm1"),
                ("ln_2", "layer_norm2"),
                ("mlp.c_fc", "mlp.fc1"),
                ("mlp.c_proj", "mlp.fc2"),
            ):
                take(f"{s}{a}.weight", f"{d}{b}.weight")
                take(f"{s}{a}.bias", f"{d}{b}.bias")

    take("visual.conv1.weight", "vision_model.embeddings.patch_embedding.weight")
    take("visual.class_embedding", "vision_model.embeddings.class_embedding")
    take("visual.positional_embedding", "vision_model.embeddings.position_embedding.weight")
    for a, b in (("ln_pre", "pre_layrnorm"), ("ln_post", "post_layernorm")):
        take(f"visual.{a}.weight", f"vision_model.{b}.weight")
        take(f"visual.{a}.bias", f"vision_model.{b}.bias")
    blocks("visual.", "vision_model.", arch.vision_layers)
    take("visual.proj", "visual_projection.weight", lambda t: t.T.contiguous())
    take("token_embedding.weight", "text_model.embeddings.token_embedding.weight")
    take("positional_embedding", "text_model.embeddings.position_embedding.weight")
    blocks("", "text_model.", arch.text_layers)
    take("ln_final.weight", "text_model.final_layer_norm.weight")
    take("ln_final.bias", "text_model.final_layer_norm.bias")
    take("text_projection", "text_projection.weight", lambda t: t.T.contiguous())
    take("logit_scale", "logit_scale", lambda t: t.reshape(()))

    unknown = sorted(k for k in state if k not in used and k not in EXTRA_KEYS)
    if unknown:
        hint = (
            " (a CustomTextCLIP: the text tower under 'text.')"
            if any(k.startswith("text.") for k in unknown)
            else ""
        )
        raise ExportError(
            f"{path}: weights a standard CLIP ViT of {arch.name} does not have{hint}: "
            f"{', '.join(unknown[:8])}{' ...' if len(unknown) > 8 else ''}"
        )
    return out, sources


def to_clip_model(state: dict[str, torch.Tensor], arch: OpenClipArch, path: Path) -> Any:
    """transformers CLIPModel (eval) holding the checkpoint's weights; ExportError listing every weight that
    is missing or whose shape differs from `arch`'s."""
    transformers = need("transformers")
    act = "quick_gelu" if arch.quick_gelu else "gelu"  # open_clip's QuickGELU / nn.GELU (exact)
    config = transformers.CLIPConfig(
        projection_dim=arch.embed_dim,
        vision_config={
            "hidden_size": arch.vision_width,
            "intermediate_size": arch.vision_mlp,
            "num_hidden_layers": arch.vision_layers,
            "num_attention_heads": arch.vision_heads,
            "image_size": arch.image_size,
            "patch_size": arch.patch_size,
            "hidden_act": act,
            "layer_norm_eps": 1e-5,  # torch's LayerNorm default, which open_clip uses
            "projection_dim": arch.embed_dim,
        },
        text_config={
            "vocab_size": arch.vocab_size,
            "hidden_size": arch.text_width,
            "intermediate_size": arch.text_mlp,
            "num_hidden_layers": arch.text_layers,
            "num_attention_heads": arch.text_heads,
            "max_position_embeddings": arch.context_length,
            "hidden_act": act,
            "layer_norm_eps": 1e-5,
            "projection_dim": arch.embed_dim,
            # pooled at the end-of-text token, the vocabulary's last id (open_clip pools at argmax(ids))
            "bos_token_id": arch.vocab_size - 2,
            "eos_token_id": arch.vocab_size - 1,
            "pad_token_id": arch.vocab_size - 1,
        },
    )
    with torch.device("meta"):  # no random init of what the checkpoint replaces (ViT-L-14: 108 s, 1 core)
        model = transformers.CLIPModel(config).eval()
    renamed, sources = _rename(state, arch, path)
    target = model.state_dict()
    missing = [sources.get(dst, dst) for dst in target if dst not in renamed and "position_ids" not in dst]
    problems = [f"{src}: missing" for src in dict.fromkeys(missing)]  # position_ids: CLIPModel's own buffer
    for dst, (src, tensor) in renamed.items():
        if dst in target and tuple(tensor.shape) != tuple(target[dst].shape):
            problems.append(f"{src}: {list(tensor.shape)}, expected {list(target[dst].shape)}")
    if problems:
        raise ExportError(
            f"{path}: does not fit {arch.name} ({len(problems)} weights): {'; '.join(problems[:6])}"
            f"{' ...' if len(problems) > 6 else ''}"
        )
    weights = {dst: t.float().contiguous() for dst, (_, t) in renamed.items()}
    result = model.load_state_dict(weights, strict=False, assign=True)  # adopts the tensors: no second copy
    assert not result.unexpected_keys, result.unexpected_keys  # every renamed key is one of target's
    for module in model.modules():  # the embeddings' position_ids, a non-persistent buffer: built here
        if isinstance(getattr(module, "position_ids", None), torch.Tensor):
            module.position_ids = torch.arange(module.position_ids.shape[-1]).expand((1, -1))
    left = [name for name, t in [*model.named_parameters(), *model.named_buffers()] if t.is_meta]
    assert not left, left  # every weight came from the checkpoint (checked above) or was built here
    return model


def bpe_tokenizer(bpe_path: Path, out: Path) -> None:
    """Write OpenAI CLIP's BPE tokenizer (open_clip's SimpleTokenizer vocabulary: 256 byte symbols, the same
    with the end-of-word mark, 48,894 merges, start and end of text; 49,408 ids) into `out` as transformers'
    CLIPTokenizer files (tokenizer.json, tokenizer_config.json)."""
    transformers = need("transformers")
    with gzip.open(bpe_path) as f:
        lines = f.read().decode("utf-8").split("\n")[1 : BPE_MERGES + 1]
    merges = [tuple(line.split()) for line in lines]
    symbols = list(_bytes_to_unicode().values())
    vocab = symbols + [s + "</w>" for s in symbols] + ["".join(m) for m in merges] + [SOT, EOT]
    tokenizer = transformers.CLIPTokenizer(vocab={t: i for i, t in enumerate(vocab)}, merges=merges)
    tokenizer.save_pretrained(str(out))


def _bytes_to_unicode() -> dict[int, str]:
    """GPT-2's byte -> printable-character table, which OpenAI CLIP's BPE is written in."""
    printable = [
        *range(ord("!"), ord("~") + 1),
        *range(ord("¡"), ord("¬") + 1),
        *range(ord("®"), ord("ÿ") + 1),
    ]
    chars, extra = list(printable), 0
    for b in range(256):
        if b not in printable:
            printable.append(b)
            chars.append(256 + extra)
            extra += 1
    return dict(zip(printable, map(chr, chars), strict=True))


def _tokenizer(tokenizer: Path | None, source: Path, arch: OpenClipArch, out: Path) -> str:
    """The bundle's tokenizer files in `out`: --tokenizer's, else the hub folder's own tokenizer.json (LAION's
    folders hold one), else OpenAI's BPE from an installed open_clip; returns a note saying which."""
    if tokenizer is None and source.is_dir() and (source / "tokenizer.json").is_file():
        tokenizer = source
    if tokenizer is not None:
        folder = tokenizer if tokenizer.is_dir() else tokenizer.parent
        if not (folder / "tokenizer.json").is_file():
            raise ExportError(f"--tokenizer {tokenizer}: no tokenizer.json there")
        copied = copy_if_present(
            folder, out, ("tokenizer.json", "tokenizer_config.json", "special_tokens_map.json")
        )
        return f"tokenizer from {folder}: copied {', '.join(copied)}"
    package = _open_clip_package()
    if package is None or not (package / BPE_FILE).is_file():
        raise ExportError(
            "no tokenizer: give --tokenizer DIR (a folder with the model's tokenizer.json, e.g. any Hugging "
            f"Face CLIP folder for OpenAI's vocabulary), or install open_clip (its {BPE_FILE} is read)"
        )
    if arch.vocab_size != 49408:
        raise ExportError(
            f"{arch.name}: vocab_size {arch.vocab_size}, not the 49408 of OpenAI's BPE; give --tokenizer"
        )
    bpe_tokenizer(package / BPE_FILE, out)
    return f"tokenizer: OpenAI's BPE from {package / BPE_FILE}"


def export_open_clip(
    source: Path, out: Path, arch: str | None = None, tokenizer: Path | None = None
) -> tuple[Parity, list[str]]:
    """Export the open_clip checkpoint `source` (a file, or a hub folder with open_clip_config.json) to `out`;
    returns (the parity check, notes)."""
    config, preprocess, where = find_config(source, arch)
    spec = read_arch(config, where)
    state, path = read_weights(source)
    model = to_clip_model(state, spec, path)
    out.mkdir(parents=True, exist_ok=True)
    notes = [
        f"architecture from {where}: ViT {spec.vision_layers}x{spec.vision_width}/{spec.patch_size} "
        f"at {spec.image_size} px, text {spec.text_layers}x{spec.text_width}, "
        f"{'QuickGELU' if spec.quick_gelu else 'GELU'}"
    ]
    notes.append(_tokenizer(tokenizer, source, spec, out))
    model.config.to_json_file(str(out / "config.json"))
    processor = image_processor_config(False, spec.image_size, preprocess.get("mean"), preprocess.get("std"))
    (out / "preprocessor_config.json").write_text(json.dumps(processor, indent=2) + "\n")
    for key in ("resize_mode", "interpolation"):
        if key in preprocess and preprocess[key] not in ("shortest", "bicubic"):
            notes.append(
                f"{CONFIG_FILE} preprocess_cfg {key}={preprocess[key]!r}: the bundle resizes square "
                "crops bicubic to the input size (the labeler's crops are square)"
            )
    return export_clip_towers(
        model, False, out, f"liftgs-export clip --open-clip {path} ({where})", notes, None
    )
