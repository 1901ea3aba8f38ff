"""Labeling on Ray actors against a plain run over the same scans, with the stub models and with the
real-signature random-weight models of bench_label.py (about a second per frame of encoder here).

Prints per configuration: frames/s over the whole run (wall clock, Ray start-up and actor start-up
included), frames/s per worker while labeling, the share of labeling time inside model calls, and the
ratio of the run's throughput to the plain run measured in the same invocation.

    .venv/bin/python benchmarks/bench_ray.py [--scenes 4] [--frames 3] [--points-per-side 32]
        [--skip-real | --skip-stubs]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_label import export_realistic_sam  # noqa: E402

from liftgs.labeler.jobs import LabelSummary, label_scenes  # noqa: E402
from liftgs.labeler.label import LabelOptions  # noqa: E402
from liftgs.labeler.ray_runner import RayOptions, require_ray  # noqa: E402
from liftgs.labeler.stubs.build import build_stubs  # noqa: E402
from liftgs.labeler.synth.scan import SynthOptions, write_synthetic_scan  # noqa: E402


def measure(summary: LabelSummary) -> dict[str, float]:
    done = summary.scenes.done
    labeled = sum(s.labeled for s in done)
    busy = sum(s.total_s for s in done)
    return {
        "frames": labeled,
        "wall_fps": labeled / summary.seconds,
        "worker_fps": labeled / busy if busy else 0.0,
        "model_share": sum(s.model_s for s in done) / busy if busy else 0.0,
    }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--frames", type=int, default=3)
    parser.add_argument("--points-per-side", type=int, default=32)
    models_shown = parser.add_mutually_exclusive_group()
    models_shown.add_argument("--skip-real", action="store_true", help="only the stub models")
    models_shown.add_argument(
        "--skip-stubs",
        action="store_true",
        help="only the real-signature models (make bench: the README's row; the stub rows are a third of "
        "the run)",
    )
    args = parser.parse_args()
    ray = require_ray()
    work = Path(tempfile.mkdtemp(prefix="liftgs-bench-ray-"))
    scans = work / "scans"
    for i in range(args.scenes):
        write_synthetic_scan(scans / f"room{i}", 900 + i, SynthOptions(frames=args.frames))
    stubs = build_stubs(work / "stubs")
    models = [] if args.skip_stubs else [("stub models", stubs["sam-batched"])]
    if not args.skip_real:
        models.append(("real-signature models", export_realistic_sam(work / "sam-real", batched=True)))
    overrides = (f"amg.points_per_side={args.points_per_side}",)
    configs = [
        ("plain run, 2 threads", None, 2),
        ("ray, 1 actor x 2 CPUs", RayOptions(actors=1, num_cpus=2), 2),
        ("ray, 2 actors x 1 CPU", RayOptions(actors=2, num_cpus=1), 1),
    ]
    print(
        f"labeling {args.scenes} scenes x {args.frames} frames of 640x480, {args.points_per_side}^2 prompts, "
        "2 cores (a local Ray cluster started once, not counted)"
    )
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        for name, sam in models:
            print(f"{name}:")
            reference = None
            for k, (label, options, threads) in enumerate(configs):
                summary = label_scenes(
                    [str(scans)],
                    work / f"{name[:4]}-{k}.zarr",
                    sam,
                    stubs["clip"],
                    LabelOptions(threads=threads),
                    overrides=overrides,
                    ray=options,
                )
                row = measure(summary)
                reference = reference or row["wall_fps"]
                print(
                    f"  {label:<24} {row['wall_fps']:.3f} frames/s wall ({row['wall_fps'] / reference:.2f}x "
                    f"plain), {row['worker_fps']:.3f} frames/s per worker, "
                    f"{100 * row['model_share']:.1f}% of labeling time in model calls"
                )
    finally:
        ray.shutdown()


if __name__ == "__main__":
    main()
