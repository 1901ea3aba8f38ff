"""The options every command that runs a trained model on clouds shares (liftgs-query, liftgs-eval):
--device, --component-radius and --rebin, as one click decorator."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import click

from liftgs.inference.cleanup import COMPONENT_RADIUS, COMPONENT_RADIUS_HELP
from liftgs.schemas.voxel import REBIN_HELP


def model_run_options(command: Callable[..., Any]) -> Callable[..., Any]:
    """Add --device, --component-radius and --rebin (keyword arguments device, component_radius, rebin)."""
    for option in reversed(
        (
            click.option(
                "--device", default="auto", show_default=True, help="auto (CUDA if available), cpu, cuda[:N]."
            ),
            click.option(
                "--component-radius",
                type=click.FloatRange(min=0),
                default=COMPONENT_RADIUS,
                show_default=True,
                help=COMPONENT_RADIUS_HELP,
            ),
            click.option("--rebin", is_flag=True, help=REBIN_HELP),
        )
    ):
        command = option(command)
    return command
