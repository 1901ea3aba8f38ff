"""The training loop: AdamW with warmup + cosine decay, gradient clipping, bf16 autocast on CUDA, atomic
checkpoints and exact resume (model, optimiser, scheduler, RNG states and the data position), scalars to
CSV (and TensorBoard when installed), preview PNGs, NaN stop, and data parallelism under torchrun (gloo on
CPU, NCCL on GPU; rank 0 writes checkpoints, logs and previews)."""

from __future__ import annotations

import csv
import gc
import math
import os
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from tqdm import tqdm

from liftgs.schemas.cpu import FairShare
from liftgs.schemas.store import Store, StoreError
from liftgs.schemas.validate import validate_store
from liftgs.trainer.checkpoint import (
    CHECKPOINT,
    RESUME_KEYS,
    CheckpointMeta,
    TrainingPosition,
    build_model,
    checkpoint_state,
    init_weights,
    load_state,
    load_weights,
    remove_stale_temporaries,
    save_atomic,
)
from liftgs.trainer.config import TrainConfig
from liftgs.trainer.data.dataset import voxel_size
from liftgs.trainer.devices import resolve_device
from liftgs.trainer.finetune import FinetuneTask
from liftgs.trainer.pretrain import PretrainTask
from liftgs.trainer.preview import write_preview
from liftgs.trainer.task import TrainingTask, batch_loss


class TrainingDivergedError(RuntimeError):
    """A non-finite loss: names the step, the batch's scenes and the last good checkpoint."""


class RunExistsError(ValueError):
    """The run folder already holds a checkpoint and neither resume nor overwrite was asked for."""


def make_task(stores: list[Store], config: TrainConfig) -> TrainingTask:
    """The task the config asks for: pretraining, or fine-tuning when `config.finetune` is set."""
    if config.finetune is None:
        return PretrainTask(stores, config.data)
    return FinetuneTask(stores, config.finetune, config.data.seed, config.data.augment)


def lr_factor(step: int, warmup: int, total: int) -> float:
    """Linear warmup to 1, then cosine decay to 0 at `total`."""
    if step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


def _keep(item: Any) -> Any:  # DataLoader collate_fn: samples are collated into batches by the loop
    return item


@dataclass(frozen=True)
class Ranks:
    """Where this process stands under torchrun: rank, world size, device, and whether this run
    initialised the process group (and so tears it down)."""

    rank: int
    world: int
    device: torch.device
    owns_group: bool

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def setup_ranks(device: str) -> Ranks:
    """Reads torchrun's RANK / WORLD_SIZE / LOCAL_RANK; joins the process group (NCCL on CUDA, gloo on
    CPU) when the world has more than one process."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    dev = resolve_device(device, local)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    owns = False
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
        owns = True
    return Ranks(rank, world, dev, owns)


def start_workers(loader: torch.utils.data.DataLoader) -> Iterator:
    """iter(loader), with the DataLoader's worker processes forked while the garbage collector ignores
    every object alive at the fork. A worker must never run the destructor of an object it inherited:
    an ONNX Runtime session left as garbage by earlier work destroys a condition variable that the fork
    copied mid-wait, and the worker hangs for good. Garbage is freed here first, in this process."""
    if loader.num_workers == 0:
        return iter(loader)
    gc.collect()
    gc.freeze()  # the workers inherit these objects in the permanent generation: never collected there
    try:
        return iter(loader)
    finally:
        gc.unfreeze()


def _check_in_sync(model: torch.nn.Module, ranks: Ranks) -> None:
    """Data parallelism keeps every rank's weights equal; a mismatch means something bypassed it."""
    checksum = torch.stack([p.detach().double().sum() for p in model.parameters()]).sum().reshape(1)
    gathered = [torch.zeros_like(checksum) for _ in range(ranks.world)]
    dist.all_gather(gathered, checksum)
    if any(not torch.equal(g, gathered[0]) for g in gathered):
        raise RuntimeError(f"ranks' weights diverged: parameter checksums {[g.item() for g in gathered]}")


