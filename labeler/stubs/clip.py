"""Stub CLIP: image and text towers that meet in one embedding per named colour and object category, plus a
tokenizer.json.

Image tower: un-normalises the crop and finds its non-black pixels (the labeler blanks the background and
pads with black). Colour: their mean colour, soft-assigned to the palette by chromaticity and brightness,
gives a mixture of the palette's orthonormal directions. Shape: five statistics of the silhouette (log
aspect ratio, fill of its box, mean width of its top, middle and bottom rows), scored against each object
category's Gaussian (SILHOUETTES), give a posterior over the nine object categories and a mixture of their
directions. The embedding is the sum of the two. Like real CLIP on object crops, the shape cue is right
more often than not and confuses what looks alike: about 65% top-1 on ground-truth crops of unseen basic
liftgs-synth rooms (seeds 300-311), 52% on unseen grounding-style rooms (seeds 100-111; box, cylinder, shelf
and sphere, bowl mix up; truncated and occluded crops are wrong more often). Room surfaces have no
silhouette of their own and get whatever category they look most like.

Text tower: each colour word's token maps to its palette direction, each category word ("box", "table",
...) and each relation word (RELATIONS: "closest", "farthest", "left", "right", "on", "under", ...) to a
direction of its own, orthogonal to every other; other tokens to nothing. The pooled output is a weighted
sum, normalised (a fixed "no colour" direction when a text names nothing): the words before the first
relation word (the target phrase) weigh 1, the relation word RELATION_WEIGHT, the words after it (the
anchor phrase) ANCHOR_WEIGHT, so word order matters ("the red box near the blue sphere" and "the blue
sphere near the red box" differ) as it does for a real text encoder. The per-token output is every token's
vector plus a sinusoidal position code in the directions no word uses, so it is ordered too. So "the red
box" is nearest crops that are red and look like a box, and "the box closest to ..." and "the box farthest
from ..." embed apart, which fine-tuning can learn from; the image tower has no relation directions (a
crop shows no relation), so relations are not learnt from pseudo-labels.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch import nn

from liftgs.labeler.stubs import export_onnx
from liftgs.labeler.synth.palette import COLOR_NAMES, color_table
from liftgs.labeler.synth.room import CATEGORIES
from liftgs.schemas.bundles import CLIP_MEAN, CLIP_STD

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
    "from",
    "top",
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


RELATIONS = (
    "closest",
    "farthest",
    "left",
    "right",
    "on",
    "under",
    "near",
    "behind",
    "front",
    "between",
    "next",
)
RELATION_WEIGHT, ANCHOR_WEIGHT = 0.7, 0.5  # pooled text: target phrase 1, relation word, anchor phrase
POSITION_SCALE = 0.3  # per-token output: the position code's norm beside a word's unit vector

# Object category -> (mean, std) of the silhouette statistics silhouette_stats returns: measured on the
# ground-truth instance crops (segment_crop, 10% margin, resized to 224) of 12 liftgs-synth rooms, 737 crops;
# stds floored at 0.1. A diagonal Gaussian per category with these classifies 70% of those crops right.
# scripts/measure_stub_silhouettes.py measures them again (the sphere's top and bottom widths land on the
# other side of a rounding half there: 0.60 / 0.61).
SILHOUETTES: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {
    "box": ((0.13, 0.73, 0.61, 0.84, 0.64), (0.51, 0.12, 0.21, 0.13, 0.21)),
    "table": ((-0.06, 0.41, 0.69, 0.39, 0.15), (0.30, 0.12, 0.13, 0.19, 0.15)),
    "cylinder": ((0.28, 0.75, 0.71, 0.81, 0.66), (0.43, 0.15, 0.18, 0.18, 0.19)),
    "sphere": ((-0.05, 0.76, 0.59, 0.91, 0.62), (0.25, 0.10, 0.10, 0.13, 0.16)),
    "chair": ((0.35, 0.46, 0.40, 0.58, 0.29), (0.39, 0.12, 0.20, 0.15, 0.22)),
    "lamp": ((0.94, 0.33, 0.43, 0.28, 0.34), (0.34, 0.11, 0.14, 0.18, 0.14)),
    # measured on grounding-style training seeds 0-23 (`--style grounding --seeds 0-23`, 762 crops); the
    # six rows above kept as calibrated on the basic rooms
    "shelf": ((0.51, 0.71, 0.7, 0.77, 0.61), (0.47, 0.12, 0.23, 0.14, 0.21)),
    "bottle": ((0.81, 0.66, 0.38, 0.78, 0.68), (0.27, 0.1, 0.1, 0.11, 0.14)),
    "bowl": ((-0.2, 0.8, 0.72, 0.95, 0.58), (0.11, 0.1, 0.1, 0.1, 0.1)),
}


def silhouette_stats(valid: torch.Tensor) -> torch.Tensor:
    """valid [B,S,S] bool silhouette -> [B,5]: log(height / width) of its box, its area / box area, and
    the mean row width of its top quarter, middle half and bottom quarter, each / box width. An empty
    silhouette gives finite values."""
    s = valid.shape[-1]
    idx = torch.arange(s, device=valid.device)
    rows, cols = valid.any(2), valid.any(1)  # [B,S]
    r0 = torch.where(rows, idx, s).amin(1)
    r1 = torch.where(rows, idx, -1).amax(1)
    c0 = torch.where(cols, idx, s).amin(1)
    c1 = torch.where(cols, idx, -1).amax(1)
    height = (r1 - r0 + 1).clamp(min=1).float()
    width = (c1 - c0 + 1).clamp(min=1).float()
    widths = valid.float().sum(2)  # [B,S] pixels per row
    area = widths.sum(1)
    offset = idx[None].float() - r0[:, None].float()  # row index within the box
    quarter = height[:, None] / 4

    def band(lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
        inside = ((offset >= lo) & (offset < hi)).float()
        return (widths * inside).sum(1) / inside.sum(1).clamp(min=1) / width

    top = band(torch.zeros_like(quarter), quarter.clamp(min=1))
    middle = band(quarter, 3 * quarter)
    bottom = band(3 * quarter, height[:, None])
    return torch.stack([torch.log(height / width), area / (height * width), top, middle, bottom], 1)


def palette_directions(seed: int = 0) -> np.ndarray:
    """[K+1, F] orthonormal rows: one per palette colour, the last one for "no colour"."""
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.standard_normal((EMBED_DIM, len(COLOR_NAMES) + 1)))
    return q.T.astype(np.float32)


def chroma_bright(rgb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """rgb [...,3] in 0-1 -> (chromaticity 3 rgb / sum [...,3], brightness [...,1]): the stubs' colour cue."""
    total = rgb.sum(-1, keepdim=True)
    return 3.0 * rgb / (total + 0.01), total / 3.0


