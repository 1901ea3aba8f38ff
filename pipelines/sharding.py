"""`--shard I/N`: a deterministic split of scenes for array jobs, stable when the scene set changes."""

from __future__ import annotations

import hashlib


def parse_shard(text: str | None) -> tuple[int, int]:
    """ "I/N" (0 <= I < N) -> (I, N); None -> (0, 1)."""
    if text is None:
        return 0, 1
    try:
        i, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise ValueError(f"--shard must look like I/N (e.g. 0/4), got {text!r}") from None
    if n < 1 or not 0 <= i < n:
        raise ValueError(f"--shard {text}: need N >= 1 and 0 <= I < N")
    return i, n


def in_shard(scene: str, shard: tuple[int, int]) -> bool:
    """Whether `scene` belongs to shard (I, N): SHA-256 of the name modulo N, so every scene is in exactly
    one shard and keeps its shard when other scenes are added or removed."""
    i, n = shard
    return int(hashlib.sha256(scene.encode()).hexdigest(), 16) % n == i
