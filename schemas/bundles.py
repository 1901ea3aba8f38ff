"""The model-bundle contract (docs/DESIGN.md, "Model bundles"): a folder of ONNX exports plus an optional
`bundle.json`, shared by the labeler (SAM, CLIP image tower) and the trainer side (CLIP text tower).

Everything here is pure: specs, constants, expected signatures and the checks against a model's found
signature (`TensorInfo` lists). Opening ONNX sessions is each runtime's job (`labeler.bundles`,
`schemas.text_tower`); this module never imports onnxruntime.
"""

from __future__ import annotations

import hashlib
import json
import os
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


def no_onnxruntime_telemetry() -> None:
    """Call before onnxruntime is imported: onnxruntime 1.32 looks up Microsoft's telemetry host
    (mobile.events.data.microsoft.com) unless ORT_DISABLE_TELEMETRY is set when it loads. liftgs runs on
    users' private scans and never phones home; the runtimes also call
    `onnxruntime.disable_telemetry_events()` once it is loaded."""
    os.environ["ORT_DISABLE_TELEMETRY"] = "1"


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
) -> None:
    """Raise BundleError unless the model at `path` has every expected input and output (name, rank,
    dtype)."""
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
        raise BundleError(
            f"{path}: ONNX signature does not match: {'; '.join(problems)}.\n"
            f"  expected inputs:  {', '.join(map(str, inputs))}\n"
            f"  expected outputs: {', '.join(map(str, outputs))}\n"
            f"  found inputs:     {', '.join(map(str, found_inputs))}\n"
            f"  found outputs:    {', '.join(map(str, found_outputs))}"
        )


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


SpecT = TypeVar("SpecT", "SamSpec", "ClipSpec")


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
    """bundle.json of a SAM bundle. Tensor names are whatever the exporter chose: an empty name is found
    by shape, an empty convention is read from the image input's shape."""

    kind: str = "sam"
    encoder: str = "encoder.onnx"
    decoder: str = "decoder.onnx"
    encoder_convention: str = ""  # "nchw" or "hwc" (SAM_ENCODER_CONVENTIONS); "" = from the input's shape
    encoder_input: str = ""  # the image input's name; "" = the encoder's only input
    encoder_output: str = ""  # the embeddings output's name; "" = the only [B,256,h,w] output
    decoder_inputs: dict[str, str] = field(default_factory=dict)  # official name -> this export's name
    decoder_outputs: dict[str, str] = field(default_factory=dict)
    image_size: int = 1024
    pixel_mean: tuple[float, float, float] = SAM_PIXEL_MEAN
    pixel_std: tuple[float, float, float] = SAM_PIXEL_STD
    mask_threshold: float = 0.0


def _snippet(**settings: Any) -> str:
    return json.dumps({"kind": "sam", **settings})


def _convention_of(image: TensorInfo) -> str | None:
    """ "nchw" for rank 4 with 3 channels first, "hwc" for rank 3 with 3 channels last, else None."""

    def three(axis: Any) -> bool:
        return not isinstance(axis, int) or axis in (3, -1, 0)

    if len(image.shape) == 4 and three(image.shape[1]):
        return "nchw"
    if len(image.shape) == 3 and three(image.shape[2]):
        return "hwc"
    return None


