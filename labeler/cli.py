"""`liftgs-label SCANS... --sam BUNDLE --clip BUNDLE --out STORE [--captioner BUNDLE_OR_URL]`: SAM + CLIP
pseudo-labels (and segment captions) into the store."""

from __future__ import annotations

import functools
import json
import sys

import click

from liftgs.labeler.captioner import CaptionerError, ServerOptions
from liftgs.labeler.cli_options import ray_options, ray_options_from, run_stage
from liftgs.labeler.jobs import LabelSummary, bundle_settings, label_scenes
from liftgs.labeler.label import LabelOptions
from liftgs.labeler.scans import LAYOUTS, ScanError
from liftgs.schemas.bundles import BundleError
from liftgs.schemas.cpu import keep_freed_memory
from liftgs.schemas.store import StoreError


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("scans", nargs=-1, type=click.Path(exists=True, file_okay=False))
@click.option("--sam", "sam_dir", required=True, type=click.Path(file_okay=False), help="SAM bundle folder.")
@click.option(
    "--clip", "clip_dir", required=True, type=click.Path(file_okay=False), help="CLIP bundle folder."
)
@click.option("--out", "out", type=click.Path(file_okay=False), help="Store to write into.")
@click.option(
    "--frame-stride", type=click.IntRange(min=1), default=1, show_default=True, help="Label every k-th frame."
)
@click.option("--shard", default=None, help="I/N: label only this deterministic share of the scenes.")
@click.option("--providers", type=click.Choice(["cpu", "cuda"]), default="cpu", show_default=True)
@click.option(
    "--threads",
    type=click.IntRange(min=0),
    default=0,
    show_default=True,
    help="onnxruntime intra-op threads (0: the cores this process may use: its CPU affinity capped by a "
    "cgroup quota, or LIFTGS_THREADS).",
)
@click.option("--on-error", type=click.Choice(["skip", "fail"]), default="skip", show_default=True)
@click.option(
    "--config",
    "config_path",
    default=None,
    type=click.Path(dir_okay=False, exists=True),
    help="JSON file overriding labeler/configs/label.json.",
)
@click.option(
    "--set",
    "overrides",
    multiple=True,
    metavar="KEY=VALUE",
    help="Override one setting, e.g. --set amg.points_per_side=16 (repeatable).",
)
@click.option("--layout", type=click.Choice(sorted(LAYOUTS)), default=None, help="Override layout detection.")
@click.option("--overwrite", is_flag=True, help="Label scenes again even when their labels are committed.")
@ray_options(gpus=True)
@click.option(
    "--captioner",
    default=None,
    metavar="BUNDLE_OR_URL",
    help="Caption every segment (paper Sec. 4.6): a Hugging Face image-to-text ONNX export folder, or the "
    "base URL of an OpenAI-compatible chat-completions server (http://host:8000/v1: vLLM, llama.cpp, "
    "Ollama, TGI; a bearer token from $LIFTGS_CAPTIONER_API_KEY).",
)
@click.option("--captioner-model", default="", help="Server model name (default: the first it lists).")
@click.option(
    "--captioner-concurrency", type=click.IntRange(min=1), default=4, show_default=True,
    help="Server requests in flight.",
)  # fmt: skip
@click.option(
    "--captioner-retries", type=click.IntRange(min=0), default=4, show_default=True,
    help="Retries of a failed server request (exponential backoff from 1 s).",
)  # fmt: skip
@click.option(
    "--captioner-timeout", type=click.FloatRange(min=0.1), default=120.0, show_default=True,
    help="Seconds per server request.",
)  # fmt: skip
@click.option(
    "--print-bundle",
    is_flag=True,
    help="Print the settings the bundles are used with (inferred where a folder has no bundle.json), as "
    "bundle.json files to save, and exit; SCANS and --out are not needed.",
)
def main(
    scans: tuple[str, ...],
    sam_dir: str,
    clip_dir: str,
    out: str,
    frame_stride: int,
    shard: str | None,
    providers: str,
    threads: int,
    on_error: str,
    config_path: str | None,
    overrides: tuple[str, ...],
    layout: str | None,
    overwrite: bool,
    ray_address: str | None,
    ray_actors: int,
    ray_cpus: float,
    ray_retries: int,
    ray_scene_timeout: float,
    ray_gpus: float,
    captioner: str | None,
    captioner_model: str,
    captioner_concurrency: int,
    captioner_retries: int,
    captioner_timeout: float,
    print_bundle: bool,
) -> None:
    """Label SCANS (scan folders, or folders of them) with the SAM and CLIP bundles into STORE.

    Resumable: scenes whose labels are committed are skipped; a killed run leaves no partial scene.

    \b
    Exit status:
      0  every scene asked for was labeled, already done or being labeled by another process,
         or some were and the rest failed (the summary names each failed scene and why)
      1  every scene that needed labeling failed (unreadable scans, a captioner that answered
         nothing, a lock lost to another writer, given up on Ray); a write failed (disk full,
         permissions); or a scan could not be read under --on-error fail
      2  bad arguments, config, bundles or store: nothing was labeled"""
    keep_freed_memory()  # schemas.cpu: freed tensors' pages are reused, not faulted in again
    if print_bundle:
        try:
            click.echo(json.dumps(bundle_settings(sam_dir, clip_dir, providers, threads), indent=2))
        except BundleError as exc:
            click.echo(f"liftgs-label: {exc}", err=True)
            sys.exit(2)
        return
    if not scans or not out:
        raise click.UsageError("SCANS and --out are required (unless --print-bundle)")

    def job() -> LabelSummary:
        ray = ray_options_from(ray_address, ray_actors, ray_cpus, ray_retries, ray_scene_timeout, ray_gpus)
        options = LabelOptions(
            frame_stride=frame_stride,
            on_error=on_error,  # type: ignore[arg-type]
            overwrite=overwrite,
            layout=layout,
            providers=providers,
            threads=threads,
            captioner=captioner,
            server=ServerOptions(
                captioner_model, captioner_concurrency, captioner_retries, captioner_timeout
            ),
        )
        return label_scenes(
            list(scans),
            out,
            sam_dir,
            clip_dir,
            options,
            shard=shard,
            config_path=config_path,
            overrides=overrides,
            ray=ray,
            log=functools.partial(click.echo, err=True),
        )

    run_stage("liftgs-label", job, (ValueError, BundleError, ScanError, StoreError, CaptionerError))


if __name__ == "__main__":
    main()
