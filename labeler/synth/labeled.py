"""Synthetic rooms straight into a store: synthesize, pseudo-label and fuse each (the benchmarks' and the
learning tests' data; the demo runs the same stages one by one with its own reporting)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from liftgs.labeler.bundles import ClipImageTower, SamBundle
from liftgs.labeler.captioner import SegmentCaptions
from liftgs.labeler.config import load_label_config
from liftgs.labeler.fusion.fuse import FuseOptions, fuse_scan
from liftgs.labeler.fusion.write import write_points_part
from liftgs.labeler.label import LabelOptions, label_scan
from liftgs.labeler.scans import open_scan
from liftgs.labeler.synth.scan import scene_name, style_options, write_synthetic_scan
from liftgs.labeler.synth.style import BASIC, RoomStyle
from liftgs.schemas.store import Store


def labeled_rooms(
    store: Store,
    scans_dir: Path,
    seeds: list[int],
    sam: SamBundle,
    clip: ClipImageTower,
    objects: Callable[[int], int],
    fuse: FuseOptions | None = None,
    frame_stride: int = 2,
    stage: str = "synthetic",
    captions: SegmentCaptions | None = None,
    style: RoomStyle = BASIC,
) -> list[Path]:
    """For each room seed: a scan of 12 frames at 320x240 (depth at the style's share of that) in `style`
    with `objects(seed)` objects under `scans_dir`,
    labeled on every `frame_stride`-th frame (16x16 prompt grid; segments captioned with `captions` when
    given) and fused with `fuse` (default: whole-room chunks) into `store`.
    Returns the scan folders, in seed order."""
    config = load_label_config(overrides=["amg.points_per_side=16"])
    scans = []
    for seed in seeds:
        opts = style_options(style, 12, 320, 240, objects(seed))
        scan = write_synthetic_scan(scans_dir / scene_name(seed), seed, opts)
        label_scan(open_scan(scan), store, sam, clip, config, LabelOptions(frame_stride), captions=captions)
        reader = open_scan(scan)
        write_points_part(store, reader, fuse_scan(reader, fuse or FuseOptions()), stage)
        scans.append(scan)
    return scans
