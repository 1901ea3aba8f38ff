"""Measure the stub CLIP's per-category silhouette Gaussians (labeler.stubs.clip.SILHOUETTES) on ground-truth
instance crops of liftgs-synth rooms, and how often the resulting classifier is right; with --captioner,
the stub captioner's (labeler.stubs.captioner.CAPTION_SILHOUETTES) on its prompt images instead.

Every instance of a frame with at least --min-pixels pixels is cropped as the labeler crops segments
(labeler.segments.segment_crop, 10% margin, background blanked), resized to the CLIP input as the image
tower does (ClipImageTower.preprocess), thresholded to its silhouette as the stub's image tower does, and
summarised by silhouette_stats. Per category: the mean and std of those statistics (stds floored at 0.1),
printed as the SILHOUETTES table; then the top-1 accuracy of the diagonal Gaussians on the same crops and,
with --check, on other rooms. The rooms are the learning benchmark's (12 frames at 320x240, 3 + seed % 8
objects; the stub's six first categories were calibrated on basic-style training seeds 0-11: this script
gives their 737 crops and their rows, to 0.01 where float rounding falls on a half, and 70% top-1 on them;
shelf, bottle and bowl on grounding-style seeds 0-23, `--style grounding --seeds 0-23`, 762 crops; the
whole table is 60% top-1 there). --captioner: every such instance is drawn as the captioner is shown a
segment (labeler.captioner.prompt.prompt_image, the default CaptionConfig, at the stub's 64-pixel input),
and the highlighted pixels of the inner half are the silhouette, as the stub captioner's encoder finds
them.

    .venv/bin/python scripts/measure_stub_silhouettes.py [--seeds 0-11] [--check 300-302] [--captioner]
        [--style grounding]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from liftgs.labeler.bundles import ClipImageTower  # noqa: E402
from liftgs.labeler.captioner.prompt import prompt_image  # noqa: E402
from liftgs.labeler.scans import open_scan  # noqa: E402
from liftgs.labeler.segments import segment_crop  # noqa: E402
from liftgs.labeler.stubs import captioner as stub_captioner  # noqa: E402
from liftgs.labeler.stubs.clip import SILHOUETTES, StubClipImage, export_clip_stub, silhouette_stats  # noqa: E402
from liftgs.labeler.synth.scan import read_ground_truth, scene_name, style_options, write_synthetic_scan  # noqa: E402
from liftgs.labeler.synth.style import STYLES, room_style  # noqa: E402
from liftgs.schemas.captions import CaptionConfig  # noqa: E402

# (frame [H,W,3] uint8, masks [N,H,W] bool, boxes [N,4] xyxy inclusive) -> [N,5] silhouette statistics
Silhouettes = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


def seed_range(text: str) -> list[int]:
    first, _, last = text.partition("-")
    return list(range(int(first), int(last or first) + 1))


def clip_silhouettes(tower: ClipImageTower) -> Silhouettes:
    """The stub CLIP image tower's silhouettes: crops as the labeler makes them, its own threshold."""
    stub = StubClipImage()

    def stats(color: np.ndarray, masks: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        crops = [segment_crop(color, m, b, 0.1) for m, b in zip(masks, boxes, strict=True)]
        pixels = torch.from_numpy(tower.preprocess(crops))
        rgb = (pixels * stub.std + stub.mean).clamp(0.0, 1.0)
        return silhouette_stats(rgb.sum(1) > 0.08).numpy()  # the stub's own silhouette threshold

    return stats


def caption_silhouettes(color: np.ndarray, masks: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """The stub captioner encoder's silhouettes: prompt images, its highlighted inner half."""
    config, side = CaptionConfig(), stub_captioner.SIDE
    images = np.stack([prompt_image(color, m, b, config, side) for m, b in zip(masks, boxes, strict=True)])
    # the bundle's preprocessor_config: rescale 1/255, normalise with mean 0.5, std 0.5
    pixels = (torch.from_numpy(images).permute(0, 3, 1, 2).float() / 255 - 0.5) / 0.5
    _, lit = stub_captioner.highlighted(pixels, config.highlight_alpha)
    return silhouette_stats(lit).numpy()


def room_stats(scan: Path, silhouettes: Silhouettes, min_pixels: int) -> tuple[np.ndarray, list[str]]:
    """([N,5] silhouette statistics, N category names) of every ground-truth instance of `scan`."""
    category = {i["instance_id"]: i["category"] for i in read_ground_truth(scan)["instances"]}
    stats, names = [], []
    reader = open_scan(scan)
    for record in reader.records:
        frame = reader.load(record)
        ids = [
            i
            for i in np.unique(frame.instance)
            if i in category and (frame.instance == i).sum() >= min_pixels
        ]
        if not ids:
            continue
        masks = np.stack([frame.instance == i for i in ids])
        boxes = []
        for mask in masks:
            ys, xs = np.nonzero(mask)
            boxes.append([xs.min(), ys.min(), xs.max(), ys.max()])
        stats.append(silhouettes(frame.color, masks, np.array(boxes)))
        names += [category[i] for i in ids]
    return (np.concatenate(stats) if stats else np.zeros((0, 5))), names


def accuracy(stats: np.ndarray, names: list[str], table: dict) -> float:
    if not table:  # a table not measured yet
        return float("nan")
    means = np.array([m for m, _ in table.values()])
    stds = np.array([s for _, s in table.values()])
    z = (stats[:, None] - means[None]) / stds[None]
    guess = np.array(list(table))[(-0.5 * (z**2).sum(-1)).argmax(1)]
    return float((guess == np.array(names)).mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=seed_range, default=seed_range("0-11"), help="Calibration rooms.")
    parser.add_argument("--check", type=seed_range, default=None, help="Rooms to score the table on.")
    parser.add_argument("--min-pixels", type=int, default=100)
    parser.add_argument("--scans", type=Path, default=None, help="Folder with the rooms (else synthesized).")
    parser.add_argument("--captioner", action="store_true", help="The stub captioner's table instead.")
    parser.add_argument(
        "--style", choices=list(STYLES), default="basic", help="Room style (labeler.synth.style) measured."
    )
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        if args.captioner:
            silhouettes, table_name = caption_silhouettes, "CAPTION_SILHOUETTES"
            stub_table = stub_captioner.CAPTION_SILHOUETTES
        else:
            export_clip_stub(work / "clip")
            silhouettes, table_name, stub_table = (
                clip_silhouettes(ClipImageTower(work / "clip")),
                "SILHOUETTES",
                SILHOUETTES,
            )

        def rooms(seeds: list[int]) -> tuple[np.ndarray, list[str]]:
            stats, names = [], []
            for seed in seeds:
                scan = (args.scans or work) / scene_name(seed)
                if not scan.exists():
                    options = style_options(room_style(args.style), 12, 320, 240, 3 + seed % 8)
                    write_synthetic_scan(scan, seed, options)
                s, n = room_stats(scan, silhouettes, args.min_pixels)
                stats.append(s)
                names += n
            return np.concatenate(stats), names

        stats, names = rooms(args.seeds)
        table = {}
        for name in room_style(args.style).categories:
            rows = stats[[n == name for n in names]].astype(np.float64)
            mean, std = rows.mean(0).round(2), np.maximum(rows.std(0), 0.1).round(2)
            table[name] = (tuple(float(v) for v in mean), tuple(float(v) for v in std))
        print(f"{len(names)} crops of {len(args.seeds)} rooms; {table_name} = {{")
        for name, (mean, std) in table.items():
            print(f'    "{name}": ({mean}, {std}),')
        print("}")
        print(
            f"top-1 on these crops: measured table {accuracy(stats, names, table):.3f}, "
            f"the stub's {accuracy(stats, names, stub_table):.3f}"
        )
        if args.check:
            check, check_names = rooms(args.check)
            ours, stub = accuracy(check, check_names, table), accuracy(check, check_names, stub_table)
            where = f"{len(check_names)} crops of rooms {args.check[0]}-{args.check[-1]}"
            print(f"top-1 on {where}: measured table {ours:.3f}, the stub's {stub:.3f}")


if __name__ == "__main__":
    main()
