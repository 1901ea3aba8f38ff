"""Stub captioner in Hugging Face's image-to-text ONNX layout (encoder_model.onnx, decoder_model.onnx,
decoder_with_past_model.onnx with past_key_values.* / present.*, config.json, generation_config.json,
preprocessor_config.json, tokenizer.json), answering "a <colour> <category>" for the highlighted segment.

Encoder: [B,3,64,64] pixel_values (mean 0.5, std 0.5) -> [B,1,K+C] palette scores, then category scores.
It reads the inner half of the prompt image (the segment's box, see labeler.captioner.prompt) and keeps
the pixels every channel of which is at least the highlight's share of white (what blending toward white
leaves). Colour: it undoes the blend and soft-assigns their mean chromaticity to the palette, as the stub
CLIP image tower does with a crop. Category: the same five silhouette statistics as the stub CLIP's
(labeler.stubs.clip.silhouette_stats) of those pixels, scored against per-category Gaussians measured on
this encoder's own 32-pixel silhouettes (CAPTION_SILHOUETTES); like the stub CLIP, right most of the
time, not always. Decoder: a real step-by-step decoder over its own vocabulary: after the start token
"a", then the best-scoring colour, then the best-scoring category, then the end token; its cache is one
entry per decoded token (`past_key_values.0.decoder.*`) and the encoder scores
(`past_key_values.0.encoder.*`), so the with-past graph knows its position from the cache alone, as real
exports do."""

from __future__ import annotations

import json
from pathlib import Path

import torch
from torch import nn

from liftgs.labeler.stubs import export_onnx
from liftgs.labeler.stubs.clip import ColourShapeCues, tokenizer_json
from liftgs.labeler.synth.palette import COLOR_NAMES
from liftgs.labeler.synth.room import OBJECT_CATEGORIES
from liftgs.schemas.captions import HF_DECODER, HF_DECODER_WITH_PAST, HF_ENCODER, CaptionConfig

SIDE = 64
SPECIAL = ["<pad>", "<s>", "</s>", "<unk>"]
WORDS = ["a", *COLOR_NAMES, *OBJECT_CATEGORIES]
VOCAB = {t: i for i, t in enumerate(SPECIAL + WORDS)}
PAD, START, END = VOCAB["<pad>"], VOCAB["<s>"], VOCAB["</s>"]


# Object category -> (mean, std) of silhouette_stats of the highlighted pixels in the encoder's inner half
# (32 px), on ground-truth instances of 12 liftgs-synth rooms (prompt_image with the default CaptionConfig),
# stds floored at 0.1: 737 instances, 57% top-1 on them and 56% on 238 of rooms 300-302 (the stub CLIP's
# 224-pixel crops give 70%); `scripts/measure_stub_silhouettes.py --captioner` measures them again.
CAPTION_SILHOUETTES: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {
    "box": ((0.12, 0.74, 0.65, 0.83, 0.64), (0.49, 0.14, 0.22, 0.15, 0.22)),
    "table": ((-0.06, 0.42, 0.72, 0.38, 0.15), (0.25, 0.12, 0.19, 0.2, 0.15)),
    "cylinder": ((0.18, 0.72, 0.69, 0.77, 0.63), (0.38, 0.17, 0.19, 0.21, 0.21)),
    "sphere": ((-0.04, 0.77, 0.64, 0.91, 0.63), (0.23, 0.11, 0.1, 0.15, 0.17)),
    "chair": ((0.22, 0.48, 0.53, 0.56, 0.27), (0.36, 0.15, 0.25, 0.17, 0.24)),
    "lamp": ((0.48, 0.34, 0.48, 0.32, 0.24), (0.41, 0.14, 0.18, 0.2, 0.16)),
}


def highlighted(pixel_values: torch.Tensor, alpha: float) -> tuple[torch.Tensor, torch.Tensor]:
    """[B,3,SIDE,SIDE] pixel_values -> (the inner half's pixels with the highlight undone [B,3,P], which of
    them are highlighted [B,SIDE/2,SIDE/2] bool)."""
    rgb = (pixel_values * 0.5 + 0.5).clamp(0.0, 1.0)
    lo, hi = SIDE // 4, SIDE - SIDE // 4
    inner = rgb[:, :, lo:hi, lo:hi]
    lit = inner.min(1).values >= alpha - 0.02
    return ((inner.flatten(2) - alpha) / (1 - alpha)).clamp(0.0, 1.0), lit


class StubCaptionEncoder(nn.Module):
    """[B,3,SIDE,SIDE] pixel_values -> last_hidden_state [B,1,K+C]: palette probabilities, then category
    probabilities."""

    def __init__(self, alpha: float) -> None:
        super().__init__()
        self.cues = ColourShapeCues({c: CAPTION_SILHOUETTES[c] for c in OBJECT_CATEGORIES})
        self.alpha = alpha

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        original, lit = highlighted(pixel_values, self.alpha)
        colour, shape = self.cues(original, lit)
        return torch.cat([colour, shape], -1)[:, None, :]


class StubCaptionDecoder(nn.Module):
    """(input_ids [B,S], encoder scores [B,1,K+C], past length [B]) -> (logits [B,S,V], this step's cache
    entries [B,1,S,1])."""

    def __init__(self) -> None:
        super().__init__()
        steps = torch.full((4, len(VOCAB)), -10.0)
        steps[0, VOCAB["a"]] = 10.0
        steps[3, END] = 10.0
        self.register_buffer("steps", steps)
        words = torch.zeros(2, len(COLOR_NAMES) + len(OBJECT_CATEGORIES), len(VOCAB))  # step 1, step 2
        for k, name in enumerate(COLOR_NAMES):
            words[0, k, VOCAB[name]] = 20.0
        for c, name in enumerate(OBJECT_CATEGORIES):
            words[1, len(COLOR_NAMES) + c, VOCAB[name]] = 20.0
        self.register_buffer("words", words)

    def forward(self, input_ids: torch.Tensor, scores: torch.Tensor, past: torch.Tensor):
        ones = torch.ones_like(input_ids, dtype=torch.float32)
        position = torch.cumsum(ones, 1) - 1 + past[:, None]  # [B,S]
        index = position.clamp(0, 3).long()
        colour = (position == 1).float()[..., None] * (scores @ self.words[0])
        category = (position == 2).float()[..., None] * (scores @ self.words[1])
        return self.steps[index] + colour + category, ones[:, None, :, None]


