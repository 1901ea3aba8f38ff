"""Stub CLIP: image and text towers that meet in one embedding per named colour, plus a tokenizer.json.

Image tower: un-normalises the crop, averages the colour of its non-black pixels (the labeler blanks the
background and pads with black), and soft-assigns it to the palette by chromaticity and brightness; the
embedding is that mixture of the palette's orthonormal directions. Text tower: each colour word's token maps
to its palette direction, each category word ("box", "table", ...) to a direction of its own orthogonal to
every colour, other tokens to nothing; the pooled output is the normalised sum (a fixed "no colour"
direction when a text names nothing), the per-token output is every token's vector. So colour words match
crops of that colour, while category words match no image at all: the stub image tower sees colour, not
shape, and only 3D labels can teach a model what a "box" is.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch import nn

from labeler.stubs import export_onnx
from labeler.synth.palette import COLOR_NAMES, color_table
from labeler.synth.room import CATEGORIES
from schemas.bundles import CLIP_MEAN, CLIP_STD

EMBED_DIM = 64
CONTEXT = 77
SPECIAL = ["<pad>", "<|startoftext|>", "<|endoftext|>", "<unk>"]
WORDS = [
    *COLOR_NAMES,
    *CATEGORIES.values(),
    "ball",
    "chair",
    "cabinet",
    "object",
    "thing",
    "the",
    "a",
    "an",
    "of",
    "left",
    "right",
    "near",
    "next",
    "to",
    "behind",
    "in",
    "front",
    "on",
    "under",
    "between",
    "big",
    "small",
    "large",
    "closest",
    "farthest",
    "and",
    "with",
    "that",
    "is",
    "it",
    "one",
    "at",
    "by",
    "wall",
    "middle",
    ".",
    ",",
]


def palette_directions(seed: int = 0) -> np.ndarray:
    """[K+1, F] orthonormal rows: one per palette colour, the last one for "no colour"."""
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.standard_normal((EMBED_DIM, len(COLOR_NAMES) + 1)))
    return q.T.astype(np.float32)


def chroma_bright(rgb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """rgb [...,3] in 0-1 -> (chromaticity 3 rgb / sum [...,3], brightness [...,1]): the stubs' colour cue."""
    total = rgb.sum(-1, keepdim=True)
    return 3.0 * rgb / (total + 0.01), total / 3.0


class StubClipImage(nn.Module):
    """[B,3,224,224] CLIP-normalised -> [B,F] embedding."""

    def __init__(self) -> None:
        super().__init__()
        dirs = torch.from_numpy(palette_directions())
        self.register_buffer("directions", dirs[:-1])
        albedo = torch.from_numpy(color_table())
        chroma, bright = chroma_bright(albedo)
        self.register_buffer("palette_chroma", chroma)
        self.register_buffer("palette_bright", bright[:, 0] * 0.8)  # typical shading
        self.register_buffer("mean", torch.tensor(CLIP_MEAN).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(CLIP_STD).view(1, 3, 1, 1))

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        rgb = (image * self.std + self.mean).clamp(0.0, 1.0).flatten(2)  # [B,3,P]
        valid = (rgb.sum(1, keepdim=True) > 0.08).float()  # [B,1,P]
        mean_rgb = (rgb * valid).sum(-1) / (valid.sum(-1) + 1e-6)  # [B,3]
        chroma, bright = chroma_bright(mean_rgb)
        d2 = ((chroma[:, None, :] - self.palette_chroma[None]) ** 2).sum(-1)
        d2 = d2 + 0.5 * (bright - self.palette_bright[None]) ** 2
        weights = torch.softmax(-d2 / 0.01, dim=-1)  # [B,K]
        return weights @ self.directions


def category_directions(seed: int = 1) -> np.ndarray:
    """[C, F] orthonormal rows, one per category name, orthogonal to every palette direction."""
    palette = palette_directions().astype(np.float64)
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((EMBED_DIM, len(CATEGORIES)))
    x -= palette.T @ (palette @ x)  # remove the palette's span
    q, _ = np.linalg.qr(x)
    return q.T.astype(np.float32)


class StubClipText(nn.Module):
    """[B,77] int64 token ids -> (pooled [B,F], per-token [B,77,F])."""

    def __init__(self, vocab: dict[str, int]) -> None:
        super().__init__()
        dirs = torch.from_numpy(palette_directions())
        table = torch.zeros(len(vocab), EMBED_DIM)
        for i, name in enumerate(COLOR_NAMES):
            table[vocab[name]] = dirs[i]
        for name, direction in zip(CATEGORIES.values(), category_directions(), strict=True):
            table[vocab[name]] = torch.from_numpy(direction)
        self.register_buffer("table", table)
        self.register_buffer("no_color", dirs[-1])

    def forward(self, text: torch.Tensor):
        tokens = self.table[text]  # [B,77,F]
        pooled = tokens.sum(1)
        pooled = pooled + 1e-3 * self.no_color
        return pooled, tokens


def tokenizer_json(
    vocab: dict[str, int],
    special: list[str] = SPECIAL,
    wrap: tuple[str, str] = ("<|startoftext|>", "<|endoftext|>"),
) -> dict:
    """A Hugging Face tokenizers WordLevel tokenizer: lowercase, whitespace/punctuation split, wrapped in
    the `wrap` start/end tokens (CLIP's by default), no padding (the bundle pads to the context length
    itself); `special` are its special tokens, "<unk>" among them."""
    return {
        "version": "1.0",
        "truncation": None,
        "padding": None,
        "added_tokens": [
            {
                "id": vocab[t],
                "content": t,
                "single_word": False,
                "lstrip": False,
                "rstrip": False,
                "normalized": False,
                "special": True,
            }
            for t in special
        ],
        "normalizer": {"type": "Lowercase"},
        "pre_tokenizer": {"type": "Whitespace"},
        "post_processor": {
            "type": "TemplateProcessing",
            "single": [
                {"SpecialToken": {"id": wrap[0], "type_id": 0}},
                {"Sequence": {"id": "A", "type_id": 0}},
                {"SpecialToken": {"id": wrap[1], "type_id": 0}},
            ],
            "pair": [{"Sequence": {"id": "A", "type_id": 0}}, {"Sequence": {"id": "B", "type_id": 1}}],
            "special_tokens": {t: {"id": t, "ids": [vocab[t]], "tokens": [t]} for t in wrap},
        },
        "decoder": None,
        "model": {"type": "WordLevel", "vocab": vocab, "unk_token": "<unk>"},
    }


def export_clip_stub(out_dir: Path) -> None:
    """Write image.onnx, text.onnx and tokenizer.json."""
    out_dir.mkdir(parents=True, exist_ok=True)
    vocab = {t: i for i, t in enumerate(SPECIAL + [w for w in dict.fromkeys(WORDS)])}
    (out_dir / "tokenizer.json").write_text(json.dumps(tokenizer_json(vocab), indent=1))
    export_onnx(
        StubClipImage(),
        (torch.zeros(2, 3, 224, 224),),
        out_dir / "image.onnx",
        input_names=["image"],
        output_names=["image_embeds"],
        dynamic_axes={"image": {0: "batch"}, "image_embeds": {0: "batch"}},
    )
    export_onnx(
        StubClipText(vocab),
        (torch.zeros(2, CONTEXT, dtype=torch.int64),),
        out_dir / "text.onnx",
        input_names=["text"],
        output_names=["text_embeds", "token_embeds"],
        dynamic_axes={"text": {0: "batch"}, "text_embeds": {0: "batch"}, "token_embeds": {0: "batch"}},
    )
