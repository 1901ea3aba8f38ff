"""Store commit cost and scene-table reads as the store grows (10 ... 3,000 tiny scenes).

Each commit writes its scene's manifest row only, so its time must stay flat as scenes accumulate; the
reference, measured in the same run, is what every commit cost before: rebuilding the whole scene table
from every committed scene (one `SceneReader.summary` per scene). Also timed: `Store.open(...)` plus
`scenes()` and `scene_table()` (target: at most 1 s at 3,000 scenes).

    python benchmarks/bench_store.py [--sizes 10,100,1000,3000] [--commits 20]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from liftgs.schemas.store import Store


def commit_tiny_scene(store: Store, scene: str) -> float:
    """Commit a points part of 8 points in one chunk; returns the seconds from lock to committed row."""
    t0 = time.perf_counter()
    with store.write_part(scene, "points", source_layout="bench", source_path="/dev/null") as writer:
        writer.write("xyz", np.zeros((8, 3), np.float32))
        writer.write("rgb", np.zeros((8, 3), np.uint8))
        writer.write("chunk_offset", np.array([0, 8], np.int64))
        writer.write("chunk_frames_offset", np.array([0, 1], np.int64))
        writer.write("chunk_frames", np.array([0], np.int64))
        writer.write("chunk_kind", np.array([0], np.int8))
        writer.commit({"stage": "bench"})
    return time.perf_counter() - t0


def whole_table_rebuild(store: Store) -> float:
    """The former per-commit cost: one summary per committed scene."""
    t0 = time.perf_counter()
    rows = [store.scene(name).summary() for name in store.scenes()]
    assert len(rows) == len(store.scenes())
    return time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    parser.add_argument("--sizes", default="10,100,1000,3000", help="store sizes (scenes) to measure at")
    parser.add_argument("--commits", type=int, default=20, help="commits timed at each size")
    args = parser.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        warm = Store.create(Path(tmp) / "warm-up.zarr")  # first commits pay for imports and caches
        for k in range(5):
            commit_tiny_scene(warm, f"w{k}")
        store = Store.create(Path(tmp) / "store.zarr")
        made = 0
        print(
            f"{'scenes':>7} {'commit ms':>10} {'vs 1st size':>11} {'old rebuild ms':>15} "
            f"{'old/new':>8} {'open+scene_table s':>19}"
        )
        first = None
        for size in sizes:
            while made < size - args.commits:
                commit_tiny_scene(store, f"s{made:06d}")
                made += 1
            timed = []
            while made < size:
                timed.append(commit_tiny_scene(store, f"s{made:06d}"))
                made += 1
            commit = statistics.median(timed)
            first = first or commit
            rebuild = whole_table_rebuild(store)
            t0 = time.perf_counter()
            opened = Store.open(store.root, read_only=True)
            table = opened.scene_table()
            read = time.perf_counter() - t0
            assert table.num_rows == size and opened.scene_table_problem() is None
            print(
                f"{size:>7} {1e3 * commit:>10.1f} {commit / first:>10.2f}x {1e3 * rebuild:>15.0f} "
                f"{(rebuild + commit) / commit:>7.0f}x {read:>19.2f}"
            )


if __name__ == "__main__":
    main()
