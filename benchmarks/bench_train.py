"""Trainer benchmark on CPU: steps/s of the small config with the share of time in data, encoder,
decoder, rendering, losses and backward + optimiser; the same steps beside busy processes (one per
core, started and stopped here) as a ratio to the steps alone; the data pipeline alone in samples/s as a
ratio to the training step rate; and peak memory of the data pipeline when the store grows 10x.

    .venv/bin/python benchmarks/bench_train.py [--steps 8] [--width 128 --height 96]

The store: one synthetic room (24 frames at 320x240) labeled with the stub bundles, fused into 5 cm
training windows; the 10x store holds ten copies of that scene.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from neighbours import busy_neighbours  # noqa: E402  (benchmarks/neighbours.py)

import liftgs.trainer.objective as objective  # noqa: E402
from liftgs.labeler.bundles import ClipImageTower, SamBundle  # noqa: E402
from liftgs.labeler.config import load_label_config  # noqa: E402
from liftgs.labeler.fusion.fuse import FuseOptions, fuse_scan  # noqa: E402
from liftgs.labeler.fusion.write import write_points_part  # noqa: E402
from liftgs.labeler.label import LabelOptions, label_scan  # noqa: E402
from liftgs.labeler.scans import open_scan  # noqa: E402
from liftgs.labeler.stubs.build import build_stubs  # noqa: E402
from liftgs.labeler.synth.scan import SynthOptions, write_synthetic_scan  # noqa: E402
from liftgs.schemas.cpu import FairShare, available_cores, keep_freed_memory  # noqa: E402
from liftgs.schemas.store import Store  # noqa: E402
from liftgs.trainer.checkpoint import build_model  # noqa: E402
from liftgs.trainer.data.dataset import DataConfig, StoreDataset, collate  # noqa: E402
from liftgs.trainer.objective import LossWeights  # noqa: E402
from liftgs.trainer.pretrain import PretrainTask  # noqa: E402
from liftgs.trainer.task import batch_loss  # noqa: E402


def build_store(work: Path) -> Store:
    scan = write_synthetic_scan(work / "synth0000_00", 0, SynthOptions(frames=24, width=320, height=240))
    bundles = build_stubs(work / "bundles")
    store = Store.create(work / "store.zarr")
    sam, clip = SamBundle(bundles["sam-batched"]), ClipImageTower(bundles["clip"])
    config = load_label_config(overrides=["amg.points_per_side=16"])
    label_scan(open_scan(scan), store, sam, clip, config, LabelOptions(frame_stride=2))
    reader = open_scan(scan)
    write_points_part(store, reader, fuse_scan(reader, FuseOptions(window=6)), "bench")
    return store


def grow(store: Store, target: Path, copies: int) -> Store:
    """A store with `copies` copies of every scene of `store` (directory copies, manifest rows written)."""
    shutil.copytree(store.root, target)
    grown = Store.open(target)
    for name in store.scenes():
        for k in range(1, copies):
            shutil.copytree(grown.scene_dir(name), grown.scene_dir(f"{name}_copy{k}"))
    grown.recover()  # writes the copies' manifest rows
    return grown


class Timer:
    """Accumulates wall time per phase; wraps functions and module forwards."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)

    def wrap(self, name: str, fn):
        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds[name] += time.perf_counter() - t0

        return timed

    def hook(self, name: str, module: torch.nn.Module) -> None:
        starts: list[float] = []
        module.register_forward_pre_hook(lambda *_: starts.append(time.perf_counter()))
        module.register_forward_hook(
            lambda *_: self.seconds.__setitem__(name, self.seconds[name] + time.perf_counter() - starts.pop())
        )


def bench_steps(store: Store, data: DataConfig, steps: int) -> tuple[float, dict[str, float]]:
    """Training steps/s (after 2 warm-up steps) and seconds per phase per step; the threads follow the
    machine's load as the training loop's do (schemas.cpu.FairShare)."""
    torch.manual_seed(0)
    dataset = StoreDataset([store], data)
    samples = iter(dataset)
    text_dim = dataset.load(dataset.refs[0], 0, 0).queries.shape[1]
    model = build_model("small", text_dim)
    task = PretrainTask([store], data)
    optimiser = torch.optim.AdamW(model.parameters(), lr=1e-4)
    generator = torch.Generator().manual_seed(0)
    share, threads_before = FairShare(), torch.get_num_threads()
    timer = Timer()
    timer.hook("encoder", model.encoder)
    timer.hook("decoder", model.decoder)
    real_render, real_loss = objective.render, objective.sample_loss
    objective.render = timer.wrap("render", real_render)
    import liftgs.trainer.pretrain as pretrain_module

    pretrain_module.sample_loss = timer.wrap("render + losses", real_loss)
    try:
        for s in range(steps + 2):
            if s == 2:
                timer.seconds.clear()
                start = time.perf_counter()
            share.follow_torch()
            t0 = time.perf_counter()
            batch = collate([next(samples)[1]])
            timer.seconds["data"] += time.perf_counter() - t0
            terms, _ = batch_loss(model, batch, task, LossWeights(), generator)
            t0 = time.perf_counter()
            optimiser.zero_grad()
            terms["total"].backward()
            optimiser.step()
            timer.seconds["backward + optimiser"] += time.perf_counter() - t0
        wall = time.perf_counter() - start
    finally:
        objective.render, pretrain_module.sample_loss = real_render, real_loss
        torch.set_num_threads(threads_before)
    phases = dict(timer.seconds)
    phases["losses (matching, terms)"] = phases.pop("render + losses") - phases["render"]
    return steps / wall, {k: v / steps for k, v in phases.items()}


