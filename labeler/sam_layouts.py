"""SAM bundle layouts (docs/DESIGN.md, "Model bundles"; the contract is `schemas.bundles`): which files
each layout has (segment-anything, samexporter's SAM 2, Hugging Face SamModel / Sam2Model), their
signatures, the preprocessing a Hugging Face folder's preprocessor_config.json states, and the resolution
of a folder's files and signatures into a `SamSpec` that `labeler.bundles.SamBundle` runs."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from liftgs.schemas.bundles import (
    SAM_DECODER_INPUTS,
    SAM_DECODER_OUTPUTS,
    SAM_EMBED_CHANNELS,
    SAM_ENCODER_CONVENTIONS,
    BundleError,
    SamSpec,
    Sig,
    TensorInfo,
    accepted_bundle_json,
    check_signature,
)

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
    image, convention = _encoder_image(spec, path, inputs, bundle_json, found)
    embeddings = _encoder_embeddings(spec, path, outputs, bundle_json, found)
    spec.encoder_input, spec.encoder_output, spec.encoder_convention = image.name, embeddings.name, convention
    check_sam_encoder_size(spec, path, image, bundle_json)


def _encoder_image(
    spec: SamSpec, path: Path, inputs: list[TensorInfo], bundle_json: Path, found: str
) -> tuple[TensorInfo, str]:
    """The encoder's image input (spec.encoder_input, else the only input) and its convention."""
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
    return image, convention


def _embeddings_like(t: TensorInfo) -> bool:
    """[batch, 256, h, w] float32 (channels unknown allowed)."""
    channels = t.shape[1] if len(t.shape) == 4 else None
    return (
        len(t.shape) == 4
        and t.dtype == "float32"
        and (not isinstance(channels, int) or channels == SAM_EMBED_CHANNELS)
    )


def _encoder_embeddings(
    spec: SamSpec, path: Path, outputs: list[TensorInfo], bundle_json: Path, found: str
) -> TensorInfo:
    """The encoder's image-embeddings output (spec.encoder_output, else the one output shaped like it)."""
    if spec.encoder_output:
        embeddings = next((t for t in outputs if t.name == spec.encoder_output), None)
        if embeddings is None:
            raise BundleError(
                f"{path}: no output named {spec.encoder_output!r} (encoder_output in {bundle_json}); {found}"
            )
    else:
        matches = [t for t in outputs if _embeddings_like(t)]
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
    if not _embeddings_like(embeddings):
        raise BundleError(
            f"{path}: output {embeddings} is not SAM image embeddings; "
            "expected [batch, 256, S/16, S/16] float32"
        )
    return embeddings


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
