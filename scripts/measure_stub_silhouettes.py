"""Measure the stub CLIP's per-category silhouette Gaussians (labeler.stubs.clip.SILHOUETTES) on ground-truth
instance crops of liftgs-synth rooms, and how often the resulting classifier is right.

Every instance of a frame with at least --min-pixels pixels is cropped as the labeler crops segments
(labeler.segments.segment_crop, 10% margin, background blanked), resized to the CLIP input as the image
tower does (ClipImageTower.preprocess), thresholded to its silhouette as the stub's image tower does, and
summarised by silhouette_stats. Per category: the mean and std of those statistics (stds floored at 0.1),
printed as the SILHOUETTES table; then the top-1 accuracy of the diagonal Gaussians on the same crops and,
with --check, on other rooms. The rooms are the learning benchmark's (12 frames at 320x240, 3 + seed % 8
objects; the stub was calibrated on training seeds 0-11: this script gives its 737 crops and its table,
to 0.01 where float rounding falls on a half, and 70% top-1 on them).

    .venv/bin/python scripts/measure_stub_silhouettes.py [--seeds 0-11] [--check 300-302]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from labeler.bundles import ClipImageTower  # noqa: E402
from labeler.scans import open_scan  # noqa: E402
from labeler.segments import segment_crop  # noqa: E402
from labeler.stubs.clip import SILHOUETTES, StubClipImage, export_clip_stub, silhouette_stats  # noqa: E402
from labeler.synth.room import OBJECT_CATEGORIES  # noqa: E402
from labeler.synth.scan import SynthOptions, read_ground_truth, scene_name, write_synthetic_scan  # noqa: E402


def seed_range(text: str) -> list[int]:
    first, _, last = text.partition("-")
    return list(range(int(first), int(last or first) + 1))


def room_stats(scan: Path, tower: ClipImageTower, min_pixels: int) -> tuple[np.ndarray, list[str]]:
    """([N,5] silhouette statistics, N category names) of every ground-truth instance crop of `scan`."""
    category = {i["instance_id"]: i["category"] for i in read_ground_truth(scan)["instances"]}
    stub = StubClipImage()
    stats, names = [], []
    reader = open_scan(scan)
    for record in reader.records:
        frame = reader.load(record)
        ids = [
            i
            for i in np.unique(frame.instance)
            if i in category and (frame.instance == i).sum() >= min_pixels
        ]
        crops = []
        for i in ids:
            ys, xs = np.nonzero(frame.instance == i)
            box = np.array([xs.min(), ys.min(), xs.max(), ys.max()])
            crops.append(segment_crop(frame.color, frame.instance == i, box, 0.1))
        if not crops:
            continue
        pixels = torch.from_numpy(tower.preprocess(crops))
        rgb = (pixels * stub.std + stub.mean).clamp(0.0, 1.0)
        stats.append(silhouette_stats(rgb.sum(1) > 0.08).numpy())  # the stub's own silhouette threshold
        names += [category[i] for i in ids]
    return (np.concatenate(stats) if stats else np.zeros((0, 5))), names


def accuracy(stats: np.ndarray, names: list[str], table: dict) -> float:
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
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        export_clip_stub(work / "clip")
        tower = ClipImageTower(work / "clip")

        def rooms(seeds: list[int]) -> tuple[np.ndarray, list[str]]:
            stats, names = [], []
            for seed in seeds:
                scan = (args.scans or work) / scene_name(seed)
                if not scan.exists():
                    options = SynthOptions(frames=12, width=320, height=240, objects=3 + seed % 8)
                    write_synthetic_scan(scan, seed, options)
                s, n = room_stats(scan, tower, args.min_pixels)
                stats.append(s)
                names += n
            return np.concatenate(stats), names

        stats, names = rooms(args.seeds)
        table = {}
        for name in OBJECT_CATEGORIES:
            rows = stats[[n == name for n in names]].astype(np.float64)
            mean, std = rows.mean(0).round(2), np.maximum(rows.std(0), 0.1).round(2)
            table[name] = (tuple(float(v) for v in mean), tuple(float(v) for v in std))
        print(f"{len(names)} crops of {len(args.seeds)} rooms; SILHOUETTES = {{")
        for name, (mean, std) in table.items():
            print(f'    "{name}": ({mean}, {std}),')
        print("}")
        print(
            f"top-1 on these crops: measured table {accuracy(stats, names, table):.3f}, "
            f"the stub's {accuracy(stats, names, SILHOUETTES):.3f}"
        )
        if args.check:
            check, check_names = rooms(args.check)
            ours, stub = accuracy(check, check_names, table), accuracy(check, check_names, SILHOUETTES)
            where = f"{len(check_names)} crops of rooms {args.check[0]}-{args.check[-1]}"
            print(f"top-1 on {where}: measured table {ours:.3f}, the stub's {stub:.3f}")


if __name__ == "__main__":
    main()