def resolve_sam_encoder(
    spec: SamSpec, path: Path, inputs: list[TensorInfo], outputs: list[TensorInfo], bundle_json: Path
) -> None:
    """Fill spec.encoder_input, encoder_output and encoder_convention from the encoder's signature (names
    as given, else found by shape), or raise BundleError naming the file, what was found and expected, and
    a bundle.json that would be accepted where one can help."""
    found = f"found inputs: {', '.join(map(str, inputs))}; outputs: {', '.join(map(str, outputs))}"
    if spec.encoder_convention and spec.encoder_convention not in SAM_ENCODER_CONVENTIONS:
        raise BundleError(
            f"{bundle_json}: encoder_convention {spec.encoder_convention!r}, expected one of "
            f"{sorted(SAM_ENCODER_CONVENTIONS)} (or leave it out: it is read from the input's shape)"
        )
    if spec.encoder_input:
        image = next((t for t in inputs if t.name == spec.encoder_input), None)
        if image is None:
            raise BundleError(
                f"{path}: no input named {spec.encoder_input!r} (encoder_input in {bundle_json}); {found}. "
                f"Name one of the found inputs, e.g. {bundle_json}: "
                f"{_snippet(encoder_input=inputs[0].name if inputs else '?')}"
            )
    elif len(inputs) == 1:
        image = inputs[0]
    else:
        candidates = [t.name for t in inputs if _convention_of(t)] or [t.name for t in inputs]
        raise BundleError(
            f"{path}: {len(inputs)} inputs, expected one image input; {found}. Name the image input in "
            f"{bundle_json}: {_snippet(encoder_input=candidates[0] if candidates else '?')}"
        )
    convention = _convention_of(image) if image.dtype == "float32" else None
    if convention is None:
        raise BundleError(
            f"{path}: input {image} is not a SAM image input; expected "
            f"{SAM_ENCODER_CONVENTIONS['nchw']} (convention nchw) or {SAM_ENCODER_CONVENTIONS['hwc']} "
            f"(convention hwc). Export the image encoder with one of these inputs; no bundle.json can change "
            f"what the graph takes"
        )
    if spec.encoder_convention and spec.encoder_convention != convention:
        raise BundleError(
            f"{bundle_json}: encoder_convention {spec.encoder_convention!r}, but {path}'s input {image} is "
            f"the {convention!r} convention ({SAM_ENCODER_CONVENTIONS[convention]}); write "
            f"{_snippet(encoder_input=image.name, encoder_convention=convention)} or leave the convention out"
        )

    def embeddings_like(t: TensorInfo) -> bool:
        channels = t.shape[1] if len(t.shape) == 4 else None
        return (
            len(t.shape) == 4
            and t.dtype == "float32"
            and (not isinstance(channels, int) or channels == SAM_EMBED_CHANNELS)
        )

    if spec.encoder_output:
        embeddings = next((t for t in outputs if t.name == spec.encoder_output), None)
        if embeddings is None:
            raise BundleError(
                f"{path}: no output named {spec.encoder_output!r} (encoder_output in {bundle_json}); {found}"
            )
    else:
        matches = [t for t in outputs if embeddings_like(t)]
        if len(matches) != 1:
            raise BundleError(
                f"{path}: {len(matches)} outputs look like image embeddings [batch, 256, h, w] float32, "
                f"expected one; {found}."
                + (
                    f" Name it in {bundle_json}: {_snippet(encoder_output=matches[0].name)}"
                    if matches
                    else " Export the image encoder with its [batch, 256, S/16, S/16] embeddings output"
                )
            )
        embeddings = matches[0]
    if not embeddings_like(embeddings):
        raise BundleError(
            f"{path}: output {embeddings} is not SAM image embeddings; "
            "expected [batch, 256, S/16, S/16] float32"
        )
    spec.encoder_input, spec.encoder_output, spec.encoder_convention = image.name, embeddings.name, convention
    check_sam_encoder_size(spec, path, image, bundle_json)


def check_sam_encoder_size(spec: SamSpec, path: Path, image: TensorInfo, bundle_json: Path) -> None:
    """The encoder's declared (static) image axes against what the labeler feeds: [1,3,S,S] for "nchw",
    [H,W,3] with max(H,W) = S for "hwc" (S = image_size). Dynamic axes accept anything."""
    s = spec.image_size
    if spec.encoder_convention == "nchw":
        expected: tuple[Any, ...] = (1, 3, s, s)
        where = "[batch, channels, height, width]"
    else:
        expected = ("H", "W", 3)
        where = "[height, width, channels]"
    for axis, (found, want) in enumerate(zip(image.shape, expected, strict=True)):
        if not isinstance(found, int) or found <= 0:
            continue
        if isinstance(want, int) and found != want:
            raise BundleError(
                f"{path}: input {image.name!r} {where} is declared {list(image.shape)}, but the labeler "
                f"feeds {list(expected)} (axis {axis} is {found}, expected {want}); "
                f"set image_size in {bundle_json} to the size the encoder was exported for"
            )
    if spec.encoder_convention == "hwc":
        static = [d for d in image.shape[:2] if isinstance(d, int) and d > 0]
        if static and max(static) > s:
            raise BundleError(
                f"{path}: input {image.name!r} {where} is declared {list(image.shape)}, larger than the "
                f"long side {s} the labeler resizes to; set image_size in {bundle_json}"
            )


