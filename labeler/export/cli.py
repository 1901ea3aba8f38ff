"""`liftgs-export`: bundles from local checkpoints (labeler.export). Thin click layer."""

from __future__ import annotations

import warnings
from pathlib import Path

import click

from labeler.export.common import ExportError, Parity


def _report(out: Path, parity: Parity, notes: list[str]) -> None:
    for note in notes:
        click.echo(f"  {note}")
    click.echo(f"parity on a test image (tolerance {parity.tolerance:g}):")
    for line in parity.lines():
        click.echo(line)
    files = ", ".join(sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()))
    click.echo(f"wrote {out}: {files}")
    if not parity.ok:
        raise click.ClickException(f"{out}: the ONNX export differs from the torch model beyond tolerance")


def _run(export, source: Path, out: Path) -> None:  # type: ignore[no-untyped-def]
    if out.exists() and any(out.iterdir()):
        raise click.ClickException(f"{out}: exists and is not empty; name a new folder")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the tracer's notes on transformers' shape checks
        try:
            parity, notes = export(source, out)
        except ExportError as exc:
            raise click.ClickException(str(exc)) from None
    _report(out, parity, notes)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
def main() -> None:
    """Turn local checkpoints into bundles liftgs-label accepts (no download)."""


def _options(what: str):  # type: ignore[no-untyped-def]
    """--hf (a Hugging Face folder holding `what`) and --out, shared by the commands."""

    def decorate(command):  # type: ignore[no-untyped-def]
        command = click.option("--out", required=True, type=click.Path(file_okay=False, path_type=Path))(
            command
        )
        return click.option(
            "--hf",
            "hf",
            required=True,
            type=click.Path(exists=True, file_okay=False, path_type=Path),
            help=f"A Hugging Face {what} folder (config.json, weights; save_pretrained's layout).",
        )(command)

    return decorate


@main.command()
@_options("SamModel or Sam2Model")
def sam(hf: Path, out: Path) -> None:
    """SAM: vision_encoder.onnx + prompt_encoder_mask_decoder.onnx (the hubs' Transformers.js layout)."""
    from labeler.export.hf_sam import export_hf_sam

    _run(export_hf_sam, hf, out)


@main.command()
@_options("CLIPModel or SiglipModel (with its tokenizer.json)")
def clip(hf: Path, out: Path) -> None:
    """CLIP / SigLIP: vision_model.onnx + text_model.onnx + tokenizer (the hubs' Transformers.js layout)."""
    from labeler.export.hf_clip import export_hf_clip

    _run(export_hf_clip, hf, out)
