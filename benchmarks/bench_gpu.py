"""GPU benchmark: the CUDA backends (gsplat, spconv) against the torch backends on the same GPU, in one run.

- render forward + backward at the trainer's size (50k Gaussians, 2 views of 128x128, 64 and 300
  channels): torch backend vs gsplat, with peak GPU memory;
- sparse conv forward + backward (kernel map included), 50k voxels x 32 channels, submanifold k = 3:
  torch backend vs spconv;
- with --store (scripts/gpu_pack.sh builds one; bench_train.py's store): training steps/s of the small
  model, torch backends vs CUDA backends, float32 vs bf16 autocast. Samples are loaded before timing.

    python benchmarks/bench_gpu.py [--store STORE] [--steps 20] [--markdown FILE] [--device cuda]

Without CUDA it says so and exits 0. --device cpu runs the torch-backend rows only (a dry run).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_render import cameras, scene  # noqa: E402
from bench_sparse import sites  # noqa: E402

import liftgs.trainer.objective as objective  # noqa: E402
from liftgs.schemas.store import Store  # noqa: E402
from liftgs.trainer.checkpoint import build_model  # noqa: E402
from liftgs.trainer.data.dataset import DataConfig, StoreDataset, collate  # noqa: E402
from liftgs.trainer.devices import synchronize  # noqa: E402
from liftgs.trainer.objective import LossWeights  # noqa: E402
from liftgs.trainer.pretrain import PretrainTask  # noqa: E402
from liftgs.trainer.render import render  # noqa: E402
from liftgs.trainer.render.api import gsplat_available  # noqa: E402
from liftgs.trainer.sparse import SparseConv3d, SparseInverseConv3d, SubMConv3d, spconv_backend  # noqa: E402
from liftgs.trainer.task import batch_loss  # noqa: E402


def timed(device: torch.device, f: Callable[[], None], repeats: int = 5) -> float:
    """Best wall time of f over repeats (after one warm-up call), synchronising the GPU."""
    f()
    best = float("inf")
    for _ in range(repeats):
        synchronize(device)
        t = time.perf_counter()
        f()
        synchronize(device)
        best = min(best, time.perf_counter() - t)
    return best


def peak_mb(device: torch.device, f: Callable[[], None]) -> float:
    """Peak GPU memory allocated while f runs, MB."""
    torch.cuda.reset_peak_memory_stats(device)
    f()
    return torch.cuda.max_memory_allocated(device) / 2**20


def render_rows(device: torch.device, backends: list[str]) -> list[str]:
    rows = []
    c2w, K = cameras(2, 128)
    c2w, K = c2w.to(device), K.to(device)
    for channels in (64, 300):
        params = [t.detach().to(device).requires_grad_(True) for t in scene(50_000, channels)]
        times = {}
        for backend in backends:

            def step(backend: str = backend, params: list[torch.Tensor] = params) -> None:
                out = render(*params, c2w, K, 128, 128, backend=backend)
                (out.values.sum() + out.alpha.sum()).backward()

            times[backend] = timed(device, step)
            peak = f", peak {peak_mb(device, step):.0f} MB" if device.type == "cuda" else ""
            rows.append(
                f"render fwd+bwd, 50k Gaussians, 2 x 128x128, {channels} ch, {backend}: "
                f"{times[backend] * 1e3:.1f} ms{peak}"
            )
        if "gsplat" in times:
            rows.append(f"  -> gsplat {times['torch'] / times['gsplat']:.1f}x faster than the torch backend")
    return rows


def sparse_rows(device: torch.device, backends: list[str]) -> list[str]:
    rows = []
    x = sites(50_000, 32)
    conv = SubMConv3d(32, 32, 3).to(device)
    features = x.features.to(device)
    times = {}
    for backend in backends:
        conv.backend = backend

        def step() -> None:
            x.coord_set.maps.clear()  # a new batch builds its kernel map
            feats = features.clone().requires_grad_(True)
            conv(x.replace(feats)).features.sum().backward()

        times[backend] = timed(device, step)
        rows.append(
            f"sparse conv fwd+bwd, {len(x.coords):,} voxels x 32 ch, k=3, {backend}: "
            f"{times[backend] * 1e3:.1f} ms"
        )
    if "spconv" in times:
        rows.append(f"  -> spconv {times['torch'] / times['spconv']:.1f}x faster than the torch backend")
    conv.backend = "torch"
    x.coord_set.maps.clear()

    def reused() -> None:  # the kernel map built once (on the CPU) and kept: the GEMMs alone
        feats = features.clone().requires_grad_(True)
        conv(x.replace(feats)).features.sum().backward()

    rows.append(f"  torch backend with its kernel map reused: {timed(device, reused) * 1e3:.1f} ms")
    return rows


def train_rate(store: Store, device: torch.device, steps: int, cuda_backends: bool, amp: bool) -> float:
    """Training steps/s of the small model at 128x96 renders (after 2 warm-up steps)."""
    torch.manual_seed(0)
    dataset = StoreDataset([store], DataConfig(width=128, height=96))
    stream = iter(dataset)
    samples = [next(stream)[1] for _ in range(steps + 2)]
    text_dim = samples[0].queries.shape[1]
    model = build_model("small", text_dim).to(device)
    task = PretrainTask([store], DataConfig(width=128, height=96))
    for module in model.modules():
        if isinstance(module, SubMConv3d | SparseConv3d | SparseInverseConv3d):
            module.backend = "spconv" if cuda_backends else "torch"
    optimiser = torch.optim.AdamW(model.parameters(), lr=1e-4)
    generator = torch.Generator().manual_seed(0)
    real_render = objective.render
    backend = "gsplat" if cuda_backends else "torch"
    objective.render = lambda *a, **k: real_render(*a, **{**k, "backend": backend})
    try:
        for s, sample in enumerate(samples):
            if s == 2:
                synchronize(device)
                start = time.perf_counter()
            batch = collate([sample]).to(device)
            terms, _ = batch_loss(model, batch, task, LossWeights(), generator, amp)
            optimiser.zero_grad()
            terms["total"].backward()
            optimiser.step()
        synchronize(device)
        return steps / (time.perf_counter() - start)
    finally:
        objective.render = real_render


def train_rows(store: Store, device: torch.device, steps: int, with_cuda_backends: bool) -> list[str]:
    rows = []
    rates = {}
    for cuda_backends in (False, True) if with_cuda_backends else (False,):
        for amp in (False, True) if device.type == "cuda" else (False,):
            engines = "gsplat + spconv" if cuda_backends else "torch backends"
            name = f"{engines}, {'bf16' if amp else 'fp32'}"
            rates[name] = train_rate(store, device, steps, cuda_backends, amp)
            rows.append(f"training, small model, 128x96 renders, {name}: {rates[name]:.2f} steps/s")
    base = rates["torch backends, fp32"]
    for name, rate in rates.items():
        if name != "torch backends, fp32":
            rows.append(f"  -> {name}: {rate / base:.2f}x the torch backends in fp32")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--store", type=Path, default=None)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--markdown", type=Path, default=None, help="Also write the rows to this file.")
    args = parser.parse_args()
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        print("bench_gpu: no CUDA device; nothing to measure (use --device cpu for a dry run)")
        return
    cuda = device.type == "cuda"
    render_backends = ["torch", "gsplat"] if cuda and gsplat_available() else ["torch"]
    sparse_backends = ["torch", "spconv"] if cuda and spconv_backend.available() else ["torch"]
    name = torch.cuda.get_device_name(device) if cuda else "CPU"
    rows = [f"device {name}, torch {torch.__version__}, CUDA {torch.version.cuda}"]
    print(rows[0], flush=True)
    for make in (
        lambda: render_rows(device, render_backends),
        lambda: sparse_rows(device, sparse_backends),
    ):
        for row in make():
            print(row, flush=True)
            rows.append(row)
    if args.store is not None:
        both = len(render_backends) == 2 and len(sparse_backends) == 2
        for row in train_rows(Store.open(args.store), device, args.steps, both):
            print(row, flush=True)
            rows.append(row)
    if args.markdown is not None:
        args.markdown.write_text("".join(f"    {r}\n" for r in rows))


if __name__ == "__main__":
    main()
