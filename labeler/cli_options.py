"""What liftgs-label and liftgs-fuse share: the `--ray` options (click decorators, and their RayOptions) and
how a stage job's outcome becomes a message and an exit status (`run_stage`)."""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any, NoReturn, Protocol

import click

from liftgs.labeler.driver import DriverSummary, SceneFailedError, SceneWriteError
from liftgs.labeler.ray_runner import SCENE_TIMEOUT_S, RayOptions

JOIN_OR_LOCAL = "local-or-running"  # `--ray` without an address


# the settings after --ray: flag, click type, default, help
RAY_SETTINGS = (
    ("--ray-actors", click.IntRange(min=0), 0, "Worker actors (0: as many as the cluster's CPUs/GPUs hold)."),
    ("--ray-cpus", click.FloatRange(min=0), 1.0, "CPUs per actor (fractions allowed)."),
    ("--ray-retries", click.IntRange(min=0), 2, "Further tries of a scene whose worker died or failed."),
    (
        "--ray-scene-timeout",
        click.FloatRange(min=0),
        SCENE_TIMEOUT_S,
        "Seconds one try of a scene may take; then its actor is killed and the scene retried (counts as a "
        "try; 0: no limit).",
    ),
)
RAY_GPUS = (
    "--ray-gpus",
    click.FloatRange(min=0),
    0.0,
    "GPUs per actor (0.5: two actors share a GPU); > 0 uses the CUDA provider.",
)


def ray_options(*, gpus: bool) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Add --ray [ADDRESS], --ray-actors, --ray-cpus, --ray-retries (and --ray-gpus when `gpus`)."""
    address = click.option(
        "--ray",
        "ray_address",
        is_flag=False,
        flag_value=JOIN_OR_LOCAL,
        default=None,
        metavar="[ADDRESS]",
        help="Run the scenes as Ray actors: alone, on the cluster this machine runs (`ray start`) or "
        "else a local one; 'auto' requires a running cluster; or a cluster address (head:6379, "
        "ray://head:10001). Needs the [ray] extra.",
    )
    settings = [
        click.option(flag, type=kind, default=default, show_default=True, help=text)
        for flag, kind, default, text in (*RAY_SETTINGS, *([RAY_GPUS] if gpus else []))
    ]

    def decorate(command: Callable[..., Any]) -> Callable[..., Any]:
        for option in reversed([address, *settings]):
            command = option(command)
        return command

    return decorate


def ray_options_from(
    ray_address: str | None,
    ray_actors: int,
    ray_cpus: float,
    ray_retries: int,
    ray_scene_timeout: float = SCENE_TIMEOUT_S,
    ray_gpus: float = 0.0,
) -> RayOptions | None:
    """The RayOptions the --ray options ask for; None without --ray (ValueError for impossible shares)."""
    if ray_address is None:
        return None
    return RayOptions(
        address=None if ray_address == JOIN_OR_LOCAL else ray_address,
        actors=ray_actors,
        num_cpus=ray_cpus,
        num_gpus=ray_gpus,
        max_retries=ray_retries,
        scene_timeout=ray_scene_timeout,
    )


class StageSummary(Protocol):
    scenes: DriverSummary[Any]

    def text(self) -> str: ...


def run_stage(tool: str, job: Callable[[], StageSummary], bad_input: tuple[type[Exception], ...]) -> NoReturn:
    """Run a stage job for its CLI and exit: its summary and the scenes' exit status (labeler.driver);
    status 2 for `bad_input` (nothing ran), 1 for a scene that failed under --on-error fail or a write
    that failed (disk full, permissions): committed scenes are intact either way."""
    try:
        summary = job()
    except bad_input as exc:
        click.echo(f"{tool}: {exc}", err=True)
        sys.exit(2)
    except SceneFailedError as exc:
        click.echo(f"{tool}: {exc} (--on-error fail); committed scenes are intact", err=True)
        sys.exit(1)
    except SceneWriteError as exc:
        click.echo(f"{tool}: {exc}", err=True)
        sys.exit(1)
    click.echo(summary.text())
    sys.exit(summary.scenes.exit_code())
