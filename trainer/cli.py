"""`liftgs-train --store STORE [--store ...] --out RUN [--config FILE] [--steps N] [--resume | --overwrite]`.

Fine-tuning with 3D labels: `liftgs-train --finetune [--init RUN] --clip BUNDLE --store STORE --out RUN2
[--task instseg|refer|both] [--data-ratio R] [--refer FILE ...] [--categories FILE]`.

Data-parallel: `torchrun --nproc-per-node N -m liftgs.trainer.cli ...` (or `$(which liftgs-train)`)."""

from __future__ import annotations

import errno
import os
import sys
from dataclasses import replace
from pathlib import Path

import click

from liftgs.schemas.bundles import BundleError
from liftgs.schemas.cpu import keep_freed_memory
from liftgs.schemas.store import Store, StoreError
from liftgs.trainer.config import load_train_config
from liftgs.trainer.data.labeled import FinetuneConfig
from liftgs.trainer.train import TrainingDivergedError, train


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.option(
    "--store", "stores", multiple=True, required=True, type=click.Path(file_okay=False, exists=True)
)
@click.option(
    "--out", required=True, type=click.Path(file_okay=False), help="Run folder (checkpoint, scalars)."
)
@click.option("--config", "config_path", default=None, type=click.Path(dir_okay=False, exists=True))
@click.option("--steps", type=int, default=None, help="Total steps (overrides the config).")
@click.option("--model", type=click.Choice(["small", "paper"]), default=None, help="Model size.")
@click.option("--batch-size", type=int, default=None, help="Samples per step and rank.")
@click.option(
    "--text-queries/--no-text-queries",
    default=None,
    help="Seed one extra mask query from each text token (off: the paper's decoder; README 'Training').",
)
@click.option("--device", default=None, help="auto (CUDA when available), cpu, cuda, cuda:N.")
@click.option("--resume", is_flag=True, help="Continue from RUN/checkpoint.pt exactly.")
@click.option(
    "--overwrite", is_flag=True, help="Train again from the start into a RUN that has a checkpoint."
)
@click.option("--finetune", is_flag=True, help="Train with 3D labels (per-point ground truth), no rendering.")
@click.option("--init", default=None, type=click.Path(exists=True), help="Fine-tune from this run's weights.")
@click.option("--clip", default=None, type=click.Path(file_okay=False, exists=True), help="CLIP bundle.")
@click.option("--task", type=click.Choice(["instseg", "refer", "both"]), default=None)
@click.option("--data-ratio", type=float, default=None, help="Fraction of the labeled scenes (seeded).")
@click.option("--refer", multiple=True, type=click.Path(dir_okay=False, exists=True), help="ScanRefer JSON.")
@click.option("--categories", default=None, type=click.Path(dir_okay=False, exists=True))
def main(
    stores: tuple[str, ...],
    out: str,
    config_path: str | None,
    steps: int | None,
    model: str | None,
    batch_size: int | None,
    text_queries: bool | None,
    device: str | None,
    resume: bool,
    overwrite: bool,
    finetune: bool,
    init: str | None,
    clip: str | None,
    task: str | None,
    data_ratio: float | None,
    refer: tuple[str, ...],
    categories: str | None,
) -> None:
    """Train LIFT-GS with render supervision on the labeled, fused scenes of the stores (or, with
    --finetune, with their 3D ground truth)."""
    keep_freed_memory()  # schemas.cpu: freed tensors' pages are reused, not faulted in again
    try:
        config = load_train_config(config_path)
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--config") from None
    overrides = {
        "steps": steps,
        "model": model,
        "batch_size": batch_size,
        "text_queries": text_queries,
        "device": device,
    }
    config = replace(config, **{k: v for k, v in overrides.items() if v is not None})
    if finetune or config.finetune is not None:
        tune = config.finetune or FinetuneConfig()
        given = {"init": init, "clip": clip, "task": task, "data_ratio": data_ratio, "categories": categories}
        tune = replace(tune, **{k: v for k, v in given.items() if v is not None}, refer=refer or tune.refer)
        if not tune.clip:
            raise click.UsageError("--finetune needs --clip BUNDLE (the text tower embeds the queries)")
        config = replace(config, finetune=tune)
    try:
        opened = [Store.open(s, read_only=True) for s in stores]
        losses = train(opened, Path(out), config, resume=resume, overwrite=overwrite)
    except (StoreError, BundleError, ValueError) as exc:
        click.echo(f"liftgs-train: {exc}", err=True)
        sys.exit(2)
    except TrainingDivergedError as exc:
        click.echo(f"liftgs-train: {exc}", err=True)
        sys.exit(1)
    except OSError as exc:  # a run file (scalars, previews, config) could not be written: a full disk
        where = exc.filename or out
        click.echo(
            f"liftgs-train: {where}: {exc.strerror or exc}; the run's last checkpoint is intact: "
            f"{'free space' if exc.errno in (errno.ENOSPC, errno.EDQUOT) else 'fix the cause'} and rerun "
            "with --resume",
            err=True,
        )
        sys.exit(1)
    if os.environ.get("RANK", "0") != "0":  # under torchrun, rank 0 reports
        return
    if losses:
        click.echo(
            f"trained to step {config.steps}: loss {losses[0]:.3f} -> {losses[-1]:.3f}; checkpoint in "
            f"{Path(out) / 'checkpoint.pt'}, scalars in {Path(out) / 'scalars.csv'}"
        )
    else:
        click.echo(f"nothing to do: {out} is already at step {config.steps}")


if __name__ == "__main__":
    main()
