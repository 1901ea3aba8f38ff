"""`--shard I/N`: a deterministic split of scenes for array jobs, stable when the scene set changes."""

from __future__ import annotations

import hashlib
from pathlib import Path

from liftgs.labeler.scans import ScanError, find_scans
from liftgs.schemas.store_files import scene_name_problem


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


def scans_in_shard(paths: list[str], layout: str | None, shard: str | None) -> list[Path]:
    """The scan folders under `paths` (see labeler.scans.find_scans) that belong to `--shard I/N`.

    Scene names are the folder names: a name the store cannot hold (schemas.store.scene_name_problem) and
    two scans with one name (they would share a group) are refused before any work."""
    spec = parse_shard(shard)
    folders = [f for f in find_scans(list(paths), layout) if in_shard(f.name, spec)]
    bad = [(f, problem) for f in folders if (problem := scene_name_problem(f.name))]
    if bad:
        listed = "; ".join(f"{f}: the name {problem}" for f, problem in bad[:10]) + (
            " ..." if len(bad) > 10 else ""
        )
        raise ScanError(
            f"{len(bad)} scan folder name(s) cannot be scene names ({listed}). "
            "Scene names are the scan folder names: rename the folder, or link it under another name "
            "(liftgs follows symlinked scan folders)"
        )
    names = [f.name for f in folders]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise ScanError(f"several scans share the folder name(s) {dup}: scene names must be unique")
    return folders