def sam_decoder_signature(spec: SamSpec, bundle_json: Path) -> tuple[list[Sig], list[Sig]]:
    """The decoder's expected signature under this export's names (official names unless bundle.json's
    decoder_inputs / decoder_outputs rename them)."""
    for key, renames, sigs in (
        ("decoder_inputs", spec.decoder_inputs, SAM_DECODER_INPUTS),
        ("decoder_outputs", spec.decoder_outputs, SAM_DECODER_OUTPUTS),
    ):
        unknown = sorted(set(renames) - {sig.name for sig in sigs})
        if unknown:
            raise BundleError(
                f"{bundle_json}: {key} renames {unknown}, which the SAM decoder does not have; its "
                f"{key[8:]} are {[sig.name for sig in sigs]} (map each official name to your export's)"
            )
    return (
        [Sig(spec.decoder_inputs.get(s.name, s.name), s.rank, s.dtype) for s in SAM_DECODER_INPUTS],
        [Sig(spec.decoder_outputs.get(s.name, s.name), s.rank, s.dtype) for s in SAM_DECODER_OUTPUTS],
    )


# ---------------------------------------------------------------------------------------------------------
# CLIP (open_clip / OpenAI-style image and text towers, Hugging Face tokenizer.json)
# ---------------------------------------------------------------------------------------------------------
@dataclass
class ClipSpec:
    """bundle.json of a CLIP bundle."""

    kind: str = "clip"
    image: str = "image.onnx"
    text: str = "text.onnx"
    tokenizer: str = "tokenizer.json"
    embed_dim: int = 0  # 0 = read from the tower's output
    image_size: int = 224
    mean: tuple[float, float, float] = CLIP_MEAN
    std: tuple[float, float, float] = CLIP_STD
    context_length: int = 77
    pad_id: int = 0
    image_input: str = "image"
    image_output: str = "image_embeds"
    text_input: str = "text"
    text_output: str = "text_embeds"
    token_output: str = ""  # per-token [B,77,F] output name, "" when the export has none


def clip_hashes(folder: Path, spec: ClipSpec) -> dict[str, str]:
    """SHA-256 of the bundle's three files (the labels' provenance)."""
    paths = (folder / spec.image, folder / spec.text, folder / spec.tokenizer)
    return {p.name: sha256(p) for p in paths}


def image_tower_signature(spec: ClipSpec) -> tuple[list[Sig], list[Sig]]:
    """[B,3,S,S] float32 pixels -> [B,F] float32 embeddings."""
    return [Sig(spec.image_input, 4, "float32")], [Sig(spec.image_output, 2, "float32")]


def text_tower_signature(spec: ClipSpec) -> tuple[list[Sig], list[Sig]]:
    """[B,context] int64 ids -> [B,F] float32 pooled (+ [B,context,F] per token when the export has it)."""
    outputs = [Sig(spec.text_output, 2, "float32")]
    if spec.token_output:
        outputs.append(Sig(spec.token_output, 3, "float32"))
    return [Sig(spec.text_input, 2, "int64")], outputs


def infer_image_tower_names(spec: ClipSpec, inputs: list[TensorInfo], outputs: list[TensorInfo]) -> None:
    """A bundle without bundle.json: the image tower's first input and first output."""
    spec.image_input, spec.image_output = inputs[0].name, outputs[0].name


def infer_text_tower_names(spec: ClipSpec, inputs: list[TensorInfo], outputs: list[TensorInfo]) -> None:
    """A bundle without bundle.json: the text tower's first input, its pooled [B,F] output and its
    per-token [B,context,F] output (when it has one)."""
    spec.text_input = inputs[0].name
    spec.text_output = next((o.name for o in outputs if len(o.shape) == 2), outputs[0].name)
    spec.token_output = next((o.name for o in outputs if len(o.shape) == 3), "")


def embed_dim_of(spec: ClipSpec, path: Path, pooled: TensorInfo) -> int:
    """The embedding size: bundle.json's embed_dim, else the static second axis of a pooled output."""
    if spec.embed_dim:
        return spec.embed_dim
    dim = pooled.shape[1]
    if not isinstance(dim, int):
        raise BundleError(f"{path}: embedding size is dynamic; set embed_dim in bundle.json")
    return dim
