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
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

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


def subgraph(path: Path, outputs: list[str], inputs: list[str] | None = None) -> bytes:
    """The serialized subgraph of the ONNX model at `path` that computes `outputs` from `inputs` (default:
    every input of the model, so the same feed serves both). For one file holding several models (both
    CLIP towers) and for dropping outputs the labeler does not use. onnx is imported here only."""
    import onnx
    import onnx.utils

    model = onnx.load(str(path))
    inputs = inputs or [i.name for i in model.graph.input]
    return onnx.utils.Extractor(model).extract_model(inputs, outputs).SerializeToString()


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


# ---------------------------------------------------------------------------------------------------------
# SAM layouts: which files, which signatures, which preprocessing (README "Model bundles" has the table)
# ---------------------------------------------------------------------------------------------------------
SAM_LAYOUTS = {
    # segment-anything's scripts/export_onnx_model.py decoder + an image-encoder export (nchw or hwc)
    "segment-anything": ("encoder.onnx", "decoder.onnx"),
    # samexporter's export_sam2.py (SAM 2 / 2.1): encoder image -> high_res_feats_0/1 + image_embed
    "sam2": ("encoder.onnx", "decoder.onnx"),
    # optimum / Transformers.js export of transformers' SamModel (Xenova/sam-vit-*, slimsam)
    "hf-sam": ("vision_encoder.onnx", "prompt_encoder_mask_decoder.onnx"),
    # the same export of Sam2Model (onnx-community/sam2.1-hiera-*-ONNX)
    "hf-sam2": ("vision_encoder.onnx", "prompt_encoder_mask_decoder.onnx"),
}
# the [1,256,S/16,S/16] image embeddings' output name per layout (SamImage.embeddings; the others: .extra)
SAM_EMBEDDINGS = {"sam2": "image_embed", "hf-sam": "image_embeddings", "hf-sam2": "image_embeddings.2"}
SAM2_FAMILY = ("sam2", "hf-sam2")  # SAM 2's preprocessing (square resize) and AMG defaults
# SAM 2's automatic mask generator differs from SAM 1's in one default (sam2/automatic_mask_generator.py)
SAM2_AMG_PRED_IOU_THRESH = 0.8
SAM2_ENCODER_OUTPUTS = [
    Sig("high_res_feats_0", 4, "float32"),  # [1,32,S/4,S/4]
    Sig("high_res_feats_1", 4, "float32"),  # [1,64,S/8,S/8]
    Sig("image_embed", 4, "float32"),  # [1,256,S/16,S/16]
]
SAM2_DECODER_INPUTS = [
    Sig("image_embed", 4, "float32"),
    Sig("high_res_feats_0", 4, "float32"),
    Sig("high_res_feats_1", 4, "float32"),
    Sig("point_coords", 3, "float32"),  # [P,N,2] in the SxS input frame; the graph adds the padding point
    Sig("point_labels", 2, "float32"),  # [P,N]
    Sig("mask_input", 4, "float32"),  # [P,1,S/4,S/4]
    Sig("has_mask_input", 1, "float32"),  # [P]
]
SAM2_DECODER_OUTPUTS = [
    Sig("masks", 4, "float32"),  # [P,3,S/4,S/4] low-res logits (the 3 multimask outputs)
    Sig("iou_predictions", 2, "float32"),  # [P,3]
]
HF_SAM_ENCODER_INPUTS = [Sig("pixel_values", 4, "float32")]  # [1,3,S,S] normalised (and padded)
HF_SAM_ENCODER_OUTPUTS = [
    Sig("image_embeddings", 4, "float32"),  # [1,256,S/16,S/16]
    Sig("image_positional_embeddings", 4, "float32"),  # [1,256,S/16,S/16]
]
HF_SAM2_ENCODER_OUTPUTS = [
    Sig("image_embeddings.0", 4, "float32"),  # [1,32,S/4,S/4]
    Sig("image_embeddings.1", 4, "float32"),  # [1,64,S/8,S/8]
    Sig("image_embeddings.2", 4, "float32"),  # [1,256,S/16,S/16]
]
HF_SAM_PROMPT_INPUTS = [
    Sig("input_points", 4, "float32"),  # [1,P,N,2] in the resized frame; P is the point-batch axis
    Sig("input_labels", 3, "int64"),  # [1,P,N]
]
HF_SAM_DECODER_OUTPUTS = [
    Sig("iou_scores", 3, "float32"),  # [1,P,3]
    Sig("pred_masks", 5, "float32"),  # [1,P,3,S/4,S/4] low-res logits
]


