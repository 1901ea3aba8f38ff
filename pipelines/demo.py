"""`liftgs-demo --out demo-out` (what `make demo` runs): every stage end to end.

1. synthesize rooms with ground truth (liftgs-synth), 2. build the stub SAM/CLIP bundles (liftgs-stubs),
3. read every scan back through the scan readers, prompt the stub SAM inside each ground-truth object and
match stub-CLIP crop embeddings against colour words, 4. label every 3rd frame with the stub bundles
into demo-out/store.zarr (liftgs-label), 5. fuse the depth into 5 cm point chunks in the same store
(liftgs-fuse) with a PLY per scene, 6. pretrain a small model with render supervision (the CPU settings)
(liftgs-train), 7. answer text queries on the first room (liftgs-query) and score their masks against
the ground truth, 8. evaluate instance AP and referential grounding (liftgs-eval), 9. write
demo-out/REPORT.md with the numbers and pictures.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import click
import cv2
import numpy as np

from liftgs.evaluation.evaluate import evaluate
from liftgs.evaluation.reports import InstanceReport, ReferReport
from liftgs.evaluation.zero_shot import summarize_zero_shot, zero_shot_queries
from liftgs.inference.answer import answer_lines, answer_queries
from liftgs.inference.query import load_model
from liftgs.labeler.bundles import ClipImageTower, SamBundle
from liftgs.labeler.config import load_label_config
from liftgs.labeler.fusion.fuse import FuseOptions, fuse_scan
from liftgs.labeler.fusion.write import write_points_part
from liftgs.labeler.label import LabelOptions, label_scan
from liftgs.labeler.scans import ScanReport, iter_frames, open_scan
from liftgs.labeler.stubs.build import build_stubs
from liftgs.labeler.synth.refer import REFER_FILE
from liftgs.labeler.synth.scan import SynthOptions, read_ground_truth, scene_name, write_synthetic_scan
from liftgs.schemas.cpu import keep_freed_memory
from liftgs.schemas.ply import write_ply
from liftgs.schemas.store import Store
from liftgs.schemas.text_tower import ClipTextTower
from liftgs.schemas.validate import validate_store
from liftgs.trainer.config import cpu_train_config
from liftgs.trainer.train import train


def interior_point(mask: np.ndarray) -> tuple[float, float]:
    """(x, y) of the pixel farthest from the mask's boundary and from the image border. mask: [H,W] bool."""
    dist = cv2.distanceTransform(np.pad(mask, 1).astype(np.uint8), cv2.DIST_L2, 5)[1:-1, 1:-1]
    y, x = np.unravel_index(np.argmax(dist), dist.shape)
    return float(x), float(y)


def check_stubs_on_frame(
    sam: SamBundle,
    clip: ClipImageTower,
    text_tower: ClipTextTower,
    color: np.ndarray,
    instance: np.ndarray,
    names: dict[int, tuple[str, str]],
    min_pixels: int = 3000,
) -> tuple[list[float], int, int, int]:
    """(mask IoU per object, objects whose crop is nearest its colour word, objects whose crop is nearest
    its category word, objects checked).

    color [H,W,3] uint8; instance [H,W] int32 at the same resolution; names: instance id -> (colour,
    category)."""
    ids = [int(i) for i in np.unique(instance) if i > 0 and (instance == i).sum() >= min_pixels]
    if not ids:
        return [], 0, 0, 0
    image = sam.encode(color)
    low, iou = sam.decode_points(image, np.array([interior_point(instance == i) for i in ids]))
    best = np.argmax(iou[:, 1:], axis=1) + 1
    masks = sam.upsample(image, low[np.arange(len(ids)), best]) > 0
    ious = [
        float((m & (instance == i)).sum() / (m | (instance == i)).sum())
        for m, i in zip(masks, ids, strict=True)
    ]
    crops = []
    for i in ids:
        ys, xs = np.nonzero(instance == i)
        crop = np.where((instance == i)[..., None], color, 0)[
            ys.min() : ys.max() + 1, xs.min() : xs.max() + 1
        ]
        side = max(crop.shape[:2])
        square = np.zeros((side, side, 3), np.uint8)
        square[: crop.shape[0], : crop.shape[1]] = crop
        crops.append(square)
    embeddings = clip.encode_images(clip.preprocess(crops))
    hits = []
    for part in (0, 1):  # colour words, then category words
        words = sorted({n[part] for n in names.values()})
        text, _ = text_tower.encode_texts(words)
        nearest = (embeddings @ text.T).argmax(axis=1)
        hits.append(sum(words[k] == names[i][part] for k, i in zip(nearest, ids, strict=True)))
    return ious, hits[0], hits[1], len(ids)


