"""The model-bundle contract (docs/DESIGN.md, "Model bundles"): a folder of ONNX exports plus an optional
`bundle.json`, shared by the labeler (SAM, CLIP image tower) and the trainer side (CLIP text tower).

Only the contract: the specs (`SamSpec`, `ClipSpec`), constants, the official SAM decoder signature, the
found-vs-expected check (`check_signature`, with the bundle.json that would be accepted) and the errors.
The layouts each family comes in are adapters beside their runtimes: `labeler.sam_layouts` (SAM, beside
`labeler.bundles.SamBundle`) and `schemas.clip_layouts` (CLIP / SigLIP and their Hugging Face configs,
beside both towers); opening sessions is `schemas.onnx_runtime`'s. Nothing here imports a runtime or has
an effect when imported.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

SAM_PIXEL_MEAN = (123.675, 116.28, 103.53)
SAM_PIXEL_STD = (58.395, 57.12, 57.375)
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
ONNX_DTYPES = {
    "tensor(float)": "float32",
    "tensor(int64)": "int64",
    "tensor(int32)": "int32",
    "tensor(float16)": "float16",
    "tensor(double)": "float64",
    "tensor(bool)": "bool",
}


class BundleError(Exception):
    """A bundle that cannot be used; the message names the file and lists expected vs found signatures."""


@dataclass(frozen=True)
class Sig:
    """Expected tensor: name, rank, dtype ("float32" / "int64")."""

    name: str
    rank: int
    dtype: str

    def __str__(self) -> str:
        return f"{self.name} rank {self.rank} {self.dtype}"


@dataclass(frozen=True)
class TensorInfo:
    """A found tensor of an ONNX model: name, shape (ints and symbolic axis names), ONNX type string."""

    name: str
    shape: tuple[Any, ...]
    type: str

    @property
    def dtype(self) -> str:
        return ONNX_DTYPES.get(self.type, self.type)

    def __str__(self) -> str:
        return f"{self.name} rank {len(self.shape)} {self.dtype} shape {list(self.shape)}"


def describe(nodes: list[Any]) -> list[TensorInfo]:
    """A runtime's tensor descriptions (onnxruntime's NodeArg: .name, .shape, .type) as TensorInfo."""
    return [TensorInfo(n.name, tuple(n.shape), n.type) for n in nodes]


def check_signature(
    path: Path,
    found_inputs: list[TensorInfo],
    found_outputs: list[TensorInfo],
    inputs: list[Sig],
    outputs: list[Sig],
    fix: Callable[[dict[str, str], dict[str, str]], str] | None = None,
) -> None:
    """Raise BundleError unless the model at `path` has every expected input and output (name, rank,
    dtype). `fix`: called with the missing (inputs, outputs) renames it can pair by rank and dtype
    (rename_suggestion), it returns the line that tells what bundle.json would be accepted."""
    problems = []
    for kind, expected, nodes in (("input", inputs, found_inputs), ("output", outputs, found_outputs)):
        by_name = {n.name: n for n in nodes}
        for sig in expected:
            node = by_name.get(sig.name)
            if node is None:
                problems.append(f"missing {kind} {sig.name!r}")
            elif len(node.shape) != sig.rank or node.dtype != sig.dtype:
                problems.append(
                    f"{kind} {sig.name!r} is rank {len(node.shape)} {node.dtype}, "
                    f"expected rank {sig.rank} {sig.dtype}"
                )
    if problems:
        hint = ""
        if fix is not None:
            renames = rename_suggestion(inputs, found_inputs), rename_suggestion(outputs, found_outputs)
            hint = "\n  " + fix(*renames) if any(renames) else ""
        raise BundleError(
            f"{path}: ONNX signature does not match: {'; '.join(problems)}.\n"
            f"  expected inputs:  {', '.join(map(str, inputs))}\n"
            f"  expected outputs: {', '.join(map(str, outputs))}\n"
            f"  found inputs:     {', '.join(map(str, found_inputs))}\n"
            f"  found outputs:    {', '.join(map(str, found_outputs))}" + hint
        )


def rename_suggestion(expected: list[Sig], found: list[TensorInfo]) -> dict[str, str]:
    """{expected name: found name} for each expected tensor missing by name, paired in order with a found
    tensor of the same rank and dtype that no expected name has (the export names tensors its own way)."""
    names = {s.name for s in expected}
    spare = [t for t in found if t.name not in names]
    pairs: dict[str, str] = {}
    for sig in expected:
        if any(t.name == sig.name for t in found):
            continue
        match = next((t for t in spare if len(t.shape) == sig.rank and t.dtype == sig.dtype), None)
        if match is not None:
            pairs[sig.name] = match.name
            spare.remove(match)
    return pairs


def accepted_bundle_json(bundle_json: Path, kind: str, **settings: Any) -> str:
    """The bundle.json that would be accepted: the folder's own (if any) with `settings` merged in (dicts
    merged key by key), as one JSON line to write to `bundle_json`."""
    current = read_bundle_json(bundle_json.parent) or {}
    merged: dict[str, Any] = {"kind": kind, **current}
    for key, value in settings.items():
        merged[key] = {**merged.get(key, {}), **value} if isinstance(value, dict) else value
    return f"write {bundle_json}: {json.dumps(merged)}"


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read_bundle_json(folder: Path) -> dict[str, Any] | None:
    """folder/bundle.json as a dict, or None when the folder has none."""
    path = folder / "bundle.json"
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise BundleError(f"{path}: invalid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise BundleError(f"{path}: expected a JSON object")
    return data


SpecT = TypeVar("SpecT", "SamSpec", "ClipSpec", "CaptionerSpec")


def load_spec(folder: Path, spec_type: type[SpecT], what: str) -> tuple[SpecT, bool]:
    """(the spec of the bundle in `folder`, whether it was inferred: no bundle.json). `what` names the
    bundle in errors ("SAM", "CLIP")."""
    if not folder.is_dir():
        raise BundleError(f"{folder}: {what} bundle folder is missing")
    data = read_bundle_json(folder)
    known = spec_type.__dataclass_fields__
    unknown = sorted(k for k in (data or {}) if k not in known and k != "note")
    if unknown:
        raise BundleError(
            f"{folder / 'bundle.json'}: unknown setting(s) {unknown}; a {what} bundle.json knows "
            f"{sorted(known)} (and a free-text 'note')"
        )
    spec = spec_type(**{k: v for k, v in (data or {}).items() if k in known})
    expected = spec_type.__dataclass_fields__["kind"].default
    if spec.kind != expected:
        raise BundleError(f"{folder / 'bundle.json'}: kind is {spec.kind!r}, expected {expected!r}")
    return spec, data is None


# ---------------------------------------------------------------------------------------------------------
# SAM (segment-anything's official decoder export; encoder exports in two conventions)
# ---------------------------------------------------------------------------------------------------------
SAM_DECODER_INPUTS = [
    Sig("image_embeddings", 4, "float32"),
    Sig("point_coords", 3, "float32"),
    Sig("point_labels", 2, "float32"),
    Sig("mask_input", 4, "float32"),
    Sig("has_mask_input", 1, "float32"),
    Sig("orig_im_size", 1, "float32"),
]
SAM_DECODER_OUTPUTS = [
    Sig("masks", 4, "float32"),
    Sig("iou_predictions", 2, "float32"),
    Sig("low_res_masks", 4, "float32"),
]
SAM_ENCODER_CONVENTIONS = {
    # segment-anything's predictor: a normalised, zero-padded [B,3,S,S] batch (torch.onnx.export of
    # the image encoder; the input is named whatever the exporter chose: image, x, input, pixel_values)
    "nchw": "[batch, 3, S, S] float32, normalised with pixel_mean/pixel_std and zero-padded",
    # samexporter --use-preprocess: [H,W,3] RGB 0-255 with the long side S; the graph normalises and pads
    "hwc": "[H, W, 3] float32 RGB 0-255, long side S (the graph normalises and pads)",
}
SAM_EMBED_CHANNELS = 256  # image_embeddings [B,256,S/16,S/16]
SAM_LOW_RES = 256  # the decoder's low-res mask side ([B,M,256,256] logits)


@dataclass
class SamSpec:
    """bundle.json of a SAM bundle. Every setting may be left out: files and layout are found from the
    folder's contents, tensor names of segment-anything encoders by shape, the convention from the
    image input's shape, Hugging Face preprocessing from preprocessor_config.json."""

    kind: str = "sam"
    layout: str = ""  # SAM_LAYOUTS; "" = from the encoder's outputs
    encoder: str = ""  # "" = found in the folder (find_sam_files)
    decoder: str = ""
    resize: str = ""  # "longest" (long side to S, zero-padded) or "square" (SxS); "" = the layout's
    encoder_convention: str = ""  # "nchw" or "hwc" (SAM_ENCODER_CONVENTIONS); "" = from the input's shape
    encoder_input: str = ""  # the image input's name; "" = the encoder's only input
    encoder_output: str = ""  # the embeddings output's name; "" = the only [B,256,h,w] output
    decoder_inputs: dict[str, str] = field(default_factory=dict)  # official name -> this export's name
    decoder_outputs: dict[str, str] = field(default_factory=dict)
    image_size: int = 1024
    pixel_mean: tuple[float, float, float] = SAM_PIXEL_MEAN
    pixel_std: tuple[float, float, float] = SAM_PIXEL_STD
    mask_threshold: float = 0.0