def sam_layout_signature(layout: str) -> tuple[list[Sig], list[Sig], list[Sig], list[Sig]]:
    """(encoder inputs, encoder outputs, decoder inputs, decoder outputs) a layout's files must have;
    segment-anything's encoder is matched by shape instead (resolve_sam_encoder), so its lists are
    empty there."""
    if layout == "sam2":
        return [], SAM2_ENCODER_OUTPUTS, SAM2_DECODER_INPUTS, SAM2_DECODER_OUTPUTS
    if layout == "hf-sam":
        decoder = [*HF_SAM_PROMPT_INPUTS, *HF_SAM_ENCODER_OUTPUTS]
        return HF_SAM_ENCODER_INPUTS, HF_SAM_ENCODER_OUTPUTS, decoder, HF_SAM_DECODER_OUTPUTS
    if layout == "hf-sam2":
        decoder = [*HF_SAM_PROMPT_INPUTS, *HF_SAM2_ENCODER_OUTPUTS]
        return HF_SAM_ENCODER_INPUTS, HF_SAM2_ENCODER_OUTPUTS, decoder, HF_SAM_DECODER_OUTPUTS
    return [], [], SAM_DECODER_INPUTS, SAM_DECODER_OUTPUTS


def sam_layout_of(encoder_outputs: list[TensorInfo]) -> str:
    """The layout an encoder's output names say (the decoder is then checked against it)."""
    names = {t.name for t in encoder_outputs}
    if {s.name for s in SAM2_ENCODER_OUTPUTS} <= names:
        return "sam2"
    if {s.name for s in HF_SAM2_ENCODER_OUTPUTS} <= names:
        return "hf-sam2"
    if {s.name for s in HF_SAM_ENCODER_OUTPUTS} <= names:
        return "hf-sam"
    return "segment-anything"


def find_sam_files(folder: Path, spec: SamSpec) -> tuple[Path, Path]:
    """(encoder, decoder) of the bundle: the files bundle.json names, else the first pair found of
    encoder.onnx + decoder.onnx, vision_encoder.onnx + prompt_encoder_mask_decoder.onnx (in the folder or
    its onnx/ subfolder, as Transformers.js lays them out), or one *encoder*.onnx + one *decoder*.onnx
    (samexporter's names, e.g. sam2.1_hiera_tiny.encoder.onnx)."""
    if spec.encoder and spec.decoder:
        return folder / spec.encoder, folder / spec.decoder
    pairs = [SAM_LAYOUTS["segment-anything"], SAM_LAYOUTS["hf-sam"]]
    for sub in (folder, folder / "onnx"):
        for encoder, decoder in pairs:
            if (sub / encoder).is_file() and (sub / decoder).is_file():
                return sub / encoder, sub / decoder
    encoders = sorted(p for p in folder.glob("*encoder*.onnx") if "decoder" not in p.name)
    decoders = sorted(folder.glob("*decoder*.onnx"))
    if len(encoders) == 1 and len(decoders) == 1:
        return encoders[0], decoders[0]
    found = sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*.onnx"))
    raise BundleError(
        f"{folder}: no SAM encoder + decoder pair found; expected one of "
        + "; ".join(f"{layout}: {e} + {d}" for layout, (e, d) in SAM_LAYOUTS.items())
        + " (in the folder or onnx/), or one *encoder*.onnx and one *decoder*.onnx; "
        f"found {found or 'no .onnx files'}. Name them in {folder / 'bundle.json'}: "
        + json.dumps({"kind": "sam", "encoder": "ENCODER.onnx", "decoder": "DECODER.onnx"})
    )


