"""Python API latency on CPU: `Model.encode` of a 150k-point cloud and `Model.ask` of one query against
it, for the small and the paper model (random weights: latency does not depend on training), each as a
ratio to the reference measured in the same run: the full forward (encode + decode) a query would cost
without encoding once.

    .venv/bin/python benchmarks/bench_api.py [--points 150000] [--repeats 3] [--paper-repeats 1]

The cloud: a 12 x 9 x 3 m room with furniture-sized boxes, its surfaces sampled densely and voxelised at
5 cm by the API's own rule (liftgs.prepare_cloud), cut to --points points; the text tower is the stub
CLIP's (its ONNX session is part of a query's cost).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from liftgs.inference.api import Cloud, Model, prepare_cloud  # noqa: E402
from liftgs.inference.query import embed_queries, run_model  # noqa: E402
from liftgs.labeler.stubs.clip import export_clip_stub  # noqa: E402
from liftgs.schemas.cpu import keep_freed_memory, thread_limit  # noqa: E402
from liftgs.schemas.text_tower import ClipTextTower  # noqa: E402
from liftgs.trainer.checkpoint import CheckpointMeta, build_model  # noqa: E402

VOXEL = 0.05
QUERY = "the red chair"


def room_cloud(points: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Surfaces of a 12 x 9 x 3 m room and 40 boxes, sampled at ~1 cm and voxelised at 5 cm, cut to
    `points` voxels: xyz [points,3] float32 metres, rgb [points,3] uint8."""
    rng = np.random.default_rng(seed)
    size = np.array([12.0, 9.0, 3.0])
    boxes = [(np.zeros(3), size)]
    for _ in range(40):
        extent = rng.uniform([0.3, 0.3, 0.4], [1.6, 1.2, 1.8])
        low = np.append(rng.uniform([0, 0], size[:2] - extent[:2]), 0.0)
        boxes.append((low, low + extent))
    samples, colours = [], []
    for low, high in boxes:
        extent = high - low
        for axis in range(3):
            a, b = [i for i in range(3) if i != axis]
            n = int(extent[a] * extent[b] / 1e-4)  # 1 cm spacing on each face
            for side in (low[axis], high[axis]):
                face = np.empty((n, 3))
                face[:, axis] = side
                face[:, a] = rng.uniform(low[a], high[a], n)
                face[:, b] = rng.uniform(low[b], high[b], n)
                samples.append(face)
                colours.append(np.tile(rng.integers(0, 256, 3), (n, 1)))
    cloud = prepare_cloud(np.concatenate(samples), np.concatenate(colours).astype(np.uint8), VOXEL)
    if len(cloud.xyz) < points:
        raise SystemExit(f"the room has {len(cloud.xyz)} voxels, fewer than --points {points}")
    keep = np.sort(rng.choice(len(cloud.xyz), points, replace=False))
    return cloud.xyz[keep], cloud.rgb[keep]


def best(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def measure(name: str, clip: ClipTextTower, cloud: Cloud, repeats: int, work: Path) -> str:
    """One table row: encode, one query and the full forward of the `name` model on `cloud`."""
    text_dim = clip.encode_texts(["a chair"])[0].shape[1]
    torch.manual_seed(0)
    network = build_model(name, text_dim, VOXEL).eval()
    meta = CheckpointMeta(config={}, step=0, text_dim=text_dim, voxel=VOXEL)
    model = Model(network, clip, meta, torch.device("cpu"), work)
    encoded = model.encode(cloud)  # warm-up: first-call allocations and neighbour tables
    encode_s = best(lambda: model.encode(cloud), repeats)
    query_s = best(lambda: model.ask(encoded, [QUERY]), repeats)
    full_s = best(lambda: run_model(network, cloud.xyz, cloud.rgb, embed_queries(clip, [QUERY])), repeats)
    return (
        f"| {name} | {encode_s:.3f} s | {query_s * 1000:.1f} ms | {full_s:.3f} s | "
        f"{encode_s / full_s:.2f}x | {query_s / full_s:.3f}x |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=150_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--paper-repeats",
        type=int,
        default=1,
        help="Repeats of the paper model's row (its query and full forward take 30-40 s each on 2 cores: "
        "their run-to-run spread is small beside that, and three of each were a quarter of make bench).",
    )
    args = parser.parse_args()
    keep_freed_memory()
    torch.set_num_threads(thread_limit())
    cloud = prepare_cloud(*room_cloud(args.points), VOXEL)
    threads = torch.get_num_threads()
    print(
        f"cloud: {len(cloud.xyz):,} points at {VOXEL} m; CPU, {threads} threads; best of {args.repeats} "
        f"(the paper model: of {args.paper_repeats})"
    )
    print(
        "| model | encode | one query (text + decode) | full forward (reference) | encode / full "
        + "| query / full |"
    )
    print("|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as work:
        export_clip_stub(Path(work) / "clip")
        clip = ClipTextTower(Path(work) / "clip")
        for name, repeats in (("small", args.repeats), ("paper", args.paper_repeats)):
            print(measure(name, clip, cloud, repeats, Path(work)))


if __name__ == "__main__":
    main()
