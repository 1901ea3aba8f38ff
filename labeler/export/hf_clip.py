"""`liftgs-export clip --hf DIR`: a Hugging Face `CLIPModel` or `SiglipModel` folder to a CLIP bundle in the
hubs' layout (schemas.clip_layouts.CLIP_LAYOUTS "hf-clip"): vision_model.onnx (pixel_values -> image_embeds),
text_model.onnx (input_ids, attention_mask -> text_embeds, last_hidden_state), the folder's tokenizer and
configs, and a bundle.json with the similarity and its learned scale (and SigLIP's bias)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch
from torch import nn

from liftgs.labeler.export.common import ExportError, Parity, copy_if_present, load_hf, max_abs, probe_image
from liftgs.labeler.stubs import export_onnx
from liftgs.schemas.clip_layouts import CLIP_LAYOUTS, SIGMOID_MODEL_TYPES, text_tower_inputs

CLIP_CLASSES = {"clip": "CLIPModel", "siglip": "SiglipModel"}  # Siglip2Model (NaFlex inputs): not yet
# the files a transformers tokenizer without tokenizer.json is built from (SentencePiece models, BPE vocab)
SLOW_TOKENIZER_FILES = (
    "spiece.model",
    "tokenizer.model",
    "sentencepiece.bpe.model",
    "vocab.json",
    "vocab.txt",
)
CONFIG_FILES = ("tokenizer.json", "tokenizer_config.json", "special_tokens_map.json", "config.json")
OPENAI_MEAN = (0.48145466, 0.4578275, 0.40821073)  # CLIPImageProcessor's and open_clip's defaults
OPENAI_STD = (0.26862954, 0.26130258, 0.27577711)


class VisionTower(nn.Module):
    """pixel_values [B,3,S,S] -> image_embeds [B,F] (the model's get_image_features, not normalised)."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        return self.model.get_image_features(pixel_values=pixel_values).pooler_output


class TextTower(nn.Module):
    """input_ids, attention_mask [B,T] int64 -> text_embeds [B,F] (get_text_features), last_hidden_state
    [B,T,H] (the text transformer's per-token output)."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, input_ids: torch.Tensor, attention_mask: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = self.model.get_text_features(input_ids=input_ids, attention_mask=attention_mask)
        return out.pooler_output, out.last_hidden_state


def image_processor_config(sigmoid: bool, size: int, mean=None, std=None) -> dict:  # type: ignore[no-untyped-def]
    """The preprocessor_config.json of transformers' image processor for these towers: SigLIP's SxS resize
    (mean = std = 0.5), or CLIP's shortest edge to S + centre crop (OpenAI's mean/std unless given)."""
    if sigmoid:
        config = {
            "image_processor_type": "SiglipImageProcessor",
            "size": {"height": size, "width": size},
            "image_mean": list(mean or [0.5, 0.5, 0.5]),
            "image_std": list(std or [0.5, 0.5, 0.5]),
        }
    else:
        config = {
            "image_processor_type": "CLIPImageProcessor",
            "size": {"shortest_edge": size},
            "crop_size": {"height": size, "width": size},
            "image_mean": list(mean or OPENAI_MEAN),
            "image_std": list(std or OPENAI_STD),
        }
    config.update({"do_rescale": True, "rescale_factor": 1 / 255, "do_normalize": True})
    return config


def _preprocessor(source: Path, out: Path, sigmoid: bool, size: int) -> str:
    """Copy the folder's preprocessor_config.json, or write the image processor's defaults."""
    if copy_if_present(source, out, ("preprocessor_config.json",)):
        return "copied preprocessor_config.json"
    config = image_processor_config(sigmoid, size)
    (out / "preprocessor_config.json").write_text(json.dumps(config, indent=2) + "\n")
    return f"{source} has no preprocessor_config.json: wrote {config['image_processor_type']}'s defaults"


def _tokenizer_json(source: Path, out: Path) -> str | None:
    """A source without tokenizer.json (SigLIP checkpoints ship SentencePiece's spiece.model): the
    tokenizer.json its transformers tokenizer converts to, written into `out`; None when the source has one.
    SigLIP's own text rules (lower case, no punctuation, the end token) are not in the converted file:
    the text tower applies them from tokenizer_config.json's tokenizer_class
    (schemas.clip_layouts.TEXT_RULES)."""
    if (source / "tokenizer.json").is_file():
        return None
    if not any((source / name).is_file() for name in SLOW_TOKENIZER_FILES):
        raise ExportError(
            f"{source}: no tokenizer files (tokenizer.json, or one of {', '.join(SLOW_TOKENIZER_FILES)}); "
            "save the tokenizer beside it: AutoTokenizer.from_pretrained(...).save_pretrained(DIR)"
        )
    from transformers import AutoTokenizer
    from transformers.convert_slow_tokenizer import SpmConverter

    try:
        tokenizer = AutoTokenizer.from_pretrained(str(source), local_files_only=True)
    except Exception as exc:  # no tokenizer files, or sentencepiece / protobuf missing
        raise ExportError(
            f"{source}: no tokenizer.json, and transformers cannot open the folder's tokenizer to convert "
            f"one ({type(exc).__name__}: {exc}); SigLIP's spiece.model needs `pip install sentencepiece "
            f"protobuf`"
        ) from None
    backend = getattr(tokenizer, "backend_tokenizer", None)
    converted = backend if backend is not None else SpmConverter(tokenizer).converted()
    converted.save(str(out / "tokenizer.json"))
    return f"{source} has no tokenizer.json: wrote the one its {type(tokenizer).__name__} converts to"


def export_hf_clip(source: Path, out: Path) -> tuple[Parity, list[str]]:
    """Export the CLIPModel / SiglipModel in `source` to `out`; returns (the parity check, notes)."""
    model, model_type = load_hf(source, CLIP_CLASSES)
    sigmoid = model_type in SIGMOID_MODEL_TYPES
    out.mkdir(parents=True, exist_ok=True)
    notes = [_preprocessor(source, out, sigmoid, int(model.config.vision_config.image_size))]
    notes += [f"copied {n}" for n in copy_if_present(source, out, CONFIG_FILES)]
    converted = _tokenizer_json(source, out)
    notes += [converted] if converted else []
    note = f"liftgs-export clip --hf {source} ({CLIP_CLASSES[model_type]})"
    return export_clip_towers(model, sigmoid, out, note, notes, source)


def export_clip_towers(
    model: nn.Module, sigmoid: bool, out: Path, note: str, notes: list[str], tokenizer_source: Path | None
) -> tuple[Parity, list[str]]:
    """Write a transformers CLIPModel / SiglipModel's two towers into `out` (which already holds the
    tokenizer and configs), then the bundle.json; returns (the parity check of liftgs' own runtimes on the
    written bundle against the torch model fed by transformers' own tokenizer of `tokenizer_source`, or by
    liftgs' ids when None: an open_clip checkpoint, whose tokenizer is not transformers', notes)."""
    vision, text = VisionTower(model).eval(), TextTower(model).eval()
    _export_towers(model, vision, text, out)
    with torch.no_grad():
        scale = float(model.logit_scale.exp())
        bias = float(model.logit_bias) if sigmoid else 0.0
    spec = {
        "kind": "clip",
        "layout": "hf-clip",
        "similarity": "sigmoid" if sigmoid else "softmax",
        "logit_scale": scale,
        "logit_bias": bias,
        "note": note,
    }
    (out / "bundle.json").write_text(json.dumps(spec, indent=2) + "\n")
    notes.append(
        f"similarity {spec['similarity']}, logit_scale {scale:.4g}"
        + (f", bias {bias:.4g}" if sigmoid else "")
    )
    size = int(model.config.vision_config.image_size)
    context = int(model.config.text_config.max_position_embeddings)
    parity = _tower_parity(vision, text, out, size, context, (scale, bias, sigmoid), tokenizer_source, notes)
    return parity, notes


def _export_towers(model: nn.Module, vision: nn.Module, text: nn.Module, out: Path) -> None:
    """The image tower (pixel_values -> image_embeds) and the text tower (input_ids, attention_mask ->
    text_embeds, last_hidden_state) as the hf-clip layout's two files, batch and length dynamic."""
    size = int(model.config.vision_config.image_size)
    context = int(model.config.text_config.max_position_embeddings)
    image_name, text_name = CLIP_LAYOUTS["hf-clip"]
    with torch.no_grad():
        batch = {0: "batch_size"}
        export_onnx(
            vision,
            (torch.zeros(1, 3, size, size),),
            out / image_name,
            input_names=["pixel_values"],
            output_names=["image_embeds"],
            dynamic_axes={"pixel_values": batch, "image_embeds": batch},
        )
        ids = torch.ones(2, context, dtype=torch.int64)
        axes = {0: "batch_size", 1: "sequence_length"}
        export_onnx(
            text,
            (ids, torch.ones_like(ids)),
            out / text_name,
            input_names=["input_ids", "attention_mask"],
            output_names=["text_embeds", "last_hidden_state"],
            dynamic_axes={
                "input_ids": axes,
                "attention_mask": axes,
                "text_embeds": batch,
                "last_hidden_state": axes,
            },
        )