def bench_loaded(store: Store, data: DataConfig, steps: int) -> tuple[float, float, int]:
    """(steps/s alone, steps/s beside one busy process per available core, that count), measured one
    after the other in this run."""
    alone, _ = bench_steps(store, data, steps)
    count = available_cores()
    with busy_neighbours(count):
        loaded, _ = bench_steps(store, data, steps)
    return alone, loaded, count


def bench_data(store: Store, data: DataConfig, samples: int) -> float:
    dataset = StoreDataset([store], data)
    stream = iter(dataset)
    next(stream)
    t0 = time.perf_counter()
    for _ in range(samples):
        collate([next(stream)[1]])
    return samples / (time.perf_counter() - t0)


# VmHWM, not ru_maxrss: a child's ru_maxrss starts at its parent's RSS at fork, which exec does not reset
PEAK_SCRIPT = """
import sys
from itertools import islice
sys.path.insert(0, {root!r})
from liftgs.schemas.store import Store
from liftgs.trainer.data.dataset import DataConfig, StoreDataset
dataset = StoreDataset([Store.open({store!r})], DataConfig(width={w}, height={h}))
for _ in islice(iter(dataset), {n}):
    pass
hwm = next(line for line in open("/proc/self/status") if line.startswith("VmHWM"))
print(int(hwm.split()[1]) / 1024, len(dataset.refs))
"""


def peak_memory(store: Store, data: DataConfig, samples: int) -> tuple[float, int]:
    """(peak RSS in MiB of a process that streams `samples` samples, samples in the store's index)."""
    script = PEAK_SCRIPT.format(root=str(ROOT), store=str(store.root), w=data.width, h=data.height, n=samples)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True).stdout
    peak, refs = out.split()
    return float(peak), int(refs)


def main() -> None:
    keep_freed_memory()  # schemas.cpu: freed tensors' pages are reused, not faulted in again
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=8)
    parser.add_argument("--width", type=int, default=128)
    parser.add_argument("--height", type=int, default=96)
    args = parser.parse_args()
    data = DataConfig(width=args.width, height=args.height)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        t0 = time.perf_counter()
        store = build_store(work)
        print(f"store: 1 synthetic scene labeled and fused in {time.perf_counter() - t0:.0f} s")
        rate, phases = bench_steps(store, data, args.steps)
        step_time = 1 / rate
        print(
            f"\ntraining, small config, batch 1, {args.width}x{args.height}, "
            f"{torch.get_num_threads()} threads:"
        )
        print(f"  {rate:.2f} steps/s ({step_time:.2f} s/step)")
        for name, seconds in sorted(phases.items(), key=lambda kv: -kv[1]):
            print(f"  {name:28s} {seconds:7.3f} s/step  {100 * seconds / step_time:5.1f} %")
        alone, loaded, busy = bench_loaded(store, data, args.steps)
        print(
            f"\nbeside {busy} busy processes (one per core): {1 / loaded:.2f} s/step vs {1 / alone:.2f} "
            f"alone -> {alone / loaded:.2f}x the time (fair share about 2x, target <= 2.5x)"
        )
        data_rate = bench_data(store, data, 3 * args.steps)
        print(
            f"\ndata pipeline alone: {data_rate:.1f} samples/s = {data_rate / rate:.1f}x the step rate "
            "(target >= 5x)"
        )
        grown = grow(store, work / "store10.zarr", 10)
        small_peak, small_refs = peak_memory(store, data, 20)
        big_peak, big_refs = peak_memory(grown, data, 20)
        print(
            f"\npeak memory streaming 20 samples: {small_peak:.0f} MiB ({small_refs} samples indexed) vs "
            f"{big_peak:.0f} MiB on the 10x store ({big_refs} samples): ratio {big_peak / small_peak:.2f}"
        )


if __name__ == "__main__":
    main()