class _Logs:
    """Rank 0's scalars.csv (appended on resume) and TensorBoard events (when tensorboard is installed).

    A resume continues from the checkpoint's step: rows a killed run wrote after its last checkpoint
    are dropped first (the resumed run writes those steps again)."""

    def __init__(self, out_dir: Path, resume: bool, step: int):
        path = out_dir / "scalars.csv"
        # step 0: no checkpoint yet, so whatever a killed run logged is redone (and it may lack its header)
        self.new = not path.exists() or not resume or step == 0
        if not self.new:
            _truncate_rows(path, step)
        self.file = open(path, "w" if self.new else "a", newline="")  # noqa: SIM115 - closed in close()
        self.writer: csv.DictWriter | None = None
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:  # tensorboard is optional
            self.board = None
        else:
            self.board = SummaryWriter(str(out_dir / "tensorboard"))

    def write(self, row: dict[str, float]) -> None:
        if self.writer is None:
            self.writer = csv.DictWriter(self.file, fieldnames=list(row))
            if self.new:
                self.writer.writeheader()
        self.writer.writerow(row)
        self.file.flush()
        if self.board is not None:
            for key, value in row.items():
                if key != "step":
                    self.board.add_scalar(key if key == "lr" else f"loss/{key}", value, int(row["step"]))

    def close(self) -> None:
        self.file.close()
        if self.board is not None:
            self.board.close()


def _truncate_rows(path: Path, step: int) -> None:
    """Keep the header and the complete rows of steps <= `step` of a scalars.csv (rewritten atomically;
    a row cut by a kill has no line end, and its step may be cut too: '1' of '12,...')."""
    with open(path, newline="") as f:  # as written: csv ends rows with \r\n, a text read would not keep it
        lines = f.read().splitlines(keepends=True)
    keep = lines[:1] + [
        line
        for line in lines[1:]
        if line.endswith("\n") and line.split(",", 1)[0].isdigit() and int(line.split(",", 1)[0]) <= step
    ]
    if len(keep) != len(lines):
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        with open(tmp, "w", newline="") as f:
            f.write("".join(keep))
        os.replace(tmp, path)


def train(
    stores: list[Store],
    out_dir: Path,
    config: TrainConfig,
    resume: bool = False,
    progress: bool = True,
    overwrite: bool = False,
    until: int | None = None,
) -> list[float]:
    """Train for config.steps steps (counting those before a resume); returns this run's total losses
    (averaged over ranks). A run folder that already holds a checkpoint is continued with `resume`,
    started again with `overwrite`, and otherwise refused (RunExistsError), so a trained model is never
    replaced by accident. `until` stops (with a checkpoint) at that step of the same schedule: training
    in pieces with validation in between (early stopping) gives the run an uninterrupted one would."""
    existing = Path(out_dir) / CHECKPOINT
    if existing.exists() and not (resume or overwrite):
        raise RunExistsError(
            f"{existing}: this run folder already holds a checkpoint; pass --resume to continue it, "
            "--overwrite to train it again from the start, or choose another --out"
        )
    ranks = setup_ranks(config.device)
    previous = (
        torch.are_deterministic_algorithms_enabled(),
        torch.is_deterministic_algorithms_warn_only_enabled(),
    )
    if ranks.device.type == "cpu":
        # Accumulating index_put (the backward of every gather) adds with atomics across threads unless
        # deterministic algorithms are on; with them, CPU runs and resumed runs repeat bit for bit.
        torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        return _train(stores, out_dir, config, resume, progress, ranks, until)
    finally:
        torch.use_deterministic_algorithms(previous[0], warn_only=previous[1])
        if ranks.owns_group:
            dist.destroy_process_group()


def _check_stores(stores: list[Store]) -> None:
    """What the data pipeline reads must be what schemas.layout says, before step 1."""
    for store in stores:
        problems = validate_store(store)
        if problems:
            more = f" (and {len(problems) - 3} more)" if len(problems) > 3 else ""
            raise StoreError(
                f"{store.root}: not a valid store: {'; '.join(problems[:3])}{more}; liftgs-inspect lists them"
            )


