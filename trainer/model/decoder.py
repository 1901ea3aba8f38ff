"""Grounding decoder (UniVLG / Mask2Former style, paper section 3.4 and appendix A.1).

m learnable mask queries and the text tokens form one query sequence (with `text_queries`, each text token
also seeds one more mask query: see below). Each layer: masked cross-attention
of the sequence to the Gaussian tokens (a query attends only to Gaussians its previous mask prediction
holds; a query whose mask is empty attends everywhere), self-attention over the sequence, FFN, each
followed by a residual and LayerNorm. After the input projection and after every layer the decoder
predicts (deep supervision):
    M = mask_embed(q) . gaussian_tokens^T                       [m, N] mask logits
    C = normalize(q) . normalize([text tokens; no-match]) / tau  [m, T + 1] correspondence logits

Text-seeded queries (`text_queries=True`, off in the paper's configuration): the learnable queries' masks
depend on the text only through self-attention, and training can settle on a fixed slot per kind of
segment that ignores the text (measured: a slot's mask with and without the text has IoU 0.92-0.99).
A query seeded from a text token's projection starts from what the text asks for, so its mask is a
function of the text by construction; with T text tokens the decoder has m + T mask queries. Training
matches each target to the slot its own token seeded (trainer.objective.matched_terms), so slot identity
carries nothing: a mask must come from its text. Pretraining also matches each target among the
learnable queries (the paper's matching), so they learn segments too: fine-tuning's instance masks, where
several targets share one category token, come from them.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn


@dataclass(frozen=True)
class DecoderConfig:
    layers: int = 8
    width: int = 512
    queries: int = 256
    heads: int = 8
    ffn: int = 2048
    dropout: float = 0.15
    text_dim: int = 768
    temperature: float = 0.07
    text_queries: bool = False  # each text token seeds one extra mask query (see the module docstring)


SMALL_DECODER = DecoderConfig(layers=2, width=64, queries=16, heads=4, ffn=128, dropout=0.0, text_dim=64)


@dataclass
class Prediction:
    """One decoder layer's outputs: masks [m, N] logits, correspondence [m, T+1] logits; the last
    `text_slots` rows are the text-seeded queries, row m - text_slots + t seeded by text token t."""

    masks: torch.Tensor
    correspondence: torch.Tensor
    text_slots: int = 0


class _Layer(nn.Module):
    def __init__(self, c: DecoderConfig):
        super().__init__()
        self.cross = nn.MultiheadAttention(c.width, c.heads, dropout=c.dropout, batch_first=True)
        self.self_attn = nn.MultiheadAttention(c.width, c.heads, dropout=c.dropout, batch_first=True)
        self.ffn = nn.Sequential(
            nn.Linear(c.width, c.ffn), nn.ReLU(), nn.Dropout(c.dropout), nn.Linear(c.ffn, c.width)
        )
        self.norms = nn.ModuleList(nn.LayerNorm(c.width) for _ in range(3))
        self.drop = nn.Dropout(c.dropout)

    def forward(
        self, seq: torch.Tensor, memory: torch.Tensor, attn_mask: torch.Tensor | None
    ) -> torch.Tensor:
        """seq [S, D], memory [N, D], attn_mask [S, N] bool (True = blocked) or None."""
        mask = None if attn_mask is None else attn_mask.repeat(self.cross.num_heads, 1, 1)
        h, _ = self.cross(seq[None], memory[None], memory[None], attn_mask=mask, need_weights=False)
        seq = self.norms[0](seq + self.drop(h[0]))
        h, _ = self.self_attn(seq[None], seq[None], seq[None], need_weights=False)
        seq = self.norms[1](seq + self.drop(h[0]))
        return self.norms[2](seq + self.drop(self.ffn(seq)))


class GroundingDecoder(nn.Module):
    def __init__(self, gaussian_dim: int, config: DecoderConfig = DecoderConfig()):
        super().__init__()
        self.config = config
        self.queries = nn.Parameter(torch.randn(config.queries, config.width) * 0.02)
        self.gaussian_proj = nn.Linear(gaussian_dim, config.width)
        self.text_proj = nn.Linear(config.text_dim, config.width)
        self.no_match = nn.Parameter(torch.randn(1, config.width) * 0.02)
        self.layers = nn.ModuleList(_Layer(config) for _ in range(config.layers))
        self.out_norm = nn.LayerNorm(config.width)
        self.mask_embed = nn.Sequential(
            nn.Linear(config.width, config.width), nn.ReLU(), nn.Linear(config.width, config.width)
        )
        if config.text_queries:
            self.text_seed = nn.Linear(config.width, config.width)
            self.seed_embed = nn.Parameter(torch.randn(1, config.width) * 0.02)

    def _predict(self, seq: torch.Tensor, memory: torch.Tensor, n_queries: int) -> Prediction:
        q = self.out_norm(seq[:n_queries])
        text = self.out_norm(seq[n_queries:])
        masks = self.mask_embed(q) @ memory.T
        tokens = torch.cat([text, self.no_match], dim=0)
        corr = F.normalize(q, dim=-1) @ F.normalize(tokens, dim=-1).T / self.config.temperature
        return Prediction(masks, corr, n_queries - self.config.queries)

    def forward(self, gaussian_features: torch.Tensor, text: torch.Tensor) -> list[Prediction]:
        """gaussian_features [N, gaussian_dim], text [T, text_dim] -> predictions of the input projection and
        of every layer (the last is the model's output): masks [m', N], correspondence [m', T+1] with
        m' = queries (+ T with text_queries)."""
        if len(gaussian_features) == 0:
            raise ValueError("the grounding decoder needs at least one Gaussian (empty point cloud)")
        memory = self.gaussian_proj(gaussian_features)
        text_tokens = self.text_proj(text)
        queries = self.queries
        if self.config.text_queries:
            queries = torch.cat([queries, self.text_seed(text_tokens) + self.seed_embed], dim=0)
        n_queries = len(queries)
        seq = torch.cat([queries, text_tokens], dim=0)
        outputs = [self._predict(seq, memory, n_queries)]
        for layer in self.layers:
            # queries attend to the Gaussians of their previous mask; text tokens attend everywhere
            blocked = torch.zeros(len(seq), len(memory), dtype=torch.bool, device=memory.device)
            keep = outputs[-1].masks.detach().sigmoid() >= 0.5
            keep[~keep.any(dim=1)] = True  # an empty mask would block everything
            blocked[:n_queries] = ~keep
            seq = layer(seq, memory, blocked)
            outputs.append(self._predict(seq, memory, n_queries))
        return outputs