def coverage(store: Store, scan: Path, min_pixels: int = 400) -> tuple[int, int]:
    """(objects covered by one segment with IoU >= 0.8, objects checked) over the labeled frames."""
    scene = store.scene(scan.name)
    reader = open_scan(scan)
    covered = total = 0
    for t in range(scene.num_frames):
        frame = scene.frame(t)
        instance = reader.load(reader.records[frame.frame_index]).instance
        semantics = cv2.resize(frame.semantics, instance.shape[::-1], interpolation=cv2.INTER_NEAREST)
        for iid in np.unique(instance[instance > 0]):
            target = instance == iid
            if target.sum() < min_pixels:
                continue
            total += 1
            ids, inter = np.unique(semantics[target & (semantics >= 0)], return_counts=True)
            if len(ids):
                s = ids[np.argmax(inter)]
                covered += bool(inter.max() / ((semantics == s) | target).sum() >= 0.8)
    return covered, total


def instance_purity(xyz: np.ndarray, instance: np.ndarray, gt: dict) -> float:
    """Share of points labelled with an instance that lie inside that instance's 3D box (+2.5 cm)."""
    boxes = {i["instance_id"]: (np.array(i["box_min"]), np.array(i["box_max"])) for i in gt["instances"]}
    inside = [
        np.all((xyz[instance == k] >= lo - 0.025) & (xyz[instance == k] <= hi + 0.025), axis=1)
        for k, (lo, hi) in boxes.items()
    ]
    flat = np.concatenate(inside) if inside else np.zeros(0, bool)
    return float(flat.mean()) if flat.size else 0.0


SCAN_TABLE = [
    "| scan | layout | frames | invalid poses | depth range (m) | objects "
    "| stub SAM mask IoU (min / mean) | crops nearest their colour word | ... their category word |",
    "|---|---|---|---|---|---|---|---|---|",
]


def check_scans(
    scans: list[Path], sam: SamBundle, clip: ClipImageTower, text_tower: ClipTextTower
) -> list[str]:
    """Step 3: every scan read back through the scan readers, the stub SAM prompted inside each object
    and the stub CLIP's crops matched to colour and category words (every 4th frame) -> report rows."""
    lines = list(SCAN_TABLE)
    for scan in scans:
        reader = open_scan(scan)
        report = ScanReport()
        gt = read_ground_truth(scan)
        names = {i["instance_id"]: (i["color"], i["category"]) for i in gt["instances"]}
        depths, ious, colour_hits, category_hits, checked = [], [], 0, 0, 0
        for k, frame in enumerate(iter_frames(reader, on_error="skip", report=report)):
            depths.append(frame.depth[frame.depth > 0])
            if k % 4 == 0:
                f_ious, f_colour, f_category, f_checked = check_stubs_on_frame(
                    sam, clip, text_tower, frame.color, frame.instance, names
                )
                ious += f_ious
                colour_hits += f_colour
                category_hits += f_category
                checked += f_checked
        d = np.concatenate(depths)
        lines.append(
            f"| {scan.name} | {reader.layout} | {report.frames_read} | {len(report.invalid_poses)} | "
            f"{d.min():.2f}-{d.max():.2f} | {len(names)} | {min(ious):.3f} / {np.mean(ious):.3f} | "
            f"{colour_hits}/{checked} | {category_hits}/{checked} |"
        )
        click.echo(
            f"  {scan.name}: {report.summary()}; stub SAM IoU min {min(ious):.3f} mean {np.mean(ious):.3f}; "
            f"CLIP colour match {colour_hits}/{checked}, category match {category_hits}/{checked}"
        )
    return lines


