"""Zero-shot text queries against a trained model (paper section 3.3): embed the queries with the CLIP
text tower, run the model once on a scene's whole cloud with the queries as its text tokens, and give
each query the mask whose correspondence to the query's tokens is highest.

Pooled mode: one token per query, its pooled CLIP embedding (what pretraining used: segment CLIP
features). Token mode (bundles whose text tower also outputs per-token embeddings [B,77,F]): a query is
the span of its non-padding tokens, all queries' spans in one sequence, and a mask's score for a query is
its correspondence probability summed over the span (paper Figure 2)."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from liftgs.inference.cleanup import COMPONENT_RADIUS, largest_component
from liftgs.schemas.store import Store
from liftgs.schemas.text_tower import ClipTextTower
from liftgs.schemas.voxel import check_voxel
from liftgs.trainer.checkpoint import (
    CheckpointError,
    CheckpointMeta,
    checkpoint_path,
    load_state,
    model_from_state,
)
from liftgs.trainer.model.decoder import Prediction
from liftgs.trainer.model.gaussians import Gaussians
from liftgs.trainer.model.lift_gs import LiftGS, SampleOutput


class RunError(Exception):
    """A run folder without a usable checkpoint."""


def load_model(run: Path, device: str | torch.device = "cpu") -> tuple[LiftGS, CheckpointMeta]:
    """The model of RUN/checkpoint.pt in eval mode on `device`, and the checkpoint's metadata (config,
    step, text_dim, voxel: the fusion voxel size in metres it was trained on). A checkpoint trained on any
    device loads on any other."""
    path = checkpoint_path(run)
    if not path.is_file():
        raise RunError(f"{path}: no checkpoint (expected a liftgs-train run folder or a checkpoint.pt)")
    try:
        state = load_state(path, device)
        model = model_from_state(state, path)
    except CheckpointError as exc:
        raise RunError(str(exc)) from None
    return model.to(device).eval(), CheckpointMeta.of(state)


def check_store_voxels(
    store: Store, scenes: list[str], voxel: float, model: str | Path, *, rebin: bool = False
) -> list[str]:
    """Each scene's fusion voxel size (its points part's provenance) against the `voxel` (metres) that the
    checkpoint `model` was trained at, before any work: VoxelMismatchError for the first that differs,
    unless `rebin`; returns the notes of the scenes re-binned (schemas.voxel.check_voxel). Scenes
    without a points part are left to the caller's own error."""
    notes, listed = [], set(store.scenes())
    for name in scenes:
        if name not in listed or not store.has_part(name, "points"):
            continue
        found = store.scene(name).points_provenance().voxel
        note = check_voxel(found, voxel, f"{store.root}:{name}", str(model), rebin=rebin)
        notes += [note] if note else []
    return notes


@dataclass(frozen=True)
class TextTokens:
    """tokens [T,F] float32 L2-normalised; spans: per query, the token rows [start, stop) it owns."""

    tokens: torch.Tensor
    spans: list[tuple[int, int]]


def embed_queries(clip: ClipTextTower, texts: list[str], per_token: bool = False) -> TextTokens:
    """Queries -> text tokens for the model: pooled (one row per query) or the per-token embeddings of
    each query's non-padding tokens."""
    pooled, tokens = clip.encode_texts(texts)
    if not per_token:
        return TextTokens(torch.from_numpy(pooled), [(q, q + 1) for q in range(len(texts))])
    if tokens is None:
        raise ValueError(f"{clip.folder}: this CLIP export has no per-token output; query without --tokens")
    lengths = clip.tokenize(texts)[1]
    rows, spans = [], []
    for q in range(len(texts)):
        keep = tokens[q][: lengths[q]]
        keep = keep / np.maximum(np.linalg.norm(keep, axis=-1, keepdims=True), 1e-12)
        spans.append((sum(len(r) for r in rows), sum(len(r) for r in rows) + len(keep)))
        rows.append(keep.astype(np.float32))
    return TextTokens(torch.from_numpy(np.concatenate(rows)), spans)


