"""The paper's claims in miniature, on synthetic rooms with ground truth (`make bench-learning`):

(a) zero-shot text queries ("the red box", one per ground-truth object of the held-out rooms): mean mask
    IoU after pseudo-label pretraining (render supervision only) against the same model untrained;
(b) fine-tuning with 3D labels on 10/20/50/100% of the labeled training rooms, from scratch and from the
    pretrained model: instance mAP / AP50 and referential-grounding Acc@0.25 / 0.5 on the held-out rooms.

    .venv/bin/python benchmarks/bench_learning.py [--train-scenes 6 --eval-scenes 2 --pretrain-steps 150
        --finetune-steps 300 --out benchmarks/learning.json]

Stub SAM/CLIP bundles stand in for the real models (the stub CLIP knows colour and category words only,
not relations), everything is seeded; the script prints one table and writes the numbers as JSON. It
reports what it measures (about 40 minutes on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from evaluation.grounding import grounding_accuracy  # noqa: E402
from evaluation.instance_ap import average_precision, summarize  # noqa: E402
from evaluation.run import Expression, ground_expressions, predict_instances  # noqa: E402
from inference.query import embed_queries, load_model, run_model, select_masks  # noqa: E402
from labeler.bundles import ClipImageTower, SamBundle  # noqa: E402
from labeler.config import load_label_config  # noqa: E402
from labeler.fusion.fuse import FuseOptions, fuse_scan  # noqa: E402
from labeler.fusion.write import write_points_part  # noqa: E402
from labeler.label import label_scan  # noqa: E402
from labeler.scans import open_scan  # noqa: E402
from labeler.stubs.build import build_stubs  # noqa: E402
from labeler.synth.refer import REFER_FILE  # noqa: E402
from labeler.synth.room import CATEGORIES  # noqa: E402
from labeler.synth.scan import (  # noqa: E402
    SynthOptions,
    read_ground_truth,
    scene_name,
    write_synthetic_scan,
)
from schemas.categories import ROOM_SURFACES  # noqa: E402
from schemas.store import Store  # noqa: E402
from trainer.checkpoint import build_model  # noqa: E402
from trainer.data.dataset import DataConfig  # noqa: E402
from trainer.finetune import FinetuneConfig  # noqa: E402
from trainer.text_tower import ClipTextTower  # noqa: E402
from trainer.train import TrainConfig, train  # noqa: E402

RATIOS = (0.1, 0.2, 0.5, 1.0)
CLASSES = [c for c, n in CATEGORIES.items() if n not in ROOM_SURFACES]


def build_split(
    work: Path, name: str, seeds: range, sam: SamBundle, clip: ClipImageTower
) -> tuple[Store, list[Path]]:
    """Synthesize, label (every 2nd frame) and fuse (6-frame windows) the rooms of one split."""
    opts = SynthOptions(frames=12, width=320, height=240)
    scans = [write_synthetic_scan(work / "scans" / scene_name(i), i, opts) for i in seeds]
    store = Store.create(work / f"{name}.zarr")
    config = load_label_config(overrides=["amg.points_per_side=16"])
    for scan in scans:
        label_scan(open_scan(scan), store, sam, clip, config, frame_stride=2)
        reader = open_scan(scan)
        write_points_part(store, reader, fuse_scan(reader, FuseOptions(window=6)), {"stage": "bench"})
    return store, scans


def zero_shot_iou(model, clip: ClipTextTower, store: Store, scans: list[Path]) -> float:
    """Mean IoU over every ground-truth object of its query "the <colour> <category>"."""
    ious = []
    for scan in scans:
        cloud = store.scene(scan.name).chunk(0)
        objects = read_ground_truth(scan)["instances"]
        text = embed_queries(clip, [f"the {o['color']} {o['category']}" for o in objects])
        answers = select_masks(run_model(model, cloud.xyz, cloud.rgb, text).predictions[-1], text.spans)
        for o, a in zip(objects, answers, strict=True):
            target = cloud.gt_instance == o["instance_id"]
            ious.append((a.mask & target).sum() / max((a.mask | target).sum(), 1))
    return float(np.mean(ious))


def evaluate(model, clip: ClipTextTower, store: Store, scans: list[Path]) -> dict:
    names = dict(CATEGORIES)
    per_scene, results = [], []
    for scan in scans:
        cloud = store.scene(scan.name).chunk(0)
        per_scene.append(
            (cloud.gt_instance, cloud.gt_label, predict_instances(model, clip, cloud, CLASSES, names))
        )
        rows = json.loads((scan / REFER_FILE).read_text())
        expressions = [Expression(r["scene_id"], r["object_id"], r["description"]) for r in rows]
        present = set(np.unique(cloud.gt_instance).tolist())
        results += ground_expressions(model, clip, cloud, [e for e in expressions if e.object_id in present])
    inst = summarize(average_precision(per_scene, CLASSES), [names[c] for c in CLASSES])
    acc = grounding_accuracy(results)["overall"]
    return {"mAP": inst["mAP"], "AP50": inst["AP50"], "Acc@0.25": acc["Acc@0.25"], "Acc@0.5": acc["Acc@0.5"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--train-scenes", type=int, default=6)
    parser.add_argument("--eval-scenes", type=int, default=2)
    parser.add_argument("--pretrain-steps", type=int, default=150)
    parser.add_argument("--finetune-steps", type=int, default=300)
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "learning.json")
    args = parser.parse_args()
    start = time.perf_counter()
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        bundles = build_stubs(work / "bundles")
        sam, clip = SamBundle(bundles["sam-batched"]), ClipImageTower(bundles["clip"])
        text_tower = ClipTextTower(bundles["clip"])
        train_store, _ = build_split(work, "train", range(args.train_scenes), sam, clip)
        n = args.train_scenes
        eval_store, eval_scans = build_split(work, "eval", range(100, 100 + args.eval_scenes), sam, clip)
        print(
            f"data: {n} training + {args.eval_scenes} held-out rooms in {time.perf_counter() - start:.0f} s"
        )
        text_dim = clip.spec.embed_dim
        untrained = build_model("small", text_dim).eval()
        pre = TrainConfig(
            steps=args.pretrain_steps,
            checkpoint_every=args.pretrain_steps,
            preview_every=0,
            warmup=10,
            lr=1e-3,
            data=DataConfig(width=64, height=48),
        )
        t0 = time.perf_counter()
        train([train_store], work / "pretrained", pre, progress=False)
        pretrain_s = time.perf_counter() - t0
        pretrained = load_model(work / "pretrained")[0]
        zero = {
            "untrained": zero_shot_iou(untrained, text_tower, eval_store, eval_scans),
            "pretrained": zero_shot_iou(pretrained, text_tower, eval_store, eval_scans),
        }
        print(
            f"(a) zero-shot mean IoU: untrained {zero['untrained']:.3f}, pretrained {zero['pretrained']:.3f}"
        )
        rows = []
        for ratio in RATIOS:
            for init in ("scratch", "pretrained"):
                tune = FinetuneConfig(
                    clip=str(bundles["clip"]),
                    init=str(work / "pretrained") if init == "pretrained" else None,
                    data_ratio=ratio,
                    min_points=20,
                )
                config = replace(
                    pre, steps=args.finetune_steps, checkpoint_every=args.finetune_steps, finetune=tune
                )
                run = work / f"ft-{ratio}-{init}"
                train([train_store], run, config, progress=False)
                metrics = evaluate(load_model(run)[0], text_tower, eval_store, eval_scans)
                rows.append(
                    {"ratio": ratio, "scenes": max(1, int(np.ceil(ratio * n))), "init": init, **metrics}
                )
                print(
                    f"  fine-tune {ratio:>4.0%} ({rows[-1]['scenes']} rooms) from {init:10s}: "
                    + ", ".join(f"{k} {v:.3f}" if v is not None else f"{k} -" for k, v in metrics.items())
                )
    total = time.perf_counter() - start
    print(f"\n(b) fine-tuning ({args.finetune_steps} steps each), held-out rooms:")
    print("| data | init | mAP | AP50 | Acc@0.25 | Acc@0.5 |\n|---|---|---|---|---|---|")
    for r in rows:
        cells = [f"{r[k]:.3f}" if r[k] is not None else "-" for k in ("mAP", "AP50", "Acc@0.25", "Acc@0.5")]
        print(f"| {r['ratio']:.0%} ({r['scenes']} rooms) | {r['init']} | " + " | ".join(cells) + " |")
    print(f"\npretraining {args.pretrain_steps} steps in {pretrain_s:.0f} s; total {total:.0f} s")
    args.out.write_text(
        json.dumps(
            {
                "zero_shot_iou": zero,
                "finetune": rows,
                "args": {k: str(v) for k, v in vars(args).items()},
                "seconds": round(total),
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