class FirstStep(nn.Module):
    def __init__(self, decoder: StubCaptionDecoder) -> None:
        super().__init__()
        self.decoder = decoder

    def forward(self, input_ids: torch.Tensor, encoder_hidden_states: torch.Tensor):
        past = input_ids[:, 0].float() * 0.0
        logits, step = self.decoder(input_ids, encoder_hidden_states, past)
        kv = encoder_hidden_states[:, None]  # [B,1,1,K]
        return logits, step, step, kv, kv


class LaterStep(nn.Module):
    def __init__(self, decoder: StubCaptionDecoder) -> None:
        super().__init__()
        self.decoder = decoder

    def forward(self, input_ids, past_key, past_value, encoder_key, encoder_value):
        logits, step = self.decoder(input_ids, encoder_key[:, 0], past_key.sum((1, 2, 3)))
        return logits, torch.cat([past_key, step], 2), torch.cat([past_value, step], 2)


def export_captioner_stub(out_dir: Path, config: CaptionConfig | None = None) -> None:
    """Write the stub captioner bundle into out_dir (its encoder undoes `config`'s highlight)."""
    config = config or CaptionConfig()
    out_dir.mkdir(parents=True, exist_ok=True)
    decoder = StubCaptionDecoder()
    b, k = 2, len(COLOR_NAMES) + len(OBJECT_CATEGORIES)
    export_onnx(
        StubCaptionEncoder(config.highlight_alpha),
        (torch.zeros(b, 3, SIDE, SIDE),),
        out_dir / HF_ENCODER,
        input_names=["pixel_values"],
        output_names=["last_hidden_state"],
        dynamic_axes={"pixel_values": {0: "batch_size"}, "last_hidden_state": {0: "batch_size"}},
    )
    _export_decoder(decoder, b, k, out_dir)
    _write_configs(out_dir)


def _export_decoder(decoder: StubCaptionDecoder, b: int, k: int, out_dir: Path) -> None:
    """optimum's decoder pair: the first step (input ids + encoder states) and the later steps (one id +
    the past keys and values), batch and sequence lengths dynamic."""
    kv = ["decoder.key", "decoder.value", "encoder.key", "encoder.value"]
    seq = {"decoder": "past_decoder_sequence_length", "encoder": "encoder_sequence_length"}
    ids = torch.full((b, 1), START)
    export_onnx(
        FirstStep(decoder),
        (ids, torch.zeros(b, 1, k)),
        out_dir / HF_DECODER,
        input_names=["input_ids", "encoder_hidden_states"],
        output_names=["logits", *[f"present.0.{n}" for n in kv]],
        dynamic_axes={
            "input_ids": {0: "batch_size", 1: "decoder_sequence_length"},
            "encoder_hidden_states": {0: "batch_size"},
            "logits": {0: "batch_size", 1: "decoder_sequence_length"},
            **{f"present.0.{n}": {0: "batch_size", 2: seq[n.split(".")[0]]} for n in kv},
        },
    )
    past = torch.ones(b, 1, 1, 1)
    export_onnx(
        LaterStep(decoder),
        (ids, past, past, torch.zeros(b, 1, 1, k), torch.zeros(b, 1, 1, k)),
        out_dir / HF_DECODER_WITH_PAST,
        input_names=["input_ids", *[f"past_key_values.0.{n}" for n in kv]],
        output_names=["logits", "present.0.decoder.key", "present.0.decoder.value"],
        dynamic_axes={
            "input_ids": {0: "batch_size"},
            "logits": {0: "batch_size"},
            **{f"past_key_values.0.{n}": {0: "batch_size", 2: seq[n.split(".")[0]]} for n in kv},
            "present.0.decoder.key": {0: "batch_size", 2: "decoder_sequence_length"},
            "present.0.decoder.value": {0: "batch_size", 2: "decoder_sequence_length"},
        },
    )


def _write_configs(out_dir: Path) -> None:
    """tokenizer.json and the Hugging Face configs (model, generation, preprocessor) of the stub."""
    tokenizer = tokenizer_json(VOCAB, SPECIAL, ("<s>", "</s>"))
    (out_dir / "tokenizer.json").write_text(json.dumps(tokenizer, indent=1))
    decoder_config = {"model_type": "liftgs-stub", "num_attention_heads": 1, "vocab_size": len(VOCAB)}
    tokens = {"decoder_start_token_id": START, "eos_token_id": END, "pad_token_id": PAD}
    files = {
        "config.json": {"model_type": "vision-encoder-decoder", "decoder": decoder_config, **tokens},
        "generation_config.json": {**tokens, "max_length": 8},
        "preprocessor_config.json": {
            "do_resize": True,
            "size": {"height": SIDE, "width": SIDE},
            "do_rescale": True,
            "rescale_factor": 1 / 255,
            "do_normalize": True,
            "image_mean": [0.5, 0.5, 0.5],
            "image_std": [0.5, 0.5, 0.5],
        },
    }
    for name, data in files.items():
        (out_dir / name).write_text(json.dumps(data, indent=2) + "\n")