def label_scans(scans: list[Path], store: Store, sam: SamBundle, clip: ClipImageTower) -> list[str]:
    """Step 4: every 3rd frame labeled with the stub SAM + CLIP (liftgs-label's label_scan) -> rows."""
    config = load_label_config(overrides=["amg.points_per_side=16"])
    lines = [
        "",
        "| scan | frames labeled | segments/frame | frames/s | objects covered (IoU >= 0.8) |",
        "|---|---|---|---|---|",
    ]
    for scan in scans:
        stats = label_scan(open_scan(scan), store, sam, clip, config, LabelOptions(3, overwrite=True))
        covered, total = coverage(store, scan)
        lines.append(
            f"| {scan.name} | {stats.labeled} | {stats.segments / max(stats.labeled, 1):.1f} | "
            f"{stats.labeled / stats.total_s:.2f} | {covered}/{total} |"
        )
        click.echo(
            f"  {scan.name}: {stats.labeled} frames, {stats.segments / max(stats.labeled, 1):.1f} "
            f"segments/frame, {covered}/{total} ground-truth objects covered by a segment (IoU >= 0.8)"
        )
    return lines


def fuse_scans(scans: list[Path], store: Store, root: Path) -> list[str]:
    """Step 5: depth fused into whole-room chunks (each sample sees a whole room, 4-6 labeled views), a
    PLY per scene into root/ply, the store validated -> rows."""
    lines = [
        "",
        "| scan | points in | 5 cm voxels | chunks | objects with points | instance purity |",
        "|---|---|---|---|---|---|",
    ]
    for scan in scans:
        reader = open_scan(scan)
        fused = fuse_scan(reader, FuseOptions())
        write_points_part(store, reader, fused, "demo", overwrite=True)
        write_ply(root / "ply" / f"{scan.name}.ply", fused.chunks[0].xyz, fused.chunks[0].rgb)
        chunk = store.scene(scan.name).chunk(0)
        purity = instance_purity(chunk.xyz, chunk.gt_instance, read_ground_truth(scan))
        objects = len(set(np.unique(chunk.gt_instance)) - {0})
        lines.append(
            f"| {scan.name} | {fused.points_in:,} | {len(chunk.xyz):,} | {store.scene(scan.name).num_chunks} "
            f"| {objects} | {purity:.3f} |"
        )
        click.echo(
            f"  {scan.name}: {len(chunk.xyz):,} points in the scene cloud, {objects} objects, "
            f"instance purity {purity:.3f}"
        )
    problems = validate_store(store)
    click.echo(
        f"  store {'valid' if not problems else 'INVALID: ' + '; '.join(problems)}; PLYs in {root / 'ply'}"
    )
    return lines