@dataclass(frozen=True)
class QueryAnswer:
    """The chosen mask for one query: its row among the model's masks, score (correspondence
    probability over the query's span), per-point probabilities [N] float32, the mask [N] bool, and the
    chosen mask's no-match probability (its correspondence's last column)."""

    mask_index: int
    score: float
    probabilities: np.ndarray
    mask: np.ndarray
    no_match: float = 0.0

    @property
    def says_no_match(self) -> bool:
        """The model's answer is "no match": its mask is empty, or it is surer of no match than of the
        query (paper eq. 2's extra column)."""
        return not self.mask.any() or self.no_match > self.score


def select_masks(
    prediction: Prediction, spans: list[tuple[int, int]], threshold: float = 0.5
) -> list[QueryAnswer]:
    """prediction: masks [m,N] logits, correspondence [m,T+1] logits (last column = no match) -> per query
    span the mask with the highest correspondence probability summed over the span. With text-seeded
    slots (prediction.text_slots, the last rows, row m - T + t seeded by token t) a query is answered by
    one of the slots its own tokens seeded, as training matches them (trainer.objective.matched_terms)."""
    probs = prediction.correspondence.float().softmax(-1)  # [m, T+1]
    masks = prediction.masks.float().sigmoid()
    first_slot = len(probs) - prediction.text_slots
    answers = []
    for lo, hi in spans:
        score = probs[:, lo:hi].sum(-1)
        rows = (
            torch.arange(first_slot + lo, first_slot + hi)
            if prediction.text_slots
            else torch.arange(len(probs))
        )
        best = int(rows[score[rows].argmax()])
        p = masks[best].detach().cpu().numpy()
        answers.append(QueryAnswer(best, float(score[best]), p, p > threshold, float(probs[best, -1])))
    return answers


def clean_answers(
    answers: list[QueryAnswer], xyz: np.ndarray, radius: float = COMPONENT_RADIUS
) -> list[QueryAnswer]:
    """Each answer's mask cut to its largest connected piece by probability mass (inference.cleanup);
    xyz [N,3] the cloud's points. The probabilities stay as the model gave them."""
    return [replace(a, mask=largest_component(xyz, a.mask, radius, a.probabilities)) for a in answers]


@dataclass(frozen=True)
class EncodedCloud:
    """A cloud after the point encoder: gaussians (one per point) and per-point features [P,C] for the
    grounding decoder. Encode a scene once, decode any number of query sets against it."""

    gaussians: Gaussians
    features: torch.Tensor


@torch.no_grad()
def encode_cloud(model: LiftGS, xyz: np.ndarray, rgb: np.ndarray) -> EncodedCloud:
    """xyz [P,3] float32, rgb [P,3] uint8 -> the sparse-conv encoder's and Gaussian head's output."""
    device = next(model.parameters()).device
    x, c = torch.from_numpy(xyz).to(device), torch.from_numpy(rgb).to(device)
    gaussians, features = model.encode(x, c, torch.tensor([0, len(x)]))[0]
    return EncodedCloud(gaussians, features)


@torch.no_grad()
def decode_queries(model: LiftGS, cloud: EncodedCloud, text: TextTokens) -> SampleOutput:
    """The grounding decoder's masks [m,P] and correspondence [m,T+1] per layer for these text tokens."""
    device = cloud.features.device
    return SampleOutput(cloud.gaussians, model.decoder(cloud.features, text.tokens.to(device))).float()


def answer_encoded(
    model: LiftGS, cloud: EncodedCloud, text: TextTokens, xyz: np.ndarray, radius: float = COMPONENT_RADIUS
) -> tuple[SampleOutput, list[QueryAnswer]]:
    """Decode `text` against an encoded cloud (xyz [P,3] its points) and answer each query: the mask of
    highest correspondence, cut to its largest piece within `radius` metres (0: every fragment)."""
    output = decode_queries(model, cloud, text)
    return output, clean_answers(select_masks(output.predictions[-1], text.spans), xyz, radius)


def run_model(model: LiftGS, xyz: np.ndarray, rgb: np.ndarray, text: TextTokens) -> SampleOutput:
    """xyz [P,3] float32, rgb [P,3] uint8 -> the model's output on that one cloud (encode + decode)."""
    return decode_queries(model, encode_cloud(model, xyz, rgb), text)
