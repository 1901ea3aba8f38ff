"""The sample order shared by the training datasets: a seeded permutation of the sample list per epoch,
cut to a multiple of the world size so every rank gets as many samples; rank r takes every R-th, and its
DataLoader workers deal that stream round-robin, which is the order the DataLoader returns them in. The
position (epoch, samples this rank took in that epoch) is the same on every rank, so a resumed run
continues with the next sample."""

from __future__ import annotations

import copy
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch


class SeededStream(torch.utils.data.IterableDataset):
    """Subclasses set `self.refs` (the sample list) and implement load(ref, epoch, index)."""

    refs: list[Any]

    def __init__(self, seed: int, rank: int, world: int, start: tuple[int, int]):
        super().__init__()
        self.seed, self.rank, self.world, self.start = seed, rank, world, start

    def check_split(self, what: str) -> None:
        if not self.refs:
            raise ValueError(f"no training samples: {what}")
        if len(self.refs) < self.world:
            raise ValueError(f"{len(self.refs)} training samples cannot be split over {self.world} ranks")

    def split(self, rank: int, world: int, start: tuple[int, int]) -> SeededStream:
        """This stream for one rank of `world` from position `start`: a copy sharing the sample list (and
        whatever the subclass prepared, e.g. text embeddings), so nothing is indexed or embedded again."""
        stream = copy.copy(self)
        stream.rank, stream.world, stream.start = rank, world, start
        if len(stream.refs) < world:
            raise ValueError(f"{len(stream.refs)} training samples cannot be split over {world} ranks")
        return stream

    def load(self, ref: Any, epoch: int, index: int) -> Any:
        raise NotImplementedError

    def order(self, epoch: int) -> np.ndarray:
        """Sample indices of an epoch, cut to a multiple of the world size."""
        order = np.random.default_rng([self.seed, epoch]).permutation(len(self.refs))
        return order[: len(order) - len(order) % self.world]

    def rank_stream(self) -> Iterator[tuple[tuple[int, int], int, int]]:
        """This rank's (position after it, ref index, epoch index) from `start`, forever."""
        epoch, taken = self.start
        while True:
            order = self.order(epoch)
            for n in range(taken, len(order) // self.world):
                i = n * self.world + self.rank
                yield (epoch, n + 1), int(order[i]), i
            epoch, taken = epoch + 1, 0

    def __iter__(self) -> Iterator[tuple[tuple[int, int], Any]]:
        info = torch.utils.data.get_worker_info()
        workers, worker = (info.num_workers, info.id) if info else (1, 0)
        for k, (position, ref, i) in enumerate(self.rank_stream()):
            if k % workers == worker:
                yield position, self.load(self.refs[ref], position[0], i)
