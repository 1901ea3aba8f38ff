"""`liftgs-synth --out DIR`: procedural rooms rendered to ScanNet-layout scans with ground truth."""

from __future__ import annotations

import time
from dataclasses import fields
from pathlib import Path

import click
from tqdm import tqdm

from liftgs.labeler.synth.palette import OBJECT_COLORS
from liftgs.labeler.synth.scan import SynthOptions, scene_name, write_synthetic_scan
from liftgs.labeler.synth.style import STYLES


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.option(
    "--out", "out", required=True, type=click.Path(file_okay=False), help="Folder to write scans into."
)
@click.option("--scenes", default=2, show_default=True, help="Number of rooms.")
@click.option("--seed", default=0, show_default=True, help="Room i uses seed + i.")
@click.option("--frames", default=SynthOptions.frames, show_default=True)
@click.option("--width", default=SynthOptions.width, show_default=True, help="Colour width.")
@click.option("--height", default=SynthOptions.height, show_default=True, help="Colour height.")
@click.option("--depth-width", default=SynthOptions.depth_width, show_default=True)
@click.option("--depth-height", default=SynthOptions.depth_height, show_default=True)
@click.option(
    "--objects",
    type=click.IntRange(1, len(OBJECT_COLORS)),
    default=SynthOptions.objects,
    show_default=True,
    help="Objects per room (colours repeat in a room only where the style lets them).",
)
@click.option(
    "--style",
    type=click.Choice(list(STYLES)),
    default="basic",
    show_default=True,
    help="Room style (labeler/synth/style.py): basic (colour tells objects apart), grounding (shared "
    "colours, supports, shaped rooms, shadows, hand-held camera, sensor faults; depth at half the colour "
    "resolution unless --depth-width/--depth-height say otherwise) or shifted (other shades and light).",
)
@click.option(
    "--depth-noise", default=0.0, show_default=True, help="Depth noise sigma (m) at 1 m, grows with z^2."
)
@click.option("--holes", default=0.0, show_default=True, help="Fraction of depth pixels dropped in blobs.")
def main(out: str, scenes: int, seed: int, **kwargs: object) -> None:
    """Write SCENES synthetic rooms as ScanNet exports (color/ depth/ pose/ intrinsic/ instance-filt/
    label-filt/) plus liftgs_gt.json (instances, categories, colours, 3D boxes), liftgs_refer.json
    (ScanRefer-style referring expressions) and mesh.ply."""
    names = {f.name for f in fields(SynthOptions)}
    scale, ctx = STYLES[str(kwargs["style"])].depth_scale, click.get_current_context()
    for key, colour in (("depth_width", "width"), ("depth_height", "height")):
        if scale != 1.0 and ctx.get_parameter_source(key) is click.core.ParameterSource.DEFAULT:
            kwargs[key] = round(int(str(kwargs[colour])) * scale)  # the style's depth resolution
    opts = SynthOptions(**{k: v for k, v in kwargs.items() if k in names})  # type: ignore[arg-type]
    start = time.perf_counter()
    for i in tqdm(range(scenes), desc="rooms", unit="room"):
        write_synthetic_scan(Path(out) / scene_name(seed + i), seed + i, opts)
    click.echo(
        f"wrote {scenes} scan(s) of {opts.frames} frames to {out} in {time.perf_counter() - start:.1f} s"
    )
