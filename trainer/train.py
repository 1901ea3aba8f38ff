"""The training loop: AdamW with warmup + cosine decay, gradient clipping, atomic checkpoints and exact
resume (model, optimiser, scheduler, RNG states and the data position), scalars to CSV, NaN stop."""

from __future__ import annotations

import csv
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from tqdm import tqdm

from schemas.store import Store
from trainer.data.dataset import DataConfig, StoreDataset
from trainer.model.lift_gs import LiftGS, ModelConfig, small_config
from trainer.objective import LossWeights, sample_loss

CHECKPOINT = "checkpoint.pt"


class TrainingDivergedError(RuntimeError):
    """A non-finite loss: names the step, the sample's scene and the last good checkpoint."""


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 1000
    lr: float = 1e-4
    weight_decay: float = 1e-4
    warmup: int = 100
    grad_clip: float = 1.0
    checkpoint_every: int = 100
    model: str = "small"  # "small" (CPU) or "paper"
    seed: int = 0
    data: DataConfig = field(default_factory=DataConfig)
    losses: LossWeights = field(default_factory=LossWeights)


def build_model(name: str, text_dim: int) -> LiftGS:
    if name == "small":
        return LiftGS(small_config(text_dim))
    if name == "paper":
        from trainer.model.decoder import DecoderConfig

        return LiftGS(ModelConfig(decoder=DecoderConfig(text_dim=text_dim), feature_dim=text_dim))
    raise ValueError(f"unknown model {name!r}; expected 'small' or 'paper'")


def lr_factor(step: int, warmup: int, total: int) -> float:
    """Linear warmup to 1, then cosine decay to 0 at `total`."""
    if step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


def _save_atomic(path: Path, state: dict) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def train(
    stores: list[Store], out_dir: Path, config: TrainConfig, resume: bool = False, progress: bool = True
) -> list[float]:
    """Train for config.steps steps (counting those before a resume); returns this run's total losses."""
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(config.seed)
    probe = StoreDataset(stores, config.data)
    text_dim = probe.load(probe.refs[0], 0, 0).queries.shape[1] if probe.refs else 0
    model = build_model(config.model, text_dim)
    optimiser = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimiser, lambda s: lr_factor(s, config.warmup, config.steps)
    )
    generator = torch.Generator().manual_seed(config.seed)
    step, position = 0, (0, 0)
    ckpt_path = out_dir / CHECKPOINT
    if resume and ckpt_path.exists():
        state = torch.load(ckpt_path, weights_only=False)
        model.load_state_dict(state["model"])
        optimiser.load_state_dict(state["optimiser"])
        scheduler.load_state_dict(state["scheduler"])
        torch.set_rng_state(state["torch_rng"])
        generator.set_state(state["generator"])
        step, position = state["step"], tuple(state["position"])
    dataset = StoreDataset(stores, config.data, start=position)
    samples = iter(dataset)
    losses: list[float] = []
    log_path = out_dir / "scalars.csv"
    new_log = not log_path.exists() or not resume
    with open(log_path, "w" if new_log else "a", newline="") as log:
        writer = None
        bar = tqdm(total=config.steps, initial=step, desc="train", unit="step", disable=not progress)
        start = time.perf_counter()
        while step < config.steps:
            position, sample = next(samples)
            model.train()
            out = model(sample.xyz, sample.rgb, torch.tensor([0, len(sample.xyz)]), [sample.queries])[0]
            terms = sample_loss(out, sample.views, sample.queries, config.losses, generator)
            total = terms["total"]
            if not torch.isfinite(total):
                last = ckpt_path if ckpt_path.exists() else "none yet"
                raise TrainingDivergedError(
                    f"non-finite loss at step {step} on scene {sample.ref.scene} chunk "
                    f"{sample.ref.chunk}; last good checkpoint: {last}"
                )
            optimiser.zero_grad()
            total.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
            optimiser.step()
            scheduler.step()
            step += 1
            losses.append(total.item())
            row = {
                "step": step,
                "lr": scheduler.get_last_lr()[0],
                **{k: round(v.item(), 6) for k, v in terms.items()},
            }
            if writer is None:
                writer = csv.DictWriter(log, fieldnames=list(row))
                if new_log:
                    writer.writeheader()
            writer.writerow(row)
            log.flush()
            bar.set_postfix(
                loss=f"{total.item():.3f}", samples_s=f"{len(losses) / (time.perf_counter() - start):.2f}"
            )
            bar.update(1)
            if step % config.checkpoint_every == 0 or step == config.steps:
                _save_atomic(
                    ckpt_path,
                    {
                        "model": model.state_dict(),
                        "optimiser": optimiser.state_dict(),
                        "scheduler": scheduler.state_dict(),
                        "torch_rng": torch.get_rng_state(),
                        "generator": generator.get_state(),
                        "step": step,
                        "position": list(position),
                        "config": asdict(config),
                        "text_dim": text_dim,
                    },
                )
        bar.close()
    return losses
