"""Stub captioner in Hugging Face's image-to-text ONNX layout (encoder_model.onnx, decoder_model.onnx,
decoder_with_past_model.onnx with past_key_values.* / present.*, config.json, generation_config.json,
preprocessor_config.json, tokenizer.json), answering "a <colour> object" for the highlighted segment.

Encoder: [B,3,64,64] pixel_values (mean 0.5, std 0.5) -> [B,1,K] palette scores. It reads the inner half
of the prompt image (the segment's box, see labeler.captioner.prompt), keeps the pixels every channel of
which is at least the highlight's share of white (what blending toward white leaves), undoes the blend,
and soft-assigns their mean chromaticity to the palette, as the stub CLIP image tower does with a crop.
Decoder: a real step-by-step decoder over its own vocabulary: after the start token "a", then the
best-scoring colour, then "object", then the end token; its cache is one entry per decoded token
(`past_key_values.0.decoder.*`) and the encoder scores (`past_key_values.0.encoder.*`), so the
with-past graph knows its position from the cache alone, as real exports do."""

from __future__ import annotations

import json
from pathlib import Path

import torch
from torch import nn

from labeler.stubs import export_onnx
from labeler.stubs.clip import chroma_bright, tokenizer_json
from labeler.synth.palette import COLOR_NAMES, color_table
from schemas.captions import HF_DECODER, HF_DECODER_WITH_PAST, HF_ENCODER, CaptionConfig

SIDE = 64
SPECIAL = ["<pad>", "<s>", "</s>", "<unk>"]
WORDS = ["a", "object", *COLOR_NAMES]
VOCAB = {t: i for i, t in enumerate(SPECIAL + WORDS)}
PAD, START, END = VOCAB["<pad>"], VOCAB["<s>"], VOCAB["</s>"]


class StubCaptionEncoder(nn.Module):
    """[B,3,SIDE,SIDE] pixel_values -> last_hidden_state [B,1,K] palette probabilities."""

    def __init__(self, alpha: float) -> None:
        super().__init__()
        chroma, bright = chroma_bright(torch.from_numpy(color_table()))
        self.register_buffer("palette_chroma", chroma)
        self.register_buffer("palette_bright", bright[:, 0] * 0.8)
        self.alpha = alpha

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        rgb = (pixel_values * 0.5 + 0.5).clamp(0.0, 1.0)
        lo, hi = SIDE // 4, SIDE - SIDE // 4
        inner = rgb[:, :, lo:hi, lo:hi].flatten(2)  # [B,3,P]
        lit = (inner.min(1, keepdim=True).values >= self.alpha - 0.02).float()  # [B,1,P]
        original = ((inner - self.alpha) / (1 - self.alpha)).clamp(0.0, 1.0)
        mean_rgb = (original * lit).sum(-1) / (lit.sum(-1) + 1e-6)  # [B,3]
        chroma, bright = chroma_bright(mean_rgb)
        d2 = ((chroma[:, None, :] - self.palette_chroma[None]) ** 2).sum(-1)
        d2 = d2 + 0.5 * (bright - self.palette_bright[None]) ** 2
        return torch.softmax(-d2 / 0.01, dim=-1)[:, None, :]


class StubCaptionDecoder(nn.Module):
    """(input_ids [B,S], encoder scores [B,1,K], past length [B]) -> (logits [B,S,V], this step's cache
    entries [B,1,S,1])."""

    def __init__(self) -> None:
        super().__init__()
        steps = torch.full((4, len(VOCAB)), -10.0)
        steps[0, VOCAB["a"]] = 10.0
        steps[2, VOCAB["object"]] = 10.0
        steps[3, END] = 10.0
        self.register_buffer("steps", steps)
        colour = torch.zeros(len(COLOR_NAMES), len(VOCAB))
        for k, name in enumerate(COLOR_NAMES):
            colour[k, VOCAB[name]] = 20.0
        self.register_buffer("colour", colour)

    def forward(self, input_ids: torch.Tensor, scores: torch.Tensor, past: torch.Tensor):
        ones = torch.ones_like(input_ids, dtype=torch.float32)
        position = torch.cumsum(ones, 1) - 1 + past[:, None]  # [B,S]
        index = position.clamp(0, 3).long()
        logits = self.steps[index] + (position == 1).float()[..., None] * (scores @ self.colour)
        return logits, ones[:, None, :, None]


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
    b, k = 2, len(COLOR_NAMES)
    export_onnx(
        StubCaptionEncoder(config.highlight_alpha),
        (torch.zeros(b, 3, SIDE, SIDE),),
        out_dir / HF_ENCODER,
        input_names=["pixel_values"],
        output_names=["last_hidden_state"],
        dynamic_axes={"pixel_values": {0: "batch_size"}, "last_hidden_state": {0: "batch_size"}},
    )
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
