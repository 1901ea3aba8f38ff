"""Rendering benchmark: forward+backward of the torch backend against the dense reference at a size the
reference can hold, then the torch backend alone at the trainer's size, and how it grows.

    .venv/bin/python benchmarks/bench_render.py
"""

from __future__ import annotations

import contextlib
import subprocess
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from liftgs.schemas.cpu import keep_freed_memory
from liftgs.trainer.render import render

ROUNDS = 2


def scene(n: int, c: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g) * torch.tensor([1.0, 0.8, 0.5]) + torch.tensor([0.0, 0.0, 4.0])
    quats = torch.randn(n, 4, generator=g)
    scales = torch.rand(n, 3, generator=g) * 0.03 + 0.01
    opac = torch.rand(n, generator=g) * 0.9
    values = torch.rand(n, c, generator=g)
    return [t.requires_grad_(True) for t in (means, quats, scales, opac, values)]


def cameras(v: int, size: int):
    c2w = torch.eye(4).repeat(v, 1, 1)
    c2w[:, 0, 3] = torch.linspace(-0.2, 0.2, v)
    K = torch.tensor([[1.1 * size, 0, (size - 1) / 2], [0, 1.1 * size, (size - 1) / 2], [0, 0, 1]]).repeat(
        v, 1, 1
    )
    return c2w, K


def peak_rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM"):
            return int(line.split()[1]) / 1024
    return float("nan")


def reset_peak() -> None:
    with contextlib.suppress(OSError):  # Linux: "5" resets the peak resident set size
        Path("/proc/self/clear_refs").write_text("5")


def step(n: int, size: int, c: int, backend: str, views: int = 1, repeats: int = 2) -> tuple[float, float]:
    """(seconds per forward+backward, peak RSS MB during it)."""
    params = scene(n, c)
    c2w, K = cameras(views, size)
    best = float("inf")
    reset_peak()
    for _ in range(repeats):
        t = time.perf_counter()
        out = render(*params, c2w, K, size, size, backend=backend)
        (out.values.sum() + out.alpha.sum()).backward()
        best = min(best, time.perf_counter() - t)
    return best, peak_rss_mb()


def step_alone(n: int, size: int, c: int) -> tuple[float, float]:
    """step() of the torch backend in a process of its own: its peak RSS is that size's alone (freed memory
    stays with a process that keeps it, schemas.cpu.keep_freed_memory)."""
    out = subprocess.run(
        [sys.executable, __file__, "--step", str(n), str(size), str(c)],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    return float(out[-2]), float(out[-1])


def main() -> None:
    keep_freed_memory()  # schemas.cpu: freed tensors' pages are reused, not faulted in again
    if sys.argv[1:2] == ["--step"]:
        print(*step(*(int(v) for v in sys.argv[2:5]), "torch", repeats=3))
        return
    torch.set_num_threads(max(1, torch.get_num_threads()))
    print(f"render benchmark (forward + backward, CPU, {torch.get_num_threads()} threads)")
    t_torch, _ = step(5000, 64, 16, "torch")
    t_dense, _ = step(5000, 64, 16, "dense", repeats=1)
    print(
        f"  5k Gaussians, 64x64, 16 channels: torch {t_torch:.3f} s, dense reference {t_dense:.3f} s "
        f"-> {t_dense / t_torch:.1f}x faster (target >= 10x)"
    )
    sizes = {
        "trainer size": (50_000, 128, 64),
        "2x pixels (181x181)": (50_000, 181, 64),
        "2x Gaussians (100k)": (100_000, 128, 64),
        "2x channels (128)": (50_000, 128, 128),
    }
    # ROUNDS passes over all sizes, each size's best kept: the machine's speed drifts between processes,
    # and a ratio of two single runs carries that drift
    seconds: dict[str, float] = {}
    peak: dict[str, float] = {}  # the same in every round (one process per size)
    for _ in range(ROUNDS):
        for label, args in sizes.items():
            t, peak[label] = step_alone(*args)
            seconds[label] = min(t, seconds.get(label, t))
    base, base_mem = seconds["trainer size"], peak["trainer size"]
    print(
        f"  trainer size, 50k Gaussians, 128x128, 64 channels: {base:.3f} s per step, "
        f"peak RSS {base_mem:.0f} MB"
    )
    for label in list(sizes)[1:]:
        t, mem = seconds[label], peak[label]
        print(
            f"  {label}: {t:.3f} s ({t / base:.2f}x the trainer size), peak RSS {mem:.0f} MB "
            f"({mem / base_mem:.2f}x; target <= 2.2x for both)"
        )
    print(f"  (best of {ROUNDS} rounds over the sizes, each a process of its own, best of 3 steps)")


if __name__ == "__main__":
    main()
