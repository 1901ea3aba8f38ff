"""CLIP bundle layouts (docs/DESIGN.md, "Model bundles"): open_clip's two towers and the Hugging Face
layouts (`vision_model.onnx` + `text_model.onnx`, or one `model.onnx`), CLIP or SigLIP, with what a
Hugging Face folder's preprocessor_config.json, config.json and tokenizer configs say; the names each
tower's tensors go by; the text feed and the similarity the model was trained with; and `open_clip_tower`,
the opening both towers share (`labeler.bundles.ClipImageTower`, `schemas.text_tower.ClipTextTower`)."""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from liftgs.schemas.bundles import (
    BundleError,
    ClipSpec,
    Sig,
    TensorInfo,
    accepted_bundle_json,
    check_signature,
    describe,
    load_spec,
    read_bundle_json,
    sha256,
)
from liftgs.schemas.onnx_runtime import open_session, pruned_session

CLIP_LAYOUTS = {
    # open_clip / OpenAI-style exports of the two towers (names in bundle.json, or the first input/output)
    "open-clip": ("image.onnx", "text.onnx"),
    # optimum / Transformers.js (Xenova/clip-vit-*, siglip): CLIPVisionModelWithProjection and
    # CLIPTextModelWithProjection (or SigLIP's towers), or one model.onnx holding both
    "hf-clip": ("vision_model.onnx", "text_model.onnx"),
}
HF_JOINT_CLIP = "model.onnx"
SIMILARITIES = {
    "softmax": "CLIP: softmax over texts of logit_scale * cosine",
    "sigmoid": "SigLIP: sigmoid(logit_scale * cosine + logit_bias), each pair on its own",
}
SIGMOID_MODEL_TYPES = ("siglip", "siglip2")  # config.json model_type of SigLIP-style checkpoints
TEXT_RULES = {
    # transformers' SiglipTokenizer (SentencePiece): lower-cased, ASCII punctuation removed, runs of
    # whitespace made one space, stripped, before the SentencePiece model; its end token appended when the
    # tokenizer.json's post-processor does not add it (a tokenizer.json converted from spiece.model has none)
    "siglip": "lowercase, strip punctuation and whitespace, append the end token (SiglipTokenizer)",
}
TOKENIZER_CLASS_RULES = {"SiglipTokenizer": "siglip"}  # tokenizer_config.json's tokenizer_class -> rules
UNSUPPORTED_TOKENIZERS = {
    # SigLIP 2's Gemma tokenizer pads on the left and lower-cases in the class, not the file
    "Siglip2Tokenizer": "SigLIP 2 (its Gemma tokenizer pads on the left)",
    "GemmaTokenizer": "SigLIP 2 (its Gemma tokenizer pads on the left)",
    "GemmaTokenizerFast": "SigLIP 2 (its Gemma tokenizer pads on the left)",
}


def clip_hashes(folder: Path, spec: ClipSpec) -> dict[str, str]:
    """SHA-256 of the bundle's files (the labels' provenance), by path inside the bundle."""
    names = dict.fromkeys((spec.image, spec.text, spec.tokenizer))
    return {name: sha256(folder / name) for name in names}


def find_clip_files(folder: Path, spec: ClipSpec) -> None:
    """Fill spec.image, spec.text and spec.layout: the files bundle.json names, else the first found of
    image.onnx + text.onnx, vision_model.onnx + text_model.onnx, model.onnx (both towers in one), in the
    folder or its onnx/ subfolder."""
    if spec.layout and spec.layout not in CLIP_LAYOUTS:
        raise BundleError(
            f"{folder / 'bundle.json'}: layout {spec.layout!r}, expected one of {sorted(CLIP_LAYOUTS)}"
        )
    if spec.image and spec.text:
        hf = {*CLIP_LAYOUTS["hf-clip"], HF_JOINT_CLIP}
        spec.layout = spec.layout or ("hf-clip" if Path(spec.image).name in hf else "open-clip")
        return
    for sub in (folder, folder / "onnx"):
        prefix = "" if sub == folder else "onnx/"
        for layout, (image, text) in CLIP_LAYOUTS.items():
            if (sub / image).is_file() and (sub / text).is_file():
                spec.image, spec.text, spec.layout = prefix + image, prefix + text, spec.layout or layout
                return
        if (sub / HF_JOINT_CLIP).is_file():
            spec.image = spec.text = prefix + HF_JOINT_CLIP
            spec.layout = spec.layout or "hf-clip"
            return
    found = (
        sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*.onnx")) if folder.is_dir() else []
    )
    raise BundleError(
        f"{folder}: no CLIP towers found; expected "
        + "; ".join(f"{layout}: {i} + {t}" for layout, (i, t) in CLIP_LAYOUTS.items())
        + f"; or one {HF_JOINT_CLIP} with both (in the folder or onnx/); found {found or 'no .onnx files'}. "
        f"Name them in {folder / 'bundle.json'}: "
        + json.dumps({"kind": "clip", "image": "IMAGE.onnx", "text": "TEXT.onnx"})
    )


