"""`liftgs-export`: bundles from local checkpoints (labeler.export). Thin click layer."""

from __future__ import annotations

import warnings
from functools import partial
from pathlib import Path

import click

from liftgs.labeler.export.common import ExportError, Parity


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


@main.command()
@click.option(
    "--hf",
    "hf",
    type=click.Path(exists=True, file_okay=False, path_type=Path),
    help="A Hugging Face SamModel or Sam2Model folder (config.json, weights; save_pretrained's layout).",
)
@click.option(
    "--checkpoint",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="A segment-anything checkpoint (sam_vit_b/l/h_*.pth; read weights-only).",
)
@click.option("--out", required=True, type=click.Path(file_okay=False, path_type=Path))
def sam(hf: Path | None, checkpoint: Path | None, out: Path) -> None:
    """SAM: from --hf, vision_encoder.onnx + prompt_encoder_mask_decoder.onnx (the hubs' Transformers.js
    layout); from --checkpoint, encoder.onnx + decoder.onnx (segment-anything's own export)."""
    if (hf is None) == (checkpoint is None):
        raise click.UsageError("give one of --hf DIR or --checkpoint FILE")
    if hf is not None:
        from liftgs.labeler.export.hf_sam import export_hf_sam

        _run(export_hf_sam, hf, out)
    else:
        from liftgs.labeler.export.sam_checkpoint import export_sam_checkpoint

        _run(export_sam_checkpoint, checkpoint, out)


@main.command()
@click.option(
    "--hf",
    "hf",
    type=click.Path(exists=True, file_okay=False, path_type=Path),
    help="A Hugging Face CLIPModel or SiglipModel folder (config.json, weights, tokenizer.json).",
)
@click.option(
    "--open-clip",
    "open_clip",
    type=click.Path(exists=True, path_type=Path),
    help="An open_clip ViT checkpoint: a hub folder (open_clip_config.json + weights), or a .bin / .pt / "
    ".safetensors file (read weights-only) with --arch.",
)
@click.option(
    "--arch",
    help="With --open-clip: open_clip's model name (ViT-B-32, ViT-L-14-quickgelu, ...; read from an "
    "installed open_clip) or its model-config JSON file. Default: the folder's open_clip_config.json.",
)
@click.option(
    "--tokenizer",
    type=click.Path(exists=True, path_type=Path),
    help="With --open-clip: a tokenizer.json (or a folder with one). Default: OpenAI's BPE vocabulary "
    "from an installed open_clip.",
)
@click.option("--out", required=True, type=click.Path(file_okay=False, path_type=Path))
def clip(
    hf: Path | None, open_clip: Path | None, arch: str | None, tokenizer: Path | None, out: Path
) -> None:
    """CLIP / SigLIP: vision_model.onnx + text_model.onnx + tokenizer (the hubs' Transformers.js layout),
    from a Hugging Face folder (--hf) or an open_clip checkpoint (--open-clip, through transformers'
    CLIPModel, which is the same network)."""
    if (hf is None) == (open_clip is None):
        raise click.UsageError("give one of --hf DIR or --open-clip CHECKPOINT")
    if hf is not None:
        if arch or tokenizer:
            raise click.UsageError("--arch and --tokenizer go with --open-clip")
        from liftgs.labeler.export.hf_clip import export_hf_clip

        _run(export_hf_clip, hf, out)
    else:
        from liftgs.labeler.export.open_clip_checkpoint import export_open_clip

        _run(partial(export_open_clip, arch=arch, tokenizer=tokenizer), open_clip, out)
