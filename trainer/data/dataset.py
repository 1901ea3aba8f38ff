"""Training samples streamed from one or more stores, never loading a whole store.

A sample is one training chunk's points and one posed target view among the labeled frames that see the
chunk, with its pseudo-queries (trainer.data.views). The sample list is a cheap index (store, scene,
chunk, frame) built from offsets only; its order is a seeded permutation per epoch; rank r of R and worker
w of W take every (R*W)-th sample; the position (epoch, index) is saved with checkpoints so a resumed run
continues with the next sample.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import torch

from schemas.layout import CHUNK_WINDOW
from schemas.store import Store
from trainer.data.views import make_view
from trainer.objective import View


@dataclass(frozen=True)
class SampleRef:
    store: int
    scene: str
    chunk: int
    frame_row: int  # row in the scene's labels part


@dataclass
class Sample:
    """xyz [P,3] float32, rgb [P,3] uint8, one view, queries [S,F] float32, and where it came from."""

    xyz: torch.Tensor
    rgb: torch.Tensor
    views: list[View]
    queries: torch.Tensor
    ref: SampleRef


@dataclass(frozen=True)
class DataConfig:
    width: int = 128
    height: int = 96
    max_segments: int = 8
    min_pixels: int = 1024  # at the render resolution (the paper's 1024 at 512x512)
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
    """Iterates samples forever (epoch after epoch) from `start` = (epoch, index)."""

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

    def order(self, epoch: int) -> np.ndarray:
        return np.random.default_rng([self.config.seed, epoch]).permutation(len(self.refs))

    def load(self, ref: SampleRef, epoch: int, index: int) -> Sample:
        scene = self.stores[ref.store].scene(ref.scene)
        chunk = scene.chunk(ref.chunk)
        rng = np.random.default_rng([self.config.seed, epoch, index])
        view, queries = make_view(
            scene.frame(ref.frame_row),
            scene.segments(ref.frame_row),
            self.config.width,
            self.config.height,
            max_segments=self.config.max_segments,
            min_pixels=self.config.min_pixels,
            rng=rng,
        )
        return Sample(torch.from_numpy(chunk.xyz), torch.from_numpy(chunk.rgb), [view], queries, ref)

    def __iter__(self) -> Iterator[tuple[tuple[int, int], Sample]]:
        info = torch.utils.data.get_worker_info()
        workers, worker = (info.num_workers, info.id) if info else (1, 0)
        stride, lane = self.world * workers, self.rank * workers + worker
        epoch, index = self.start
        while True:
            order = self.order(epoch)
            for i in range(index, len(order)):
                if i % stride == lane:
                    yield (epoch, i + 1), self.load(self.refs[order[i]], epoch, i)
            epoch, index = epoch + 1, 0