def _json_file(path: Path) -> dict[str, Any]:
    if not path.is_file():
        return {}
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise BundleError(f"{path}: invalid JSON: {exc}") from None
    return data if isinstance(data, dict) else {}


def apply_hf_clip_configs(spec: ClipSpec, folder: Path, stated: set[str]) -> None:
    """What a Hugging Face folder's own files say, for the settings bundle.json did not state:
    preprocessor_config.json (image_size from crop_size / size, mean/std, given in 0-1 units as liftgs
    uses them), config.json (without a preprocessor_config.json, as optimum leaves it out: image_size =
    vision_config.image_size, and SiglipImageProcessor's mean/std 0.5 for SigLIP; context_length =
    text_config.max_position_embeddings; similarity from
    model_type) and tokenizer_config.json / special_tokens_map.json (pad_token and eos_token by name, looked
    up in tokenizer.json by the text tower; text_rules from the tokenizer_class). config.json's
    pad_token_id is not read: transformers' tokenizers pad with the tokenizer's pad_token (CLIP's
    config.json says 1, its tokenizer pads with <|endoftext|>)."""
    updates = {**_image_settings(folder), **_tokenizer_settings(folder)}
    for key, value in updates.items():
        if key not in stated:
            setattr(spec, key, value)


def _image_settings(folder: Path) -> dict[str, Any]:
    """image_size, mean and std from preprocessor_config.json, else config.json; context_length and
    similarity from config.json."""
    pre = _json_file(folder / "preprocessor_config.json")
    size = pre.get("crop_size") or pre.get("size") or {}
    side = size.get("height") or size.get("shortest_edge") if isinstance(size, dict) else size
    updates: dict[str, Any] = {}
    if side:
        updates["image_size"] = int(side)
    for key, source in (("mean", "image_mean"), ("std", "image_std")):
        if source in pre:
            updates[key] = tuple(float(v) for v in pre[source])
    config = _json_file(folder / "config.json")
    model_type = config.get("model_type", "")
    text_config = config.get("text_config") or {}
    vision_size = (config.get("vision_config") or {}).get("image_size")
    if "image_size" not in updates and vision_size:  # no preprocessor_config.json (optimum copies none)
        updates["image_size"] = int(vision_size)
    if not pre and model_type in SIGMOID_MODEL_TYPES:  # SiglipImageProcessor's defaults
        updates["mean"] = updates["std"] = (0.5, 0.5, 0.5)
    if text_config.get("max_position_embeddings"):
        updates["context_length"] = int(text_config["max_position_embeddings"])
    if model_type:
        updates["similarity"] = "sigmoid" if model_type in SIGMOID_MODEL_TYPES else "softmax"
    return updates


def _tokenizer_settings(folder: Path) -> dict[str, Any]:
    """pad_token and eos_token by name (tokenizer_config.json, else special_tokens_map.json) and the
    text_rules of the tokenizer_class; BundleError for a tokenizer class liftgs does not tokenise."""
    tokenizer_config = _json_file(folder / "tokenizer_config.json")
    special = _json_file(folder / "special_tokens_map.json")
    updates: dict[str, Any] = {}
    for key in ("pad_token", "eos_token"):
        token = tokenizer_config.get(key) or special.get(key)
        token = token.get("content") if isinstance(token, dict) else token
        if isinstance(token, str) and token:
            updates[key] = token
    tokenizer_class = str(tokenizer_config.get("tokenizer_class", ""))
    if tokenizer_class in UNSUPPORTED_TOKENIZERS:
        raise BundleError(
            f"{folder / 'tokenizer_config.json'}: tokenizer_class {tokenizer_class!r} is "
            f"{UNSUPPORTED_TOKENIZERS[tokenizer_class]}, which liftgs does not tokenise as transformers "
            f"does yet; use a CLIP or SigLIP bundle"
        )
    if tokenizer_class in TOKENIZER_CLASS_RULES:
        updates["text_rules"] = TOKENIZER_CLASS_RULES[tokenizer_class]
    return updates