def _tower_parity(
    vision: nn.Module,
    text: nn.Module,
    out: Path,
    size: int,
    context: int,
    similarity: tuple[float, float, bool],
    tokenizer_source: Path | None,
    notes: list[str],
) -> Parity:
    """The labeler's image tower and the trainer's text tower on the written bundle against the torch
    towers; similarity (logit scale, bias, sigmoid)."""
    from liftgs.labeler.bundles import ClipImageTower
    from liftgs.schemas.text_tower import ClipTextTower

    scale, bias, sigmoid = similarity
    image_name, text_name = CLIP_LAYOUTS["hf-clip"]
    image_tower, text_tower = ClipImageTower(out), ClipTextTower(out)
    crops = [probe_image(size // 2, seed) for seed in range(3)]
    crops = [c[:, : c.shape[0]] for c in crops]  # square crops, as the labeler sends
    pixels = image_tower.preprocess(crops)
    texts = ["a red chair", "The lamp, next to the BED!", "a very long description " * 12]
    ours_image = image_tower.encode_images(pixels)
    ours_text, tokens = text_tower.encode_texts(texts)
    # the torch model is fed transformers' own ids for the texts (not liftgs'), with liftgs' mask rule
    # (schemas.bundles.text_tower_inputs: SigLIP was trained without a padding mask)
    ours_ids, lengths = text_tower.tokenize(texts)
    reference_ids = ours_ids
    open_clip_diff = None
    if tokenizer_source is not None:
        reference_ids = transformers_ids(tokenizer_source, texts, context)
    else:
        open_clip_diff = open_clip_id_difference(ours_ids, lengths, texts, context, notes)
    feed = {
        k: torch.from_numpy(v) for k, v in text_tower_inputs(text_tower.spec, reference_ids, lengths).items()
    }
    with torch.no_grad():
        ref_image = nn.functional.normalize(vision(torch.from_numpy(pixels)), dim=-1)
        ref_text, ref_tokens = text(feed["input_ids"], feed["attention_mask"])
        ref_text = nn.functional.normalize(ref_text, dim=-1)
        logits = ref_image @ ref_text.T * scale + bias
        ref_prob = torch.sigmoid(logits) if sigmoid else logits.softmax(-1)
    diffs = {
        f"{image_name}: image_embeds": max_abs(ours_image, ref_image),
        f"{text_name}: text_embeds": max_abs(ours_text, ref_text),
        "similarity": max_abs(text_tower.similarity(ours_image, ours_text), ref_prob),
    }
    if tokenizer_source is not None:
        diffs["tokenizer: input_ids vs transformers' own"] = float(np.abs(ours_ids - reference_ids).max())
    if open_clip_diff is not None:
        diffs["tokenizer: input_ids vs open_clip's own"] = open_clip_diff
    if tokens is not None:
        diffs[f"{text_name}: last_hidden_state"] = max_abs(tokens, ref_tokens)
    else:
        notes.append("last_hidden_state is not as wide as the embeddings: the bundle has no per-token output")
    if not math.isfinite(max(diffs.values())):
        raise ExportError(f"{out}: the export produced non-finite values")
    return Parity(diffs, tolerance=1e-3)


def open_clip_id_difference(
    ours: np.ndarray, lengths: np.ndarray, texts: list[str], context: int, notes: list[str]
) -> float | None:
    """The largest id difference between liftgs' ids ours [B, context] (each text's first lengths[b] ids,
    end token included) and open_clip's own tokenizer (open_clip.tokenize) on the same texts; a text
    whose open_clip ids are longer or shorter counts as 1e9. open_clip pads with 0 and CLIP's tokenizer
    with its end token, so only the ids before the padding are compared (the mask hides the rest). None,
    with a note, where open_clip does not import (it imports torchvision, whose build must match torch)."""
    try:
        import open_clip
    except Exception as exc:  # not installed, or a torchvision of another torch build (RuntimeError)
        notes.append(f"tokenizer ids not compared with open_clip's: open_clip does not import here ({exc})")
        return None
    reference = np.asarray(open_clip.tokenize(texts, context_length=context))
    worst = 0.0
    for row, n, ref in zip(ours, lengths, reference, strict=True):
        real = int(np.flatnonzero(ref)[-1]) + 1 if ref.any() else 0  # the end token is never 0
        if real != int(n):
            return 1e9
        worst = max(worst, float(np.abs(row[:n].astype(np.int64) - ref[:n].astype(np.int64)).max(initial=0)))
    return worst


def transformers_ids(folder: Path, texts: list[str], context: int) -> np.ndarray:
    """[B, context] int64: the ids transformers' own tokenizer of the checkpoint `folder` (AutoTokenizer)
    gives `texts`, padded and truncated as CLIP / SigLIP are used (padding="max_length", truncation=True)."""
    from transformers import AutoTokenizer

    tokenizer = AutoTokenizer.from_pretrained(str(folder), local_files_only=True)
    encoded = tokenizer(texts, padding="max_length", max_length=context, truncation=True, return_tensors="np")
    return encoded["input_ids"].astype(np.int64)
