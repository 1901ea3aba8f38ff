"""`liftgs-train --store STORE [--store ...] --out RUN [--config FILE] [--steps N] [--resume]`."""

from __future__ import annotations

import json
import sys
from dataclasses import fields, replace
from pathlib import Path

import click

from schemas.store import Store, StoreError
from trainer.data.dataset import DataConfig
from trainer.objective import LossWeights
from trainer.train import TrainConfig, TrainingDivergedError, train


def load_train_config(path: str | None) -> TrainConfig:
    """TrainConfig defaults, overridden by a JSON file ({"lr": ..., "data": {...}, "losses": {...}})."""
    config = TrainConfig()
    if path is None:
        return config
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise click.BadParameter(f"{path}: cannot read the config: {exc}") from None
    known = {f.name for f in fields(TrainConfig)}
    unknown = set(data) - known
    if unknown:
        raise click.BadParameter(f"{path}: unknown settings {sorted(unknown)} (known: {sorted(known)})")
    nested = {"data": DataConfig, "losses": LossWeights}
    for key, cls in nested.items():
        if key in data:
            data[key] = cls(**data[key])
    return replace(config, **data)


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
@click.option("--resume", is_flag=True, help="Continue from RUN/checkpoint.pt exactly.")
def main(
    stores: tuple[str, ...],
    out: str,
    config_path: str | None,
    steps: int | None,
    model: str | None,
    resume: bool,
) -> None:
    """Train LIFT-GS with render supervision on the labeled, fused scenes of the stores."""
    config = load_train_config(config_path)
    if steps is not None:
        config = replace(config, steps=steps)
    if model is not None:
        config = replace(config, model=model)
    try:
        opened = [Store.open(s) for s in stores]
        losses = train(opened, Path(out), config, resume=resume)
    except (StoreError, ValueError) as exc:
        click.echo(f"liftgs-train: {exc}", err=True)
        sys.exit(2)
    except TrainingDivergedError as exc:
        click.echo(f"liftgs-train: {exc}", err=True)
        sys.exit(1)
    if losses:
        click.echo(
            f"trained to step {config.steps}: loss {losses[0]:.3f} -> {losses[-1]:.3f}; checkpoint in "
            f"{Path(out) / 'checkpoint.pt'}, scalars in {Path(out) / 'scalars.csv'}"
        )
    else:
        click.echo(f"nothing to do: {out} is already at step {config.steps}")


if __name__ == "__main__":
    main()
