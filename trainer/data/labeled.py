"""3D-labeled training samples for fine-tuning (paper sections 4.2-4.3): training chunks with their
ground truth, as text queries and per-point targets.

- Instance segmentation: every category name (room surfaces excluded) is a text query (its CLIP text
  embedding), as at evaluation, so the names absent from the chunk teach the model to leave them
  unmatched (`all_categories=False`: only the chunk's categories); every ground-truth instance with at
  least `min_points` points in the chunk is a target whose token is its category's, up to `max_targets`.
  A category present in the chunk without a target (all its instances left out) is not queried, so it is
  never taught as absent.
- Referential grounding: ScanRefer-style expressions whose target lies in the chunk, each its own query
  and target.
Per sample one of the two is drawn (task "both"), up to `max_targets` targets. `data_ratio` keeps a seeded
fraction of the labeled scenes (the paper's data-scaling experiment).
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from liftgs.schemas.categories import ROOM_SURFACES, find_categories
from liftgs.schemas.layout import CHUNK_WINDOW
from liftgs.schemas.store import Store
from liftgs.schemas.text_tower import ClipTextTower
from liftgs.trainer.data.augment import AugmentConfig, similarity
from liftgs.trainer.data.batch import to_device
from liftgs.trainer.data.dataset import SampleRef
from liftgs.trainer.data.stream import SeededStream

REFER_TABLE = "liftgs_refer.json"  # written by liftgs-synth next to each scan


@dataclass(frozen=True)
class FinetuneConfig:
    clip: str = ""  # CLIP bundle folder: the text tower embeds category names and expressions
    init: str | None = None  # run folder or checkpoint.pt to start from; None = from scratch
    data_ratio: float = 1.0  # fraction of the labeled scenes used, drawn with the data seed
    task: str = "both"  # "instseg", "refer" or "both"
    refer: tuple[str, ...] = ()  # ScanRefer-style JSON files; default: the scans' liftgs_refer.json
    categories: str | None = None  # {label id: name} JSON; default: the scans' liftgs_gt.json
    max_targets: int = 8
    min_points: int = 20  # an instance's points in the chunk to be a target
    all_categories: bool = True  # instseg queries every category name, not only the chunk's
    # targets also Hungarian-matched among the learnable queries (as in pretraining), not only given to
    # their names' text-seeded slots; off: the learnable queries are only pushed to no-match then
    match_learnable: bool = False


@dataclass
class LabeledSample:
    """xyz [P,3] float32, rgb [P,3] uint8, tokens [T,F] text embeddings, targets [S,P] bool, target_tokens
    [S] int64 (row of each target's token), and where it came from."""

    xyz: torch.Tensor
    rgb: torch.Tensor
    tokens: torch.Tensor
    targets: torch.Tensor
    target_tokens: torch.Tensor
    ref: SampleRef  # frame_row -1: no view
    index: tuple[int, int]


def select_scenes(names: list[str], ratio: float, seed: int) -> list[str]:
    """A seeded fraction (at least one) of the scene names; larger ratios keep the smaller ones' scenes."""
    if not 0 < ratio <= 1:
        raise ValueError(f"data_ratio must be in (0, 1], got {ratio}")
    order = np.random.default_rng(seed).permutation(len(names))
    return sorted(names[i] for i in order[: max(1, math.ceil(ratio * len(names)))])


def _expressions(store: Store, scenes: list[str], files: tuple[str, ...]) -> dict[str, list[dict]]:
    paths = [Path(f) for f in files] or [
        Path(store.scene(s).attrs.get("source_path", "")) / REFER_TABLE for s in scenes
    ]
    by_scene: dict[str, list[dict]] = defaultdict(list)
    for path in paths:
        if not path.is_file():
            if files:
                raise ValueError(f"{path}: referring-expression file not found")
            continue
        try:
            for row in json.loads(path.read_text()):
                by_scene[str(row["scene_id"])].append(
                    {"object_id": int(row["object_id"]), "description": str(row["description"])}
                )
        except (ValueError, KeyError, TypeError) as exc:
            raise ValueError(
                f"{path}: expected ScanRefer-style rows (scene_id, object_id, description): {exc}"
            ) from None
    return by_scene


class LabeledDataset(SeededStream):
    """3D-labeled samples (training chunks with ground truth) forever, seeded, split by rank and worker,
    resumable from (epoch, samples taken) like trainer.data.StoreDataset. Text embeddings are computed once
    here, so workers need no ONNX session."""

    def __init__(
        self,
        stores: list[Store],
        config: FinetuneConfig,
        seed: int = 0,
        augment: AugmentConfig | None = None,
        rank: int = 0,
        world: int = 1,
        start: tuple[int, int] = (0, 0),
    ):
        super().__init__(seed, rank, world, start)
        if config.task not in ("instseg", "refer", "both"):
            raise ValueError(f"finetune task {config.task!r}: expected instseg, refer or both")
        self.stores, self.config, self.augment = stores, config, augment
        self.refs: list[tuple[int, str, int]] = []
        self.categories: dict[int, str] = {}
        self.expressions: dict[str, list[dict]] = {}
        for s, store in enumerate(stores):
            names = [n for n in store.scenes() if store.scene(n).has_ground_truth]
            if not names:
                continue
            names = select_scenes(names, config.data_ratio, seed)
            if config.task != "refer":
                self.categories.update(find_categories(store, names, config.categories))
            if config.task != "instseg":
                self.expressions.update(_expressions(store, names, config.refer))
            for name in names:
                kinds = store.scene(name).chunk_kinds
                chunks = [c for c in range(len(kinds)) if kinds[c] == CHUNK_WINDOW] or [0]
                self.refs += [(s, name, c) for c in chunks]
        self.check_split("fine-tuning needs scenes whose points part has gt_instance / gt_label")
        clip = ClipTextTower(config.clip)
        self.names = {c: n for c, n in self.categories.items() if n not in ROOM_SURFACES}
        texts = sorted(
            set(self.names.values()) | {e["description"] for v in self.expressions.values() for e in v}
        )
        pooled, _ = clip.encode_texts(texts) if texts else (np.zeros((0, 0), np.float32), None)
        self.embedding = {t: torch.from_numpy(pooled[i]) for i, t in enumerate(texts)}
        self.text_dim = int(pooled.shape[1]) if len(texts) else 0

    def load(self, ref: tuple[int, str, int], epoch: int, index: int) -> LabeledSample:
        s, name, c = ref
        chunk = self.stores[s].scene(name).chunk(c)
        rng = np.random.default_rng([self.seed, epoch, index, 1])
        in_chunk = [int(i) for i in np.unique(chunk.gt_instance) if i > 0]
        counts = {i: int((chunk.gt_instance == i).sum()) for i in in_chunk}
        instances = [i for i in in_chunk if counts[i] >= self.config.min_points]
        task = self.config.task if self.config.task != "both" else ("instseg", "refer")[int(rng.integers(2))]
        expressions = [e for e in self.expressions.get(name, []) if e["object_id"] in instances]
        if task == "refer" and not expressions and self.config.task == "both":
            task = "instseg"
        if task == "instseg":
            label = {i: int(np.bincount(chunk.gt_label[chunk.gt_instance == i]).argmax()) for i in in_chunk}
            chosen = [i for i in instances if label[i] in self.names]
            chosen = [chosen[k] for k in rng.permutation(len(chosen))[: self.config.max_targets]]
            targeted = {self.names[label[i]] for i in chosen}
            # a name is only queried as absent when the chunk truly lacks it: a category here whose
            # instances were all left out (beyond max_targets, under min_points) is not queried at all
            untargeted = {self.names[label[i]] for i in in_chunk if label[i] in self.names} - targeted
            texts = sorted(set(self.names.values()) - untargeted if self.config.all_categories else targeted)
            target_tokens = [texts.index(self.names[label[i]]) for i in chosen]
        else:
            picked = [expressions[k] for k in rng.permutation(len(expressions))[: self.config.max_targets]]
            chosen, texts = [e["object_id"] for e in picked], [e["description"] for e in picked]
            target_tokens = list(range(len(picked)))
        xyz = chunk.xyz
        if self.augment is not None:
            R, scale = similarity(self.augment, rng)
            xyz = (scale * (xyz.astype(np.float64) @ R.T)).astype(np.float32)
        dim = self.text_dim
        return LabeledSample(
            torch.from_numpy(xyz),
            torch.from_numpy(chunk.rgb),
            torch.stack([self.embedding[t] for t in texts]) if texts else torch.zeros(0, dim),
            torch.from_numpy(np.stack([chunk.gt_instance == i for i in chosen]))
            if chosen
            else torch.zeros(0, len(xyz), dtype=torch.bool),
            torch.tensor(target_tokens, dtype=torch.long),
            SampleRef(s, name, c, -1),
            (epoch, index),
        )


@dataclass
class LabeledBatch:
    """B labeled samples collated offset-style: xyz [P,3], rgb [P,3], offsets [B+1], and per sample the
    text tokens [T_b,F], targets [S_b,P_b] bool and target tokens [S_b]."""

    xyz: torch.Tensor
    rgb: torch.Tensor
    offsets: torch.Tensor
    queries: list[torch.Tensor]
    targets: list[torch.Tensor]
    target_tokens: list[torch.Tensor]
    refs: list[SampleRef]

    def to(self, device: torch.device) -> LabeledBatch:
        return to_device(self, device)


def collate_labeled(samples: list[LabeledSample]) -> LabeledBatch:
    counts = torch.tensor([len(s.xyz) for s in samples])
    return LabeledBatch(
        torch.cat([s.xyz for s in samples]),
        torch.cat([s.rgb for s in samples]),
        torch.cat([torch.zeros(1, dtype=torch.long), counts.cumsum(0)]),
        [s.tokens for s in samples],
        [s.targets for s in samples],
        [s.target_tokens for s in samples],
        [s.ref for s in samples],
    )