def resolve_clip_spec(folder: Path, spec: ClipSpec, stated: set[str]) -> None:
    """Files, layout and (for Hugging Face folders) the settings their configs give; the similarity
    checked and defaulted. `stated`: the keys bundle.json set."""
    find_clip_files(folder, spec)
    if spec.layout == "hf-clip":
        apply_hf_clip_configs(spec, folder, stated)
    if spec.text_rules and spec.text_rules not in TEXT_RULES:
        raise BundleError(
            f"{folder / 'bundle.json'}: text_rules {spec.text_rules!r}, expected '' or one of "
            f"{sorted(TEXT_RULES)}"
        )
    if spec.similarity and spec.similarity not in SIMILARITIES:
        raise BundleError(
            f"{folder / 'bundle.json'}: similarity {spec.similarity!r}, "
            f"expected one of {sorted(SIMILARITIES)}"
        )
    spec.similarity = spec.similarity or "softmax"


def image_tower_signature(spec: ClipSpec) -> tuple[list[Sig], list[Sig]]:
    """[B,3,S,S] float32 pixels -> [B,F] float32 embeddings."""
    return [Sig(spec.image_input, 4, "float32")], [Sig(spec.image_output, 2, "float32")]


def text_tower_signature(spec: ClipSpec) -> tuple[list[Sig], list[Sig]]:
    """[B,context] int64 ids -> [B,F] float32 pooled (+ [B,context,F] per token when the export has it)."""
    outputs = [Sig(spec.text_output, 2, "float32")]
    if spec.token_output:
        outputs.append(Sig(spec.token_output, 3, "float32"))
    return [Sig(spec.text_input, 2, "int64")], outputs


CLIP_NAME_SETTINGS = ("image_input", "image_output", "text_input", "text_output", "token_output")


def clip_signature_fix(spec: ClipSpec, bundle_json: Path) -> Callable[[dict[str, str], dict[str, str]], str]:
    """check_signature's `fix` for a CLIP tower: the renames it pairs, as the bundle.json settings
    (image_input, text_output, ...) that name this export's tensors."""
    setting_of = {getattr(spec, key): key for key in CLIP_NAME_SETTINGS if getattr(spec, key)}

    def fix(renamed_in: dict[str, str], renamed_out: dict[str, str]) -> str:
        pairs = {**renamed_in, **renamed_out}
        settings = {setting_of[name]: found for name, found in pairs.items() if name in setting_of}
        return "name this export's tensors: " + accepted_bundle_json(bundle_json, "clip", **settings)

    return fix


def infer_image_tower_names(spec: ClipSpec, inputs: list[TensorInfo], outputs: list[TensorInfo]) -> None:
    """Names the bundle did not state: a Hugging Face tower's pixel_values -> image_embeds (or SigLIP's
    pooler_output); otherwise the first input and the first output."""
    names = {t.name for t in inputs}
    out = {t.name for t in outputs}
    spec.image_input = "pixel_values" if "pixel_values" in names else inputs[0].name
    spec.image_output = next((n for n in ("image_embeds", "pooler_output") if n in out), outputs[0].name)


def infer_text_tower_names(spec: ClipSpec, inputs: list[TensorInfo], outputs: list[TensorInfo]) -> None:
    """Names the bundle did not state: input_ids (+ attention_mask) -> text_embeds (or pooler_output) and
    the per-token last_hidden_state of a Hugging Face tower; otherwise the first input, the pooled [B,F]
    output and the per-token [B,context,F] output (when there is one)."""
    names = {t.name for t in inputs}
    out = {t.name: t for t in outputs}
    spec.text_input = "input_ids" if "input_ids" in names else inputs[0].name
    spec.text_mask_input = "attention_mask" if "attention_mask" in names else ""
    pooled = [n for n in ("text_embeds", "pooler_output") if n in out and len(out[n].shape) == 2]
    spec.text_output = (
        pooled[0] if pooled else next((o.name for o in outputs if len(o.shape) == 2), outputs[0].name)
    )
    tokens = [o.name for o in outputs if len(o.shape) == 3]
    spec.token_output = (
        "last_hidden_state" if "last_hidden_state" in tokens else (tokens[0] if tokens else "")
    )