def pretrain(store: Store, run: Path, steps: int) -> list[str]:
    """Step 6: the README's recommended CPU settings (trainer/configs/cpu.json: small model, text-seeded
    queries) for `steps` steps into `run` (demo-out is scratch: overwritten) -> the report's section."""
    config = cpu_train_config(steps=steps, checkpoint_every=steps, preview_every=max(1, steps // 2))
    losses = train([store], run, config, progress=False, overwrite=True)
    head, tail = np.mean(losses[:3]), np.mean(losses[-3:])
    click.echo(f"  {steps} steps: loss {head:.3f} (first 3) -> {tail:.3f} (last 3)")
    previews = sorted((run / "previews").glob("*.png"))
    return [
        "",
        f"## Pretraining ({steps} steps, small model, 64x48 renders)",
        "",
        f"Loss {head:.3f} (first 3 steps) -> {tail:.3f} (last 3). Preview at step "
        f"{int(previews[-1].stem.split('_')[1])} (target | rendered RGB | rendered masks of the matched "
        "queries | pseudo-label masks):",
        "",
        f"![preview](run/previews/{previews[-1].name})",
    ]


def query_first_room(
    run: Path, clip_dir: Path, store: Store, scan: Path, text_tower: ClipTextTower, out: Path
) -> list[str]:
    """Step 7: three objects of the room asked by colour and category (liftgs-query's answer_queries into
    `out`), their masks scored against the ground truth -> the report's section."""
    objects = sorted(read_ground_truth(scan)["instances"], key=lambda o: o["instance_id"])[:3]
    queries = [f"the {o['color']} {o['category']}" for o in objects]
    answers = answer_queries(run, clip_dir, store.root, scan.name, queries, out)
    for line in answer_lines(answers, out):
        click.echo(line)
    cloud = store.scene(scan.name).chunk(0)
    zero_shot = zero_shot_queries(
        load_model(run)[0], text_tower, cloud, queries, [o["instance_id"] for o in objects]
    )
    summary = summarize_zero_shot(zero_shot)
    lines = [
        "",
        "## Zero-shot text queries (first room)",
        "",
        "| query | score | points | mask IoU with the object | best slot's IoU | text sensitivity |",
        "|---|---|---|---|---|---|",
    ]
    for answer, result in zip(answers.answers, zero_shot, strict=True):
        points = answer.points or f"none (empty mask: highest p {answer.max_probability:.2f})"
        lines.append(
            f"| {answer.query} | {answer.score:.3f} | {points} | {result.iou:.3f} | "
            f"{result.oracle_iou:.3f} | {result.sensitivity:.3f} |"
        )
    latency = answers.latency
    lines += [
        "",
        f"Mean IoU {summary['mask_iou']:.3f} (best slot {summary['oracle_iou']:.3f}), text sensitivity "
        f"{summary['text_sensitivity']:.3f} (1 - IoU of a slot's mask with its own text and with another "
        f"object's), box Acc@0.25 {summary['Acc@0.25']:.2f}. Latency: load {latency.load_s:.2f} s, "
        f"text tower {latency.text_s:.3f} s, encode {latency.encode_s:.3f} s, decode "
        f"{latency.decode_s:.3f} s. Input points | 3D mask | rendered RGB | rendered mask:",
        "",
        f"![query](query/{max(answers.answers, key=lambda a: a.points).png})",
    ]
    click.echo(
        f"  mean mask IoU of the {len(zero_shot)} queries with their objects: {summary['mask_iou']:.3f} "
        f"(best slot {summary['oracle_iou']:.3f}); text sensitivity {summary['text_sensitivity']:.3f}; "
        f"box Acc@0.25 {summary['Acc@0.25']:.2f}"
    )
    return lines


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.3f}"


def evaluate_run(run: Path, clip_dir: Path, store: Store, scans: list[Path], root: Path) -> list[str]:
    """Step 8: instance AP and the rooms' referring expressions (liftgs-eval into root/eval) -> the
    report's section."""
    refer = root / "scanrefer.json"
    refer.write_text(
        json.dumps([row for scan in scans for row in json.loads((scan / REFER_FILE).read_text())])
    )
    inst = evaluate(run, clip_dir, store.root, "instseg", root / "eval")
    acc = evaluate(run, clip_dir, store.root, "refer", root / "eval", refer=refer)
    assert isinstance(inst, InstanceReport) and isinstance(acc, ReferReport)
    overall = acc.splits["overall"]
    click.echo(
        f"  instances: mAP {_fmt(inst.mAP)}, AP50 {_fmt(inst.AP50)}, AP25 {_fmt(inst.AP25)} "
        f"over {len(inst.classes)} classes; referring expressions: Acc@0.25 {_fmt(overall.acc25)}, "
        f"Acc@0.5 {_fmt(overall.acc50)} over {overall.count}; files in {root / 'eval'}"
    )
    return [
        "",
        "## Evaluation (zero-shot, after the pretraining: no 3D labels)",
        "",
        "| class | AP | AP50 | AP25 |",
        "|---|---|---|---|",
        *[f"| {n} | {_fmt(v.AP)} | {_fmt(v.AP50)} | {_fmt(v.AP25)} |" for n, v in inst.classes.items()],
        f"| **mean** | {_fmt(inst.mAP)} | {_fmt(inst.AP50)} | {_fmt(inst.AP25)} |",
        "",
        "| referring expressions | Acc@0.25 | Acc@0.5 | count |",
        "|---|---|---|---|",
        *[f"| {k} | {_fmt(v.acc25)} | {_fmt(v.acc50)} | {v.count} |" for k, v in acc.splits.items()],
        "",
        "Predictions in the ScanNet benchmark's format: `eval/scannet_pred/`. The rooms are the ones the "
        "model trained on, labeled by stub bundles: the numbers show the pipeline learning, not LIFT-GS's "
        "accuracy on new scenes (`make bench-learning` measures held-out rooms).",
    ]


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--out", default="demo-out", show_default=True, type=click.Path(file_okay=False))
@click.option("--scenes", default=2, show_default=True)
@click.option("--frames", default=12, show_default=True)
@click.option("--train-steps", default=360, show_default=True)
def main(out: str, scenes: int, frames: int, train_steps: int) -> None:
    """Run the demo into OUT and print a summary."""
    keep_freed_memory()  # schemas.cpu: freed tensors' pages are reused, not faulted in again
    start = time.perf_counter()
    root = Path(out)
    opts = SynthOptions(frames=frames, width=640, height=480, depth_width=640, depth_height=480)
    click.echo(f"[1/9] synthesizing {scenes} room(s) of {frames} frames into {root / 'scans'}")
    scans = [write_synthetic_scan(root / "scans" / scene_name(i), i, opts) for i in range(scenes)]
    click.echo(f"[2/9] building stub bundles into {root / 'bundles'}")
    bundles = build_stubs(root / "bundles")
    sam, clip = SamBundle(bundles["sam-batched"]), ClipImageTower(bundles["clip"])
    text_tower = ClipTextTower(bundles["clip"])
    click.echo("[3/9] reading the scans back and checking the stub bundles on them")
    lines = ["# liftgs demo report", "", "Stub bundles stand in for real SAM/CLIP exports (see README).", ""]
    lines += check_scans(scans, sam, clip, text_tower)
    click.echo(f"[4/9] labeling every 3rd frame with the stub SAM + CLIP into {root / 'store.zarr'}")
    store = Store.create(root / "store.zarr")
    lines += label_scans(scans, store, sam, clip)
    click.echo(f"[5/9] fusing depth into {root / 'store.zarr'}")
    lines += fuse_scans(scans, store, root)
    click.echo(
        f"[6/9] pretraining a small LIFT-GS ({train_steps} steps, the CPU settings) with render supervision "
        f"into {root / 'run'}"
    )
    run = root / "run"
    lines += pretrain(store, run, train_steps)
    click.echo(f"[7/9] answering text queries on {scans[0].name} (liftgs-query) into {root / 'query'}")
    lines += query_first_room(run, bundles["clip"], store, scans[0], text_tower, root / "query")
    click.echo("[8/9] evaluating instance AP and referential grounding (liftgs-eval)")
    lines += evaluate_run(run, bundles["clip"], store, scans, root)
    click.echo("[9/9] writing the report")
    lines += ["", f"Total time: {time.perf_counter() - start:.1f} s", ""]
    (root / "REPORT.md").write_text("\n".join(lines))
    click.echo(f"done in {time.perf_counter() - start:.1f} s: {root / 'REPORT.md'}")
    click.echo(
        f"look at it in a browser: .venv/bin/liftgs-view {root / 'store.zarr'} --ckpt {root / 'run'} "
        f"--clip {root / 'bundles' / 'clip'} --run {root / 'run'}   (then open http://127.0.0.1:8080)"
    )
