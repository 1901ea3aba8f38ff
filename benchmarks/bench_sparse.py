"""Sparse-conv benchmark: forward + backward of the torch backend on 50k voxels x 32 channels, against
spconv's CPU forward with one thread (the only spconv CPU path that works), in the same run; and the
voxel de-duplication the encoder and the strided maps run every step (one int64 key per site, then a 1-D
unique) against torch.unique over rows, which it replaced.

    .venv/bin/python benchmarks/bench_sparse.py
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from liftgs.schemas.cpu import keep_freed_memory
from liftgs.trainer.sparse import SubMConv3d, collate
from liftgs.trainer.sparse.kernel_map import submanifold_table
from liftgs.trainer.sparse.layers import IM2COL_OCCUPANCY
from liftgs.trainer.sparse.tensor import unique_coords


def sites(n: int, c: int, seed: int = 0, layers: int = 1):
    """n voxels on a wavy floor `layers` voxels thick: one layer is an ideal surface; the grounding rooms'
    fused scans (depth noise) fill their 3^3 neighbourhoods about as three layers do (51%)."""
    g = torch.Generator().manual_seed(seed)
    side = int((n / layers) ** 0.5 * 1.2)
    xy = torch.stack(torch.meshgrid(torch.arange(side), torch.arange(side), indexing="ij"), -1).reshape(-1, 2)
    z = (8 * torch.sin(xy[:, :1] / 9.0) * torch.cos(xy[:, 1:] / 7.0)).round().long() + 20
    xyz = torch.cat([torch.cat([xy, z + k], 1) for k in range(layers)])
    xyz = torch.unique(xyz, dim=0)[torch.randperm(len(xyz), generator=g)[:n]]
    return collate([(xyz, torch.randn(len(xyz), c, generator=g))])[0]


def best(f, repeats: int = 3) -> float:
    out = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        f()
        out = min(out, time.perf_counter() - t)
    return out


def dedup_rows() -> None:
    """Voxel cells of 200k points of a 6 x 5 x 3 m room at 5 cm, two clouds of a batch."""
    g = torch.Generator().manual_seed(1)
    xyz = torch.rand(200_000, 3, generator=g) * torch.tensor([6.0, 5.0, 3.0])
    batch = (torch.arange(len(xyz)) >= len(xyz) // 2).long()
    cells = torch.cat([batch[:, None], torch.floor(xyz / 0.05).long()], 1)
    t_rows = best(lambda: torch.unique(cells, dim=0, return_inverse=True))
    t_keys = best(lambda: unique_coords(cells))
    print(
        f"  voxel de-duplication, 200k points: torch.unique(dim=0) {t_rows:.3f} s, keyed {t_keys:.4f} s: "
        f"{t_rows / t_keys:.0f}x faster"
    )


def compare(layers: int) -> None:
    """Torch backend forward + backward (its default path) against spconv's one-thread CPU forward."""
    x = sites(50_000, 32, layers=layers)
    conv = SubMConv3d(32, 32, 3)
    occupancy = submanifold_table(x.coord_set, 3)[1]
    path = "im2col" if occupancy >= IM2COL_OCCUPANCY else "kernel pairs"
    print(f"  {layers} voxel(s) thick: 3^3 neighbourhoods {100 * occupancy:.0f}% full, torch path {path}")

    def ours_fwd_bwd() -> None:
        x.coord_set.maps.clear()  # include building the kernel map, as a new batch does
        feats = x.features.clone().requires_grad_(True)
        conv(x.replace(feats)).features.sum().backward()

    def ours_fwd() -> None:
        x.coord_set.maps.clear()
        with torch.no_grad():
            conv(x)

    threads = torch.get_num_threads()
    t_ours = best(ours_fwd_bwd)
    torch.set_num_threads(1)
    t_ours_fwd_1 = best(ours_fwd)
    try:
        import spconv.pytorch as spconv
    except ImportError:
        torch.set_num_threads(threads)
        print(f"    torch backend forward+backward: {t_ours:.3f} s ({threads} threads); spconv not installed")
        return
    theirs = spconv.SubMConv3d(32, 32, 3, bias=False)
    with torch.no_grad():
        theirs.weight.copy_(conv.weight)
    spatial = (x.coords[:, 1:].max(0).values + 1).tolist()

    def spconv_fwd() -> None:
        with torch.no_grad():
            theirs(spconv.SparseConvTensor(x.features, x.coords.int(), spatial, 1))

    t_sp = best(spconv_fwd)
    torch.set_num_threads(threads)
    print(f"    one thread, forward only: torch backend {t_ours_fwd_1:.3f} s, spconv CPU {t_sp:.3f} s")
    print(
        f"    torch fwd+bwd ({threads} threads) {t_ours:.3f} s / spconv CPU fwd (1 thread): "
        f"{t_ours / t_sp:.2f}x (target <= 1x)"
    )


def main() -> None:
    keep_freed_memory()
    print("sparse conv benchmark: 50,000 voxels x 32 channels, submanifold k=3")
    dedup_rows()
    for layers in (1, 3):  # an ideal surface; a fused scan's thickness (the trainer's 51%, measured)
        compare(layers)


if __name__ == "__main__":
    main()