@dataclass
class _Run:
    """What a training run carries from step to step: the task, the model (and its data-parallel
    wrapper `trained`), optimiser, schedule, pixel-sampling generator, the step and the data position
    (epoch, index) the loader continues from."""

    task: TrainingTask
    model: torch.nn.Module
    trained: torch.nn.Module
    optimiser: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    generator: torch.Generator
    voxel: float
    step: int = 0
    position: tuple[int, int] = (0, 0)


def _start_run(stores: list[Store], config: TrainConfig, ranks: Ranks, resume_from: Path | None) -> _Run:
    """The run at step 0 (the task's initial weights, if any), or as `resume_from` left it."""
    torch.manual_seed(config.seed)
    voxel = voxel_size(stores)  # the encoder voxelises at the size the clouds were fused at
    task = make_task(stores, config)
    model = build_model(config.model, task.text_dim, voxel, config.text_queries).to(ranks.device)
    optimiser = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimiser, lambda s: lr_factor(s, config.warmup, config.steps)
    )
    generator = torch.Generator().manual_seed(config.seed + ranks.rank)
    run = _Run(task, model, model, optimiser, scheduler, generator, voxel)
    if resume_from is not None:
        state = load_state(resume_from, ranks.device, RESUME_KEYS)
        load_weights(model, state, resume_from)
        saved = TrainingPosition.of(state)
        optimiser.load_state_dict(saved.optimiser)
        scheduler.load_state_dict(saved.scheduler)
        torch.set_rng_state(saved.torch_rng)
        run.step, run.position = CheckpointMeta.of(state).step, saved.position
        if saved.world == ranks.world:
            generator.set_state(saved.generators[ranks.rank])
        else:  # the same samples overall: each rank takes its share of those not yet seen
            run.position = (run.position[0], run.position[1] * saved.world // ranks.world)
    elif task.init is not None:
        init_weights(model, task.init, task.text_dim, voxel)
    if ranks.world > 1:
        ids = [ranks.device.index] if ranks.device.type == "cuda" else None
        run.trained = torch.nn.parallel.DistributedDataParallel(model, device_ids=ids)
    return run


def _samples(run: _Run, config: TrainConfig, ranks: Ranks) -> Iterator:
    """(position, sample) pairs of this rank's share of the task's data, from the run's position."""
    loader = torch.utils.data.DataLoader(
        run.task.dataset(ranks.rank, ranks.world, run.position),
        batch_size=None,
        collate_fn=_keep,
        num_workers=config.num_workers,
        persistent_workers=config.num_workers > 0,
        generator=torch.Generator().manual_seed(config.seed),  # workers' seeds; leaves the global RNG alone
    )
    return start_workers(loader)


def _optimise(
    run: _Run, batch: Any, config: TrainConfig, ranks: Ranks, last_checkpoint: Path
) -> tuple[dict[str, float], Any]:
    """One optimiser step on `batch`: its loss terms averaged over ranks (a non-finite one raises
    TrainingDivergedError on every rank) and the model's outputs (for previews)."""
    run.model.train()
    terms, outs = batch_loss(run.trained, batch, run.task, config.losses, run.generator, config.amp)
    logged = torch.stack([t.detach() for t in terms.values()])
    if ranks.world > 1:  # averaged for the logs; a NaN on any rank stops every rank
        dist.all_reduce(logged)
        logged /= ranks.world
    if not torch.isfinite(logged).all():
        last = last_checkpoint if last_checkpoint.exists() else "none yet"
        where = ", ".join(f"{r.scene} chunk {r.chunk}" for r in batch.refs)
        raise TrainingDivergedError(
            f"non-finite loss at step {run.step} on scene {where} (rank {ranks.rank}); "
            f"last good checkpoint: {last}"
        )
    run.optimiser.zero_grad()
    terms["total"].backward()
    torch.nn.utils.clip_grad_norm_(run.model.parameters(), config.grad_clip)
    run.optimiser.step()
    run.scheduler.step()
    run.step += 1
    return dict(zip(terms, logged.tolist(), strict=True)), outs


class _SideJobs:
    """What happens around the steps: the progress bar (loss, samples/s), rank 0's scalars and previews
    (every config.preview_every steps and step 1), and checkpoints every config.checkpoint_every steps
    and at the last step."""

    def __init__(
        self, out_dir: Path, config: TrainConfig, ranks: Ranks, run: _Run, resume: bool, progress: bool
    ) -> None:
        self.out_dir, self.config, self.ranks = out_dir, config, ranks
        self.checkpoint = out_dir / CHECKPOINT
        self.logs = _Logs(out_dir, resume, run.step) if ranks.is_main else None
        show = progress and ranks.is_main
        self.bar = tqdm(total=config.steps, initial=run.step, desc="train", unit="step", disable=not show)
        self.start, self.seen = time.perf_counter(), 0

    def after_step(
        self, run: _Run, values: dict[str, float], outs: Any, batch: Any, samples: int, stop: int
    ) -> None:
        step, config = run.step, self.config
        self.seen += samples * self.ranks.world
        rate = self.seen / (time.perf_counter() - self.start)
        self.bar.set_postfix(loss=f"{values['total']:.3f}", samples_s=f"{rate:.2f}")
        self.bar.update(1)
        if self.logs is not None:
            lr = run.scheduler.get_last_lr()[0]
            self.logs.write({"step": step, "lr": lr, **{k: round(v, 6) for k, v in values.items()}})
            if config.preview_every and (step % config.preview_every == 0 or step == 1):
                panel = run.task.preview(outs, batch)
                if panel is not None:
                    write_preview(self.out_dir / "previews" / f"step_{step:06d}.png", panel)
        if step % config.checkpoint_every == 0 or step == stop:
            _checkpoint(self.checkpoint, run, config, self.ranks)

    def close(self) -> None:
        self.bar.close()
        if self.logs is not None:
            self.logs.close()


def _train(
    stores: list[Store],
    out_dir: Path,
    config: TrainConfig,
    resume: bool,
    progress: bool,
    ranks: Ranks,
    until: int | None,
) -> list[float]:
    out_dir.mkdir(parents=True, exist_ok=True)
    if ranks.is_main:
        remove_stale_temporaries(out_dir)
    _check_stores(stores)
    checkpoint = out_dir / CHECKPOINT
    run = _start_run(stores, config, ranks, checkpoint if resume and checkpoint.exists() else None)
    samples = _samples(run, config, ranks)
    losses: list[float] = []
    side = _SideJobs(out_dir, config, ranks, run, resume, progress)
    # CPU threads follow the cores left free by other processes (schemas.cpu); restored at the end
    share = FairShare(share_of=ranks.world) if ranks.device.type == "cpu" else None
    threads_before = torch.get_num_threads()
    try:
        stop = config.steps if until is None else min(until, config.steps)
        while run.step < stop:
            if share is not None:
                share.follow_torch()
            items: list = []
            for _ in range(config.batch_size):
                run.position, sample = next(samples)
                items.append(sample)
            batch = run.task.collate(items).to(ranks.device)
            values, outs = _optimise(run, batch, config, ranks, checkpoint)
            losses.append(values["total"])
            side.after_step(run, values, outs, batch, len(items), stop)
        if ranks.world > 1:
            _check_in_sync(run.model, ranks)
    finally:
        side.close()
        torch.set_num_threads(threads_before)
    return losses


def _checkpoint(path: Path, run: _Run, config: TrainConfig, ranks: Ranks) -> None:
    """Rank 0 writes the checkpoint atomically, with every rank's pixel-sampling generator state."""
    generators = [run.generator.get_state()]
    if ranks.world > 1:
        generators = [None] * ranks.world
        dist.all_gather_object(generators, run.generator.get_state())
    if not ranks.is_main:
        return
    meta = CheckpointMeta(asdict(config), run.step, run.task.text_dim, run.voxel)
    resume = TrainingPosition(
        run.optimiser.state_dict(),
        run.scheduler.state_dict(),
        torch.get_rng_state(),
        generators,
        run.position,
        ranks.world,
    )
    save_atomic(path, checkpoint_state(run.model.state_dict(), meta, resume))
