"""Training samples streamed from one or more stores, never loading a whole store.

A sample is one training chunk's points and 1..V posed target views among the labeled frames that see the
chunk, with their pseudo-queries (trainer.data.views), augmented consistently (trainer.data.augment). The
sample list is a cheap index (store, scene, chunk, frame) built from offsets only; its order is a seeded
permutation per epoch, cut to a multiple of the world size so every rank gets as many samples; rank r takes
every R-th, and its DataLoader workers deal that stream round-robin, which is the order the DataLoader
returns them in. The position (epoch, samples this rank took in that epoch) is the same on every rank and
is saved with checkpoints, so a resumed run continues with the next sample.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from schemas.layout import CHUNK_WINDOW
from schemas.store import Store
from trainer.data.augment import AugmentConfig, augment
from trainer.data.views import make_view
from trainer.objective import View


@dataclass(frozen=True)
class SampleRef:
    store: int
    scene: str
    chunk: int
    frame_row: int  # row in the scene's labels part of the first (primary) view


@dataclass
class Sample:
    """xyz [P,3] float32, rgb [P,3] uint8, V views, queries [S,F] float32 (the views' sampled segments,
    view after view), where it came from and its place in the epoch order (epoch, index)."""

    xyz: torch.Tensor
    rgb: torch.Tensor
    views: list[View]
    queries: torch.Tensor
    ref: SampleRef
    index: tuple[int, int]


@dataclass(frozen=True)
class DataConfig:
    width: int = 128
    height: int = 96
    views: int = 1  # target views per sample: the primary frame plus views - 1 others that see the chunk
    max_segments: int = 8  # per sample, shared out between its views
    min_pixels: int = 1024  # at the render resolution (the paper's 1024 at 512x512)
    augment: AugmentConfig | None = field(default_factory=AugmentConfig)  # None = off
    seed: int = 0


def index_samples(stores: list[Store]) -> list[SampleRef]:
    """Every (training chunk, labeled frame that sees it) pair; window chunks when a scene has them, else
    its whole-scene chunk. Reads offsets and frame indices only."""
    refs = []
    for s, store in enumerate(stores):
        for name in store.scenes():
            scene = store.scene(name)
            if not (scene.has("labels") and scene.has("points")):
                continue
            labeled = {int(f): t for t, f in enumerate(scene.frame_indices)}
            kinds = scene.chunk_kinds
            chunks = [c for c in range(scene.num_chunks) if kinds[c] == CHUNK_WINDOW] or [0]
            for c in chunks:
                lo, hi = scene.chunk_frame_offsets[c], scene.chunk_frame_offsets[c + 1]
                frames = scene.array("points", "chunk_frames")[int(lo) : int(hi)]
                refs += [SampleRef(s, name, c, labeled[int(f)]) for f in frames if int(f) in labeled]
    return refs


class StoreDataset(torch.utils.data.IterableDataset):
    """Iterates (position, Sample) forever, epoch after epoch, from `start` = (epoch, samples taken)."""

    def __init__(
        self,
        stores: list[Store],
        config: DataConfig,
        rank: int = 0,
        world: int = 1,
        start: tuple[int, int] = (0, 0),
    ):
        super().__init__()
        self.stores, self.config, self.rank, self.world, self.start = stores, config, rank, world, start
        self.refs = index_samples(stores)
        if not self.refs:
            raise ValueError("no training samples: the stores need scenes with both labels and points parts")
        if len(self.refs) < world:
            raise ValueError(f"{len(self.refs)} training samples cannot be split over {world} ranks")

    def order(self, epoch: int) -> np.ndarray:
        """Sample indices of an epoch, cut to a multiple of the world size."""
        order = np.random.default_rng([self.config.seed, epoch]).permutation(len(self.refs))
        return order[: len(order) - len(order) % self.world]

    def view_rows(self, ref: SampleRef, rng: np.random.Generator) -> list[int]:
        """Label rows of the sample's views: the primary frame, then up to views - 1 other labeled frames
        that see the chunk, drawn at random."""
        if self.config.views == 1:
            return [ref.frame_row]
        scene = self.stores[ref.store].scene(ref.scene)
        lo, hi = scene.chunk_frame_offsets[ref.chunk], scene.chunk_frame_offsets[ref.chunk + 1]
        labeled = {int(f): t for t, f in enumerate(scene.frame_indices)}
        seen = scene.array("points", "chunk_frames")[int(lo) : int(hi)]
        others = [labeled[int(f)] for f in seen if int(f) in labeled and labeled[int(f)] != ref.frame_row]
        return [ref.frame_row, *rng.permutation(others)[: self.config.views - 1].tolist()]

    def load(self, ref: SampleRef, epoch: int, index: int) -> Sample:
        config = self.config
        scene = self.stores[ref.store].scene(ref.scene)
        chunk = scene.chunk(ref.chunk)
        rng = np.random.default_rng([config.seed, epoch, index])
        rows = self.view_rows(ref, rng)
        views, queries = [], []
        for v, row in enumerate(rows):
            quota = config.max_segments // len(rows) + (v < config.max_segments % len(rows))
            view, features = make_view(
                scene.frame(row),
                scene.segments(row),
                config.width,
                config.height,
                max_segments=quota,
                min_pixels=config.min_pixels,
                first_token=sum(len(q) for q in queries),
                rng=rng,
            )
            views.append(view)
            queries.append(features)
        xyz, rgb = chunk.xyz, chunk.rgb
        if config.augment is not None:
            xyz, rgb, views = augment(xyz, rgb, views, config.augment, rng)
        return Sample(
            torch.from_numpy(xyz), torch.from_numpy(rgb), views, torch.cat(queries), ref, (epoch, index)
        )

    def rank_stream(self) -> Iterator[tuple[tuple[int, int], int, int]]:
        """This rank's (position after it, ref index, epoch index) from `start`, forever."""
        epoch, taken = self.start
        while True:
            order = self.order(epoch)
            for n in range(taken, len(order) // self.world):
                i = n * self.world + self.rank
                yield (epoch, n + 1), int(order[i]), i
            epoch, taken = epoch + 1, 0

    def __iter__(self) -> Iterator[tuple[tuple[int, int], Sample]]:
        info = torch.utils.data.get_worker_info()
        workers, worker = (info.num_workers, info.id) if info else (1, 0)
        for k, (position, ref, i) in enumerate(self.rank_stream()):
            if k % workers == worker:
                yield position, self.load(self.refs[ref], position[0], i)


@dataclass
class Batch:
    """B samples collated offset-style: xyz [P,3] and rgb [P,3] concatenated, offsets [B+1] cumulative
    point counts, per-sample queries and views, and the bank [U,F] of every sampled segment feature in the
    batch (the feature loss's candidates); views' pixel_segment rows index the bank."""

    xyz: torch.Tensor
    rgb: torch.Tensor
    offsets: torch.Tensor
    queries: list[torch.Tensor]
    views: list[list[View]]
    bank: torch.Tensor
    refs: list[SampleRef]

    def to(self, device: torch.device) -> Batch:
        return Batch(
            self.xyz.to(device),
            self.rgb.to(device),
            self.offsets,
            [q.to(device) for q in self.queries],
            [[v.to(device) for v in views] for views in self.views],
            self.bank.to(device),
            self.refs,
        )


def collate(samples: list[Sample]) -> Batch:
    counts = torch.tensor([len(s.xyz) for s in samples])
    first = np.cumsum([0] + [len(s.queries) for s in samples])
    views = [
        [
            replace(v, pixel_segment=torch.where(v.pixel_segment >= 0, v.pixel_segment + int(f), -1))
            for v in s.views
        ]
        for s, f in zip(samples, first[:-1], strict=True)
    ]
    return Batch(
        torch.cat([s.xyz for s in samples]),
        torch.cat([s.rgb for s in samples]),
        torch.cat([torch.zeros(1, dtype=torch.long), counts.cumsum(0)]),
        [s.queries for s in samples],
        views,
        torch.cat([s.queries for s in samples]),
        [s.ref for s in samples],
    )