# ---------------------------------------------------------------------------------------------------------
# CLIP (open_clip / OpenAI-style image and text towers, Hugging Face tokenizer.json)
# ---------------------------------------------------------------------------------------------------------
@dataclass
class ClipSpec:
    """bundle.json of a CLIP bundle. Left out, files and layout are found from the folder's contents,
    names from the signatures, and a Hugging Face folder's preprocessor_config.json, config.json and
    tokenizer_config.json give size, mean/std, context length, padding and the similarity."""

    kind: str = "clip"
    layout: str = ""  # CLIP_LAYOUTS; "" = from the folder's files
    image: str = ""  # "" = found in the folder (find_clip_files)
    text: str = ""
    tokenizer: str = "tokenizer.json"
    embed_dim: int = 0  # 0 = read from the tower's output
    image_size: int = 224
    mean: tuple[float, float, float] = CLIP_MEAN
    std: tuple[float, float, float] = CLIP_STD
    context_length: int = 77  # every text is padded (and truncated) to this length
    pad_id: int = 0
    # special tokens by name (a Hugging Face folder's tokenizer_config.json / special_tokens_map.json): the
    # text tower looks their ids up in tokenizer.json whatever its model type (BPE, WordPiece, Unigram)
    pad_token: str = ""
    eos_token: str = ""
    eos_id: int = -1  # -1 = eos_token's id (only SigLIP's text rules use it)
    # the tokenizer class's own text rules beyond tokenizer.json (TEXT_RULES); "" = tokenizer.json as is
    text_rules: str = ""
    image_input: str = "image"
    image_output: str = "image_embeds"
    text_input: str = "text"
    text_output: str = "text_embeds"
    text_mask_input: str = ""  # the text tower's attention-mask input, "" when it has none
    token_output: str = ""  # per-token [B,context,F] output name, "" when the export has none
    similarity: str = ""  # SIMILARITIES; "" = sigmoid for SigLIP checkpoints, else softmax
    logit_scale: float = 100.0  # CLIP's learned temperature (exp of logit_scale), SigLIP's scale
    logit_bias: float = 0.0  # SigLIP's learned bias


@dataclass
class CaptionerSpec:
    """bundle.json of a captioner bundle (optional; files, tokens and preprocessing come from the Hugging
    Face folder itself): tensors an export names its own way, mapped from the official names
    (pixel_values, last_hidden_state; input_ids, encoder_hidden_states, logits, past_key_values.* /
    present.*) to the export's, for the encoder and for every decoder file."""

    kind: str = "captioner"
    encoder_inputs: dict[str, str] = field(default_factory=dict)
    encoder_outputs: dict[str, str] = field(default_factory=dict)
    decoder_inputs: dict[str, str] = field(default_factory=dict)
    decoder_outputs: dict[str, str] = field(default_factory=dict)
