"""`liftgs-export sam --hf DIR`: a Hugging Face `SamModel` or `Sam2Model` folder to a SAM bundle in the
layout optimum / Transformers.js give these models on the hubs (labeler.sam_layouts.SAM_LAYOUTS "hf-sam",
"hf-sam2"): vision_encoder.onnx + prompt_encoder_mask_decoder.onnx + preprocessor_config.json."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from liftgs.labeler.export.common import (
    ExportError,
    Parity,
    copy_if_present,
    load_hf,
    max_abs,
    probe_image,
    probe_prompts,
)
from liftgs.labeler.sam_layouts import (
    HF_SAM2_ENCODER_OUTPUTS,
    HF_SAM_ENCODER_OUTPUTS,
    SAM_EMBEDDINGS,
    SAM_LAYOUTS,
)
from liftgs.labeler.stubs import export_onnx
from liftgs.schemas.bundles import SAM_PIXEL_MEAN, SAM_PIXEL_STD

SAM_CLASSES = {"sam": "SamModel", "sam2": "Sam2Model"}


class SamVision(nn.Module):
    """pixel_values [B,3,S,S] -> SamModel: image_embeddings, image_positional_embeddings [B,256,S/16,S/16];
    Sam2Model: image_embeddings.0 [B,32,S/4,S/4], .1 [B,64,S/8,S/8], .2 [B,256,S/16,S/16]."""

    def __init__(self, model: nn.Module, sam2: bool):
        super().__init__()
        self.model, self.sam2 = model, sam2

    def forward(self, pixel_values: torch.Tensor) -> tuple[torch.Tensor, ...]:
        if self.sam2:
            return tuple(self.model.get_image_embeddings(pixel_values))
        embeddings = self.model.get_image_embeddings(pixel_values)
        positional = self.model.get_image_wide_positional_embeddings().repeat(embeddings.shape[0], 1, 1, 1)
        return embeddings, positional


class SamPromptDecoder(nn.Module):
    """input_points [1,P,N,2] (resized-frame pixels), input_labels [1,P,N] int64 and the vision outputs ->
    iou_scores [1,P,3], pred_masks [1,P,3,S/4,S/4] (the model's forward with multimask_output=True; point
    prompts are padded by the model as when no box is given)."""

    def __init__(self, model: nn.Module, sam2: bool):
        super().__init__()
        self.model, self.sam2 = model, sam2

    def forward(
        self, input_points: torch.Tensor, input_labels: torch.Tensor, *embeddings: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        if self.sam2:
            out = self.model(
                image_embeddings=list(embeddings),
                input_points=input_points,
                input_labels=input_labels,
                multimask_output=True,
            )
            return out.iou_scores, out.pred_masks
        image_embeddings, positional = embeddings
        sparse, dense = self.model.prompt_encoder(
            input_points=input_points, input_labels=input_labels, input_boxes=None, input_masks=None
        )
        masks, iou = self.model.mask_decoder(
            image_embeddings=image_embeddings,
            image_positional_embeddings=positional,
            sparse_prompt_embeddings=sparse,
            dense_prompt_embeddings=dense,
            multimask_output=True,
        )[:2]
        return iou, masks


def _preprocessor(source: Path, out: Path, sam2: bool, size: int) -> str:
    """Copy the folder's preprocessor_config.json, or write the image processor's defaults for this model
    (SamImageProcessor: long side to S, padded; Sam2ImageProcessor: SxS); returns what was done."""
    if copy_if_present(source, out, ("preprocessor_config.json",)):
        return "copied preprocessor_config.json"
    config = {
        "image_processor_type": "Sam2ImageProcessorFast" if sam2 else "SamImageProcessor",
        "do_resize": True,
        "size": {"height": size, "width": size} if sam2 else {"longest_edge": size},
        "do_rescale": True,
        "rescale_factor": 1 / 255,
        "do_normalize": True,
        "image_mean": [m / 255 for m in SAM_PIXEL_MEAN],
        "image_std": [s / 255 for s in SAM_PIXEL_STD],
        "do_pad": not sam2,
    }
    (out / "preprocessor_config.json").write_text(json.dumps(config, indent=2) + "\n")
    return f"{source} has no preprocessor_config.json: wrote {config['image_processor_type']}'s defaults"


def export_hf_sam(source: Path, out: Path) -> tuple[Parity, list[str]]:
    """Export the SamModel / Sam2Model in `source` to `out`; returns (the parity check, notes)."""
    from liftgs.labeler.bundles import SamBundle

    model, model_type = load_hf(source, SAM_CLASSES)
    sam2 = model_type == "sam2"
    size = int(model.config.prompt_encoder_config.image_size)  # the input side S both models are built for
    out.mkdir(parents=True, exist_ok=True)
    layout = "hf-sam2" if sam2 else "hf-sam"
    encoder_name, decoder_name = SAM_LAYOUTS[layout]
    vision_names = [s.name for s in (HF_SAM2_ENCODER_OUTPUTS if sam2 else HF_SAM_ENCODER_OUTPUTS)]
    vision, decoder = SamVision(model, sam2).eval(), SamPromptDecoder(model, sam2).eval()
    _export_sam(vision, decoder, size, vision_names, out / encoder_name, out / decoder_name)
    notes = [_preprocessor(source, out, sam2, size)]
    notes += [f"copied {n}" for n in copy_if_present(source, out, ("config.json",))]
    note = f"liftgs-export sam --hf {source} ({SAM_CLASSES[model_type]})"
    (out / "bundle.json").write_text(json.dumps({"kind": "sam", "layout": layout, "note": note}, indent=2))
    return _parity(SamBundle(out), model, vision, layout, vision_names, size), notes


def _export_sam(
    vision: nn.Module, decoder: nn.Module, size: int, vision_names: list[str], encoder: Path, prompt: Path
) -> None:
    """The vision tower (pixel_values [B,3,size,size] -> vision_names) and the prompt decoder (points,
    labels and the vision outputs -> iou_scores, pred_masks), point batch and count dynamic."""
    pixels = torch.zeros(1, 3, size, size)
    with torch.no_grad():
        example = vision(pixels)
        export_onnx(
            vision,
            (pixels,),
            encoder,
            input_names=["pixel_values"],
            output_names=vision_names,
            dynamic_axes={"pixel_values": {0: "batch_size"}, **{n: {0: "batch_size"} for n in vision_names}},
        )
        points = torch.full((1, 2, 1, 2), size / 2.0)
        labels = torch.ones(1, 2, 1, dtype=torch.int64)
        prompt_axes = {1: "point_batch_size", 2: "nb_points_per_image"}
        export_onnx(
            decoder,
            (points, labels, *example),
            prompt,
            input_names=["input_points", "input_labels", *vision_names],
            output_names=["iou_scores", "pred_masks"],
            dynamic_axes={
                "input_points": prompt_axes,
                "input_labels": prompt_axes,
                "iou_scores": {1: "point_batch_size"},
                "pred_masks": {1: "point_batch_size"},
            },
        )


def _parity(
    bundle: Any, model: nn.Module, vision: nn.Module, layout: str, vision_names: list[str], size: int
) -> Parity:
    """The labeler's own path (preprocessing, both sessions, prompt batching) against the model."""
    sam2 = layout == "hf-sam2"
    encoder_name, decoder_name = SAM_LAYOUTS[layout]
    rgb = probe_image(min(size, 96))
    encoded = bundle.encode(rgb)
    h, w = rgb.shape[:2]
    pixels, (nh, nw) = bundle.pixels(rgb)
    prompts = probe_prompts(h, w)
    with torch.no_grad():
        reference = vision(torch.from_numpy(pixels))
        coords = torch.from_numpy(prompts * np.array([nw / w, nh / h], np.float32))[None, :, None, :]
        if sam2:
            truth = model(image_embeddings=list(reference), input_points=coords, multimask_output=True)
        else:
            truth = model(image_embeddings=reference[0], input_points=coords, multimask_output=True)
    low, iou = bundle.decode_points(encoded, prompts)
    ours = {SAM_EMBEDDINGS[layout]: encoded.embeddings, **encoded.extra}
    pairs = zip(vision_names, reference, strict=True)
    diffs = {f"{encoder_name}: {n}": max_abs(ours[n], r) for n, r in pairs}
    diffs[f"{decoder_name}: pred_masks"] = max_abs(low, truth.pred_masks[0])
    diffs[f"{decoder_name}: iou_scores"] = max_abs(iou, truth.iou_scores[0])
    return Parity(diffs, tolerance=1e-3)


__all__ = ["ExportError", "export_hf_sam"]
