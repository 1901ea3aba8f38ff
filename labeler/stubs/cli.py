"""`liftgs-stubs --out DIR`: stub SAM, CLIP and captioner bundles for tests and the demo (see
labeler.stubs.build)."""

from __future__ import annotations

from pathlib import Path

import click

from liftgs.labeler.stubs.build import build_stubs


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.option(
    "--out", required=True, type=click.Path(file_okay=False), help="Folder to write the bundles into."
)
def main(out: str) -> None:
    """Write stub SAM (batch-1 and batched decoder), CLIP and captioner bundles with the signatures and
    layouts of real exports."""
    for name, folder in build_stubs(Path(out)).items():
        files = ", ".join(sorted(p.name for p in folder.iterdir()))
        click.echo(f"{name:<12} {folder}  ({files})")