def apply_hf_preprocessor(spec: SamSpec, folder: Path, stated: set[str]) -> None:
    """A Hugging Face folder's preprocessor_config.json (SamImageProcessor / Sam2ImageProcessor) sets
    image_size, resize and pixel_mean/std (converted to 0-255 units) unless bundle.json `stated` them."""
    path = folder / "preprocessor_config.json"
    if not path.is_file():
        return
    try:
        config = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise BundleError(f"{path}: invalid JSON: {exc}") from None
    scale = 1.0 / float(config.get("rescale_factor", 1 / 255)) if config.get("do_rescale", True) else 1.0
    size = config.get("size") or {}
    if "image_size" not in stated:
        side = size.get("longest_edge") or size.get("height")
        if side:
            spec.image_size = int(side)
    if "resize" not in stated and size:
        spec.resize = "longest" if "longest_edge" in size else "square"
    for key, source in (("pixel_mean", "image_mean"), ("pixel_std", "image_std")):
        if key not in stated and source in config:
            values = config[source]
            if not (isinstance(values, list) and len(values) == 3):
                raise BundleError(f"{path}: {source} must be a list of 3 numbers, found {values!r}")
            setattr(spec, key, tuple(float(v) * scale for v in values))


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


def sam_decoder_sigs(layout: str) -> tuple[list[Sig], list[Sig]]:
    """The official (inputs, outputs) of a layout's decoder, the names decoder_inputs / decoder_outputs
    rename from."""
    return sam_layout_signature(layout)[2:]


def sam_decoder_signature(spec: SamSpec, bundle_json: Path, layout: str = "") -> tuple[list[Sig], list[Sig]]:
    """The decoder's expected signature under this export's names (the layout's official names unless
    bundle.json's decoder_inputs / decoder_outputs rename them; every layout)."""
    layout = layout or spec.layout or "segment-anything"
    official_in, official_out = sam_decoder_sigs(layout)
    optional = [Sig("input_boxes", 3, "float32")] if layout.startswith("hf-") else []  # fed when present
    for key, renames, sigs in (
        ("decoder_inputs", spec.decoder_inputs, [*official_in, *optional]),
        ("decoder_outputs", spec.decoder_outputs, official_out),
    ):
        unknown = sorted(set(renames) - {sig.name for sig in sigs})
        if unknown:
            raise BundleError(
                f"{bundle_json}: {key} renames {unknown}, which the SAM decoder does not have; its "
                f"{key[8:]} are {[sig.name for sig in sigs]} (map each official name to your export's)"
            )
    return (
        [Sig(spec.decoder_inputs.get(s.name, s.name), s.rank, s.dtype) for s in official_in],
        [Sig(spec.decoder_outputs.get(s.name, s.name), s.rank, s.dtype) for s in official_out],
    )


def check_sam_decoder(
    spec: SamSpec,
    path: Path,
    inputs: list[TensorInfo],
    outputs: list[TensorInfo],
    layout: str,
    bundle_json: Path,
) -> None:
    """The decoder against its layout's signature under bundle.json's renames; a refusal names the
    bundle.json (decoder_inputs / decoder_outputs from official to this export's names) that would be
    accepted when the missing tensors pair with found ones by rank and dtype."""
    back_in = {v: k for k, v in spec.decoder_inputs.items()}
    back_out = {v: k for k, v in spec.decoder_outputs.items()}

    def fix(renamed_in: dict[str, str], renamed_out: dict[str, str]) -> str:
        settings: dict[str, Any] = {"layout": layout}
        if renamed_in:
            settings["decoder_inputs"] = {back_in.get(k, k): v for k, v in renamed_in.items()}
        if renamed_out:
            settings["decoder_outputs"] = {back_out.get(k, k): v for k, v in renamed_out.items()}
        return "map the official names to this export's: " + accepted_bundle_json(
            bundle_json, "sam", **settings
        )

    check_signature(path, inputs, outputs, *sam_decoder_signature(spec, bundle_json, layout), fix=fix)


