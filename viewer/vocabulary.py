"""The words segments are compared with in the frame panel: the store's category names (a synthetic
scan's liftgs_gt.json or a --categories file, else ScanNet20's classes and room surfaces) and common
colour words, embedded once with the CLIP text tower."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from liftgs.schemas.categories import ROOM_SURFACES, SCANNET20, CategoryError, find_categories
from liftgs.schemas.reader import SceneReader
from liftgs.schemas.store import Store
from liftgs.schemas.text_tower import ClipTextTower
from liftgs.viewer.lift import nearest_words

COLOUR_WORDS = (
    "red", "orange", "yellow", "lime", "green", "teal", "cyan", "azure", "blue", "purple", "magenta",
    "pink", "brown", "black", "white", "gray",
)  # fmt: skip


@dataclass(frozen=True)
class Vocabulary:
    """words [W] and their text embeddings [W,F] float32 L2-normalised; kinds [W]: "category"/"colour"."""

    words: list[str]
    kinds: list[str]
    embeddings: np.ndarray


def category_words(store: Store, scenes: list[str], path: str | Path | None = None) -> list[str]:
    """Category names for the vocabulary (see the module docstring), without duplicates."""
    try:
        names = list(find_categories(store, scenes, path).values())
    except CategoryError:
        if path:
            raise
        names = [*SCANNET20.values(), *ROOM_SURFACES]
    return list(dict.fromkeys(names))


def build_vocabulary(clip: ClipTextTower, categories: list[str]) -> Vocabulary:
    """Embed category and colour words (pooled CLIP text embeddings, L2-normalised)."""
    words = [*categories, *COLOUR_WORDS]
    pooled, _ = clip.encode_texts(words)
    emb = pooled.astype(np.float32)
    emb /= np.maximum(np.linalg.norm(emb, axis=1, keepdims=True), 1e-12)
    kinds = ["category"] * len(categories) + ["colour"] * len(COLOUR_WORDS)
    return Vocabulary(words, kinds, emb)


def describe_segments(features: np.ndarray, vocabulary: Vocabulary) -> list[dict[str, tuple[str, float]]]:
    """features [S,F] -> per segment its nearest category word and nearest colour word with cosines."""
    out: list[dict[str, tuple[str, float]]] = [{} for _ in range(len(features))]
    for kind in ("category", "colour"):
        rows = [i for i, k in enumerate(vocabulary.kinds) if k == kind]
        best, cosine = nearest_words(features, vocabulary.embeddings[rows])
        for s, (j, c) in enumerate(zip(best, cosine, strict=True)):
            out[s][kind] = (vocabulary.words[rows[j]], float(c))
    return out


def caption_vocabulary(reader: SceneReader) -> list[tuple[str, int]]:
    """The scene's segment captions over every labeled frame, with how many segments carry each, most
    frequent first (ties by text); [] when its labels were not captioned (liftgs-label --captioner)."""
    if not reader.has_captions:
        return []
    counts = Counter(c for row in range(reader.num_frames) for c in reader.segments(row).captions or [] if c)
    return sorted(counts.items(), key=lambda item: (-item[1], item[0]))