def infer_unstated_names(
    spec: ClipSpec,
    infer: Any,
    inputs: list[TensorInfo],
    outputs: list[TensorInfo],
    stated: set[str],
) -> None:
    """Apply `infer` (infer_image_tower_names / infer_text_tower_names) for the names bundle.json did not
    state: all of them without a bundle.json, and a Hugging Face folder's names either way."""
    guess = replace(spec)
    infer(guess, inputs, outputs)
    for key in (
        "image_input",
        "image_output",
        "text_input",
        "text_output",
        "text_mask_input",
        "token_output",
    ):
        if key not in stated:
            setattr(spec, key, getattr(guess, key))


def text_tower_inputs(spec: ClipSpec, ids: np.ndarray, lengths: np.ndarray) -> dict[str, np.ndarray]:
    """The text session's feed for [B,context] int64 ids of `lengths` real tokens: the attention mask is 1
    on real tokens for CLIP (its pooled token is the end token, padding after it), all ones for SigLIP
    (trained on fixed-length padded text, pooled on the last position)."""
    feed = {spec.text_input: ids}
    if spec.text_mask_input:
        if spec.similarity == "sigmoid":
            mask = np.ones_like(ids)
        else:
            mask = (np.arange(ids.shape[1])[None, :] < lengths[:, None]).astype(ids.dtype)
        feed[spec.text_mask_input] = mask
    return feed


def text_similarity(spec: ClipSpec, image: np.ndarray, text: np.ndarray) -> np.ndarray:
    """[N,F] and [T,F] L2-normalised embeddings -> [N,T] float32 match probabilities the way the model was
    trained: softmax over the T texts of logit_scale * cosine (CLIP), or sigmoid(logit_scale * cosine +
    logit_bias) per pair (SigLIP)."""
    logits = spec.logit_scale * (image.astype(np.float64) @ text.astype(np.float64).T)
    if spec.similarity == "sigmoid":
        out = 1.0 / (1.0 + np.exp(-(logits + spec.logit_bias)))
    else:
        logits -= logits.max(axis=1, keepdims=True)
        out = np.exp(logits)
        out /= out.sum(axis=1, keepdims=True)
    return out.astype(np.float32)


def embed_dim_of(spec: ClipSpec, path: Path, pooled: TensorInfo) -> int:
    """The embedding size: bundle.json's embed_dim, else the static second axis of a pooled output."""
    if spec.embed_dim:
        return spec.embed_dim
    dim = pooled.shape[1]
    if not isinstance(dim, int):
        raise BundleError(f"{path}: embedding size is dynamic; set embed_dim in bundle.json")
    return dim


@dataclass
class OpenedTower:
    """One tower of a CLIP bundle, opened and checked: the resolved spec (names, embed_dim), whether it
    was inferred (no bundle.json), the settings bundle.json stated, the file and its session."""

    spec: ClipSpec
    inferred: bool
    stated: set[str]
    path: Path
    session: Any

    @property
    def outputs(self) -> list[TensorInfo]:
        return describe(self.session.get_outputs())

    def keep_only(self, inputs: list[str], outputs: list[str], providers: str, threads: int) -> None:
        """One model.onnx holding both towers: run only this tower's subgraph (`inputs` -> `outputs`)."""
        if len(self.session.get_inputs()) > len(inputs):
            self.session = pruned_session(self.path, outputs, providers, threads, inputs)


def open_clip_tower(folder: Path, tower: str, providers: str = "cpu", threads: int = 0) -> OpenedTower:
    """The "image" or "text" tower of the CLIP bundle in `folder`: spec read and resolved (files, layout,
    Hugging Face configs), session opened, unstated tensor names inferred, signature checked (a refusal
    prints the bundle.json that would be accepted) and the embedding size read from the pooled output."""
    spec, inferred = load_spec(folder, ClipSpec, "CLIP")
    stated = set(read_bundle_json(folder) or {})
    resolve_clip_spec(folder, spec, stated)
    image = tower == "image"
    path = folder / (spec.image if image else spec.text)
    session = open_session(path, providers, threads)
    inputs, outputs = describe(session.get_inputs()), describe(session.get_outputs())
    if inferred or spec.layout == "hf-clip":
        infer = infer_image_tower_names if image else infer_text_tower_names
        infer_unstated_names(spec, infer, inputs, outputs, stated)
    signature = image_tower_signature(spec) if image else text_tower_signature(spec)
    check_signature(path, inputs, outputs, *signature, fix=clip_signature_fix(spec, folder / "bundle.json"))
    pooled_name = spec.image_output if image else spec.text_output
    spec.embed_dim = embed_dim_of(spec, path, next(o for o in outputs if o.name == pooled_name))
    return OpenedTower(spec, inferred, stated, path, session)