class ColourShapeCues(nn.Module):
    """What both image stubs (this CLIP image tower, the stub captioner's encoder) see of a silhouette:
    (rgb [B,3,P] in 0-1, silhouette [B,S,S] bool, P = S*S) -> (palette probabilities [B,K], from the
    silhouette pixels' mean colour by chromaticity and brightness; category probabilities [B,C], the
    posterior of silhouette_stats under `table`'s diagonal Gaussians, in its order, equal priors)."""

    def __init__(self, table: dict[str, tuple[tuple[float, ...], tuple[float, ...]]]) -> None:
        super().__init__()
        chroma, bright = chroma_bright(torch.from_numpy(color_table()))
        self.register_buffer("palette_chroma", chroma)
        self.register_buffer("palette_bright", bright[:, 0] * 0.8)  # typical shading
        self.register_buffer("shape_mean", torch.tensor([m for m, _ in table.values()]))
        self.register_buffer("shape_std", torch.tensor([sd for _, sd in table.values()]))

    def forward(self, rgb: torch.Tensor, silhouette: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        valid = silhouette.flatten(1)[:, None].float()  # [B,1,P]
        mean_rgb = (rgb * valid).sum(-1) / (valid.sum(-1) + 1e-6)  # [B,3]
        chroma, bright = chroma_bright(mean_rgb)
        d2 = ((chroma[:, None, :] - self.palette_chroma[None]) ** 2).sum(-1)
        d2 = d2 + 0.5 * (bright - self.palette_bright[None]) ** 2
        z = (silhouette_stats(silhouette)[:, None] - self.shape_mean[None]) / self.shape_std[None]
        return torch.softmax(-d2 / 0.01, dim=-1), torch.softmax(-0.5 * (z**2).sum(-1), dim=-1)


class StubClipImage(nn.Module):
    """[B,3,224,224] CLIP-normalised -> [B,F] embedding."""

    def __init__(self) -> None:
        super().__init__()
        dirs = torch.from_numpy(palette_directions())
        self.register_buffer("directions", dirs[:-1])
        self.register_buffer("mean", torch.tensor(CLIP_MEAN).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(CLIP_STD).view(1, 3, 1, 1))
        names = list(CATEGORIES.values())
        self.register_buffer(
            "categories", torch.from_numpy(category_directions()[[names.index(c) for c in SILHOUETTES]])
        )
        self.cues = ColourShapeCues(SILHOUETTES)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        rgb = (image * self.std + self.mean).clamp(0.0, 1.0)  # [B,3,S,S]
        colour, shape = self.cues(rgb.flatten(2), rgb.sum(1) > 0.08)  # the silhouette: not black
        return colour @ self.directions + shape @ self.categories


BASE_CATEGORIES = 9  # the categories of the first stub (room surfaces + six objects): directions kept


def category_directions(seed: int = 1) -> np.ndarray:
    """[C, F] orthonormal rows, one per category name, orthogonal to every palette direction (the first
    BASE_CATEGORIES rows as the first stub drew them, the later categories' from a stream of their own)."""
    palette = palette_directions().astype(np.float64)
    first = np.random.default_rng(seed).standard_normal((EMBED_DIM, BASE_CATEGORIES))
    more = np.random.default_rng([seed, 1]).standard_normal((EMBED_DIM, len(CATEGORIES) - BASE_CATEGORIES))
    x = np.concatenate([first, more], axis=1)
    x -= palette.T @ (palette @ x)  # remove the palette's span
    q, _ = np.linalg.qr(x)
    return q.T.astype(np.float32)


def _word_span() -> np.ndarray:
    """[K+1+C, F] the palette's and the categories' directions, float64."""
    return np.concatenate([palette_directions(), category_directions()]).astype(np.float64)


def relation_directions(seed: int = 2) -> np.ndarray:
    """[R, F] orthonormal rows, one per RELATIONS word, orthogonal to every palette and category
    direction."""
    span = _word_span()
    x = np.random.default_rng(seed).standard_normal((EMBED_DIM, len(RELATIONS)))
    x -= span.T @ (span @ x)
    q, _ = np.linalg.qr(x)
    return q.T.astype(np.float32)


def position_codes(length: int = CONTEXT) -> np.ndarray:
    """[length, F] a sinusoidal code of each token position (norm POSITION_SCALE) in the directions no
    word's vector uses."""
    used = np.concatenate([_word_span(), relation_directions()])
    q, _ = np.linalg.qr(used.T, mode="complete")
    free = q[:, len(used) :].T  # [F - used, F] orthonormal complement
    pairs = len(free) // 2
    freq = 1.0 / (CONTEXT ** (np.arange(pairs) / pairs))
    angle = np.arange(length)[:, None] * freq[None]
    code = np.concatenate([np.sin(angle), np.cos(angle)], axis=1) / np.sqrt(pairs)  # unit rows
    return (POSITION_SCALE * code @ free[: 2 * pairs]).astype(np.float32)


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
        relation = torch.zeros(len(vocab))
        for name, direction in zip(RELATIONS, relation_directions(), strict=True):
            table[vocab[name]] = torch.from_numpy(direction)
            relation[vocab[name]] = 1.0
        self.register_buffer("table", table)
        self.register_buffer("relation", relation)
        self.register_buffer("positions", torch.from_numpy(position_codes()))
        self.register_buffer("no_color", dirs[-1])

    def forward(self, text: torch.Tensor):
        tokens = self.table[text]  # [B,77,F]
        is_relation = self.relation[text]  # [B,77] 1 at relation words
        after = (torch.cumsum(is_relation, dim=1) > 0).float()  # at or after the first relation word
        weight = 1.0 - after + RELATION_WEIGHT * is_relation + ANCHOR_WEIGHT * (after - is_relation)
        pooled = (tokens * weight[..., None]).sum(1)
        pooled = pooled + 1e-3 * self.no_color
        return pooled, tokens + self.positions[: text.shape[1]]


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