# ---------------------------------------------------------------------------------------------------------
# CLIP (open_clip / OpenAI-style image and text towers, Hugging Face tokenizer.json)
# ---------------------------------------------------------------------------------------------------------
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
    tokenizer_config = _json_file(folder / "tokenizer_config.json")
    special = _json_file(folder / "special_tokens_map.json")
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
    for key, value in updates.items():
        if key not in stated:
            setattr(spec, key, value)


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


def resolve_sam_layout(
    spec: SamSpec,
    encoder: tuple[Path, list[TensorInfo], list[TensorInfo]],
    decoder: tuple[Path, list[TensorInfo], list[TensorInfo]],
    bundle_json: Path,
) -> None:
    """Fill spec.layout, resize and the encoder's names from the two models' signatures ((path, inputs,
    outputs) each), or raise BundleError naming the file with the expected and found signatures."""
    enc_path, enc_in, enc_out = encoder
    dec_path, dec_in, dec_out = decoder
    found = sam_layout_of(enc_out)
    if spec.layout and spec.layout not in SAM_LAYOUTS:
        raise BundleError(f"{bundle_json}: layout {spec.layout!r}, expected one of {sorted(SAM_LAYOUTS)}")
    if spec.layout and found != spec.layout and spec.layout != "segment-anything":
        enc_inputs, enc_outputs = sam_layout_signature(spec.layout)[:2]
        check_signature(enc_path, enc_in, enc_out, enc_inputs, enc_outputs)  # raises: says what is missing
    layout = spec.layout or found
    if spec.resize and spec.resize not in ("longest", "square"):
        raise BundleError(f"{bundle_json}: resize {spec.resize!r}, expected 'longest' or 'square'")
    if layout == "segment-anything":
        resolve_sam_encoder(spec, enc_path, enc_in, enc_out, bundle_json)
        check_sam_decoder(spec, dec_path, dec_in, dec_out, layout, bundle_json)
    else:
        enc_inputs, enc_outputs = sam_layout_signature(layout)[:2]
        if len(enc_in) != 1:
            raise BundleError(
                f"{enc_path}: {len(enc_in)} inputs, expected one image input "
                f"[1, 3, S, S] float32; found {', '.join(map(str, enc_in))}"
            )
        image = enc_in[0]
        check_signature(enc_path, enc_in, enc_out, enc_inputs or [Sig(image.name, 4, "float32")], enc_outputs)
        check_sam_decoder(spec, dec_path, dec_in, dec_out, layout, bundle_json)
        dec_inputs = sam_decoder_signature(spec, bundle_json, layout)[0]
        boxes = {spec.decoder_inputs.get("input_boxes", "input_boxes")} if layout.startswith("hf-") else set()
        feedable = {s.name for s in dec_inputs} | boxes
        unknown = [t for t in dec_in if t.name not in feedable]
        if unknown:  # e.g. a SAM 2 decoder exported with orig_im_size (not samexporter's)
            raise BundleError(
                f"{dec_path}: input(s) {', '.join(map(str, unknown))} that the {layout} layout does not have "
                f"and liftgs cannot feed; expected inputs: {', '.join(map(str, dec_inputs))}"
            )
        spec.encoder_input, spec.encoder_convention = image.name, "nchw"
        check_sam_encoder_size(spec, enc_path, image, bundle_json)
    spec.layout = layout
    spec.resize = spec.resize or ("square" if layout in SAM2_FAMILY else "longest")
