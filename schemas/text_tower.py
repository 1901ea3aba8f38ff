"""The CLIP text tower of a bundle (tokenizer + text session): what the trainer, queries and evaluation
need of CLIP, and what the labeler embeds captions with. Opened as the image tower is
(`schemas.clip_layouts.open_clip_tower`, on `schemas.onnx_runtime`, which loads onnxruntime on first use:
importing schemas loads no runtime); the bundle contract it validates against is `schemas.bundles`."""

from __future__ import annotations

import re
import string
from pathlib import Path

import numpy as np

from liftgs.schemas.bundles import BundleError
from liftgs.schemas.clip_layouts import open_clip_tower, text_similarity, text_tower_inputs


class ClipTextTower:
    """Tokenizer and text session of the CLIP bundle in `folder`, validated at open (CPU)."""

    def __init__(self, folder: str | Path, threads: int = 0):
        from tokenizers import Tokenizer  # imported here: importing schemas loads neither runtime

        self.folder = Path(folder)
        tower = open_clip_tower(self.folder, "text", threads=threads)
        self.spec, self.inferred, stated = tower.spec, tower.inferred, tower.stated
        self.text_path, self.tokenizer_path = tower.path, self.folder / self.spec.tokenizer
        tokens = next((o for o in tower.outputs if o.name == self.spec.token_output), None)
        if tokens is not None and tokens.shape[-1] != self.spec.embed_dim and "token_output" not in stated:
            # a Hugging Face tower's last_hidden_state is narrower or wider than its projection: no tokens
            self.spec.token_output = ""
        text_inputs = [self.spec.text_input] + (
            [self.spec.text_mask_input] if self.spec.text_mask_input else []
        )
        text_outputs = [self.spec.text_output] + ([self.spec.token_output] if self.spec.token_output else [])
        tower.keep_only(text_inputs, text_outputs, "cpu", threads)  # one model.onnx: the text subgraph
        self.session = tower.session
        if not self.tokenizer_path.is_file():
            raise BundleError(f"{self.tokenizer_path}: tokenizer.json is missing")
        try:
            self.tokenizer = Tokenizer.from_file(str(self.tokenizer_path))
        except Exception as exc:
            raise BundleError(f"{self.tokenizer_path}: not a Hugging Face tokenizer.json: {exc}") from None
        self.tokenizer.no_padding()
        self.tokenizer.no_truncation()
        self.spec.pad_id = self._token_id("pad", stated, self.spec.pad_id)
        self.spec.eos_id = self._token_id("eos", stated, self.spec.eos_id)
        if self.spec.text_rules == "siglip" and self.spec.eos_id < 0:
            raise BundleError(
                f"{self.folder}: SigLIP's tokenizer appends its end token, but no eos_token is named "
                f"(tokenizer_config.json, special_tokens_map.json or bundle.json)"
            )

    def _token_id(self, kind: str, stated: set[str], default: int) -> int:
        """The id of spec.<kind>_token in tokenizer.json (any model type: BPE and WordPiece vocabularies
        are dicts, Unigram's a list, special tokens may live in added_tokens only); bundle.json's
        <kind>_id wins. A named token the vocabulary lacks is a BundleError."""
        if f"{kind}_id" in stated:
            return int(getattr(self.spec, f"{kind}_id"))
        token = getattr(self.spec, f"{kind}_token")
        if not token:
            return default
        found = self.tokenizer.token_to_id(token)
        if found is None:
            raise BundleError(
                f"{self.tokenizer_path}: the {kind} token {token!r} (named by the folder's tokenizer "
                f"configs) is not in the vocabulary"
            )
        return int(found)

    def prepare(self, text: str) -> str:
        """A text as the tokenizer class reads it before tokenizer.json (schemas.clip_layouts.TEXT_RULES):
        SigLIP's canonical form, or the text itself."""
        if self.spec.text_rules != "siglip":
            return text
        text = text.lower().translate(str.maketrans("", "", string.punctuation))
        return re.sub(r"\s+", " ", text).strip()

    @property
    def has_tokens(self) -> bool:
        return bool(self.spec.token_output)

    def tokenize(self, texts: list[str]) -> tuple[np.ndarray, np.ndarray]:
        """(ids [B, context_length] int64, truncated keeping the end token and padded with pad_id; real
        tokens per text [B] int64: CLIP pads with its end token, so padding is not told apart by id).
        Equal to the model's own transformers tokenizer with padding="max_length", truncation=True."""
        n = self.spec.context_length
        ids = np.full((len(texts), n), self.spec.pad_id, dtype=np.int64)
        lengths = np.zeros(len(texts), np.int64)
        for i, enc in enumerate(self.tokenizer.encode_batch([self.prepare(t) for t in texts])):
            row = enc.ids
            if self.spec.text_rules == "siglip" and (not row or row[-1] != self.spec.eos_id):
                row = [*row, self.spec.eos_id]  # SiglipTokenizer's _add_eos_if_not_present
            if len(row) > n:
                row = [*row[: n - 1], row[-1]]
            ids[i, : len(row)] = row
            lengths[i] = len(row)
        return ids, lengths

    def feed(self, texts: list[str]) -> dict[str, np.ndarray]:
        """The text session's inputs for `texts`: ids [B,context] int64 (+ the attention mask [B,context]
        when the tower takes one, schemas.bundles.text_tower_inputs)."""
        return text_tower_inputs(self.spec, *self.tokenize(texts))

    def encode_texts(self, texts: list[str]) -> tuple[np.ndarray, np.ndarray | None]:
        """(pooled [B,F] float32 L2-normalised, per-token [B,context,F] float32 or None when the export has
        none)."""
        names = [self.spec.text_output] + ([self.spec.token_output] if self.spec.token_output else [])
        outs = self.session.run(names, self.feed(texts))
        pooled = outs[0].astype(np.float32)
        pooled = pooled / np.maximum(np.linalg.norm(pooled, axis=-1, keepdims=True), 1e-12)
        return pooled, (outs[1] if len(outs) > 1 else None)

    def similarity(self, image: np.ndarray, text: np.ndarray) -> np.ndarray:
        """[N,F], [T,F] L2-normalised -> [N,T] probabilities as the model was trained (schemas.bundles.
        text_similarity: softmax over texts for CLIP, a sigmoid per pair for SigLIP)."""
        return text_similarity(self.spec, image, text)
