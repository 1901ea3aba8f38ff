"""The paper's claims in miniature, measured as learning (`make bench-learning`), on synthetic rooms with
ground truth labeled by the stub SAM/CLIP bundles, in the grounding style (labeler/synth/style.py: colours
shared by 2-4 objects, nine categories, objects on tables and shelves and touching, shaped rooms, shadows,
a hand-held camera, sensor faults) unless --style says otherwise:

(a) zero-shot grounding: pretraining with render supervision only, then query sets that isolate skills
    (labeler.synth.queries): unique colour, shared colour + category, category only, and absent objects
    (the answer must be "no match": its precision, recall and F1), scored per set (evaluation.skills) on
    training rooms, held-out rooms and a shifted held-out set (style shifted: other shades, light,
    noise and room shapes, never trained on) side by side; beside the untrained model and two
    training-free baselines on the same pseudo-labels and text tower: a colour lookup (`colour_masks`:
    the points of the query's colour word by nearest palette chromaticity, "no match" where it finds
    none) and the lifting of the pseudo-labels (evaluation.lifting: each point's mean segment CLIP
    feature, a query's nearest points above a cosine, "no match" below a score; both thresholds fitted
    on the validation rooms); and the pseudo-labels' ceiling (evaluation.ceiling: lifting with the
    ground-truth objects, a bound rather than a method); `--baselines-only` scores those alone, without
    training;
(b) fine-tuning with 3D labels on 10/20/50/100% of the training rooms, from scratch and from the
    pretrained model: instance mAP / AP50 and referential-grounding Acc@0.25 / 0.5 on the held-out rooms;
    the "0%" row scores the pretrained model the same way before any 3D label.

Every run is trained to a plateau, not a fixed step count: every --eval-every steps the model is scored
on --val-rooms validation rooms (zero-shot mask IoU over the present queries for pretraining, mAP +
Acc@0.25 for fine-tuning), the best step is kept, and training stops after --patience scores without
improvement (in pretraining, never before --pretrain-min-steps, half the cap by default), at the
step cap, or before a piece would end past --pretrain-minutes of wall clock (pretraining only; scoring
counts). Every cell is mean ± sample std (ddof=1) over --seeds seeds; seed k draws the model's
initialisation, data order and augmentation, and (--resample-rooms, the default) room sample k of the
training, held-out and shifted splits, so the spread counts the rooms drawn too (the validation rooms
stay). Each split's rooms come from its own range of generator seeds (SPLIT_RANGES: no setting makes two
splits share a room); `--heldout-split final` scores a range of fresh seeds instead of the development
one that earlier defaults were chosen on. Rooms have 3 to 10 objects. Rooms are fused into whole-room
chunks (`--window W` adds W-frame window chunks, the paper's layout for large scans; these rooms are
small). learning.json is rewritten after every run; with --keep, a stopped benchmark started again goes
on where it stopped (see train_to_plateau). `--quick` is a short form (QUICK) a reviewer can run.

    .venv/bin/python benchmarks/bench_learning.py [--quick] [--train-rooms 24 --heldout-rooms 4
        --seeds 3 --out benchmarks/results/learning.json]

`--query-source caption` (or `both`) pretrains on caption pseudo-queries instead of CLIP image features
(paper Sec. 4.6): the training rooms are labeled with the stub captioner as well (it knows the basic
style's six categories only). `--absent-queries N` (pretraining: N pseudo-queries per sample of other
rooms' segments, answered no-match; 4 by default, what the absent-object skill learns from),
`--absent-candidates K` (each of them the nearest miss of K such draws: data.absent_candidates) and
`--text-no-match W` (fine-tuning) are the variants measured for absent category names; their runs are
kept beside the default's, as are `--finetune-match-learnable`'s and `--finetune-lr`'s (a fine-tuning
peak learning rate other than pretraining's 1e-3); `--inits pretrained` runs one start of each cell
only (two benchmarks on one --keep folder can then run the two starts side by side; `--inits scratch`
does not pretrain);
`--pretrain-stop-step N` is a step budget (the same on every machine) instead of --pretrain-minutes; on a
kept folder, a higher N (or none) goes on from the kept runs' last step instead of training again.
`--heldout-rooms 16` on a kept folder scores every finished run on more rooms without training again.
The fine-tuning rows also report the mAP of the learnable queries' and of the text slots' predictions
alone, and how the category names' text slots answer: mean p(own name) for the names a held-out room has
and for those it lacks.

The defaults take several hours on 2 cores (the script prints its time); smaller settings measure less.
The stub CLIP's text tower embeds relation words and word order, its image tower sees no relation (a crop
shows none): relations are learnable in fine-tuning only.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import re
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import MISSING, Field, dataclass, field, fields, is_dataclass, replace
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from liftgs.evaluation.ceiling import ceiling_method, ceiling_scores  # noqa: E402
from liftgs.evaluation.grounding import grounding_accuracy  # noqa: E402
from liftgs.evaluation.instance_ap import average_precision, summarize  # noqa: E402
from liftgs.evaluation.lifting import lift_features, lifted_answers, lifting_method, no_match_threshold  # noqa: E402
from liftgs.evaluation.run import Expression, ground_expressions, instance_predictions  # noqa: E402
from liftgs.evaluation.skills import (  # noqa: E402
    Method,
    QuerySets,
    SkillResults,
    method_skills,
    model_skills,
    summarize_skills,
)
from liftgs.evaluation.zero_shot import mask_iou  # noqa: E402
from liftgs.inference.cleanup import largest_component  # noqa: E402
from liftgs.inference.query import embed_queries, load_model, run_model  # noqa: E402
from liftgs.labeler.bundles import ClipImageTower, SamBundle  # noqa: E402
from liftgs.labeler.captioner import Captioner, SegmentCaptions  # noqa: E402
from liftgs.labeler.fusion.fuse import FuseOptions  # noqa: E402
from liftgs.labeler.stubs.build import build_stubs  # noqa: E402
from liftgs.labeler.synth.labeled import labeled_rooms  # noqa: E402
from liftgs.labeler.synth.palette import COLOR_NAMES, color_table  # noqa: E402
from liftgs.labeler.synth.queries import PRESENT_SKILLS, SKILLS, skill_queries  # noqa: E402
from liftgs.labeler.synth.refer import REFER_FILE  # noqa: E402
from liftgs.labeler.synth.room import CATEGORIES, LABEL_IDS  # noqa: E402
from liftgs.labeler.synth.scan import read_ground_truth  # noqa: E402
from liftgs.labeler.synth.style import BASIC, SHIFTED, STYLES, RoomStyle, room_style  # noqa: E402
from liftgs.schemas.captions import CaptionConfig  # noqa: E402
from liftgs.schemas.categories import ROOM_SURFACES  # noqa: E402
from liftgs.schemas.cpu import keep_freed_memory  # noqa: E402
from liftgs.schemas.reader import Chunk  # noqa: E402
from liftgs.schemas.store import Store  # noqa: E402
from liftgs.schemas.text_tower import ClipTextTower  # noqa: E402
from liftgs.trainer.checkpoint import build_model  # noqa: E402
from liftgs.trainer.config import TrainConfig  # noqa: E402
from liftgs.trainer.data.dataset import DataConfig  # noqa: E402
from liftgs.trainer.data.labeled import FinetuneConfig  # noqa: E402
from liftgs.trainer.data.views import QUERY_SOURCES  # noqa: E402
from liftgs.trainer.model.decoder import Prediction  # noqa: E402
from liftgs.trainer.model.lift_gs import LiftGS  # noqa: E402
from liftgs.trainer.objective import LossWeights  # noqa: E402
from liftgs.trainer.train import train  # noqa: E402

RATIOS = (0.1, 0.2, 0.5, 1.0)
# Room generator seeds of each split: a split of k rooms takes the first k of its range, and the ranges
# never overlap (split_seeds refuses more rooms than a range holds), so no --*-rooms setting can train on
# held-out rooms. "heldout" is the development range: earlier defaults were chosen on its scores. "final"
# holds fresh seeds no benchmark run had used (added 2026-12-21), for the headline scored once at the end:
# --heldout-split final. The stub CLIP's silhouette tables were calibrated on training seeds 0-11.
SPLIT_RANGES = {
    "train": range(0, 100),
    "heldout": range(100, 500),
    "val": range(500, 100_000),
    "final": range(100_000, 200_000),
    "shifted": range(200_000, 300_000),  # the shifted held-out set's rooms (style SHIFTED), added 2026-12-21
}
HELD_OUT = ("heldout", "final", "shifted")  # splits that train nothing: kept per room count
BASELINES = {  # model -> label
    "colour": "colour lookup (no training)",
    "lifting": "lifting (no training)",
    "ceiling": "ceiling: lifting, true objects",
}
PRETRAIN_LR = FINETUNE_LR = 1e-3  # CPU-sized (trainer/configs/cpu.json); fine-tuning's: --finetune-lr


def split_seeds(name: str, rooms: int, sample: int = 0) -> list[int]:
    """The generator seeds of a split's `rooms` rooms: sample k takes the k-th block of `rooms` seeds of
    its range (SPLIT_RANGES; sample 0 is the range's first rooms)."""
    seeds = SPLIT_RANGES[name]
    if not 0 <= rooms * (sample + 1) <= len(seeds):
        flag = "heldout" if name == "final" else name
        raise SystemExit(
            f"--{flag}-rooms {rooms}" + (f" for room sample {sample}" if sample else "") + f": the {name} "
            f"split holds at most {len(seeds)} rooms (seeds {seeds.start}-{seeds.stop - 1}); more would "
            "reuse another split's rooms"
        )
    return list(seeds[rooms * sample : rooms * (sample + 1)])


def build_split(
    work: Path,
    name: str,
    rooms: int,
    sam: SamBundle,
    clip: ClipImageTower,
    window: int,
    captions: SegmentCaptions | None = None,
    style: RoomStyle = BASIC,
    sample: int = 0,
) -> tuple[Store, list[Path]]:
    """Synthesize in `style`, label (every 2nd frame; captioned with `captions` when given) and fuse
    (whole-room chunks, plus `window`-frame windows when window > 0) room sample `sample` of one split
    (split_seeds); rooms have 3 to 10 objects. A split finished in `work` before (WORK/NAME.done lists its
    scans) is reused. Held-out splits (HELD_OUT) are kept per room count (WORK/heldout-N): they train
    nothing, so more held-out rooms can be added to a kept benchmark without pretraining again; the
    training and validation rooms decide what the kept runs are, so they are one per folder and sample."""
    folder = f"{name}-{rooms}" if name in HELD_OUT else name
    folder += f"-sample{sample}" if sample else ""
    done = work / f"{folder}.done"
    settings: dict = {"rooms": rooms, "window": window, "captioned": captions is not None}
    if style != BASIC:  # folders kept before styles existed hold basic rooms
        settings["style"] = style.name
    if done.exists():
        kept = json.loads(done.read_text())
        if kept["settings"] != settings:
            raise SystemExit(
                f"{done}: {name} rooms kept with other settings {kept['settings']}; use another --keep"
            )
        return Store.open(work / f"{folder}.zarr"), [Path(p) for p in kept["scans"]]
    for leftover in (work / f"{folder}.zarr", work / "scans" / folder):  # a split cut short: ours to redo
        shutil.rmtree(leftover, ignore_errors=True)
    store = Store.create(work / f"{folder}.zarr")
    scans = labeled_rooms(
        store,
        work / "scans" / folder,
        split_seeds(name, rooms, sample),
        sam,
        clip,
        lambda seed: 3 + seed % 8,
        FuseOptions(window=window),
        stage="bench",
        captions=captions,
        style=style,
    )
    done.write_text(json.dumps({"settings": settings, "scans": [str(p) for p in scans]}))
    return store, scans


LIFTING_COSINES = tuple(np.round(np.arange(-0.1, 0.95, 0.1), 2))  # baseline (b)'s candidate thresholds
MIN_POINTS = 20  # a query's object has at least this many fused points, or it is not asked


def room_sets(scan: Path, style: RoomStyle, cloud: Chunk) -> QuerySets:
    """A room's query sets (labeler.synth.queries: unique colour, shared colour, category only, absent),
    the present ones only about objects with MIN_POINTS fused points in `cloud` (one the frames hardly
    saw is not in the cloud to be found)."""
    sets = skill_queries(read_ground_truth(scan), list(style.categories))
    count = np.bincount(cloud.gt_instance[cloud.gt_instance > 0].astype(np.int64), minlength=1)
    seen = {i for i in range(len(count)) if count[i] >= MIN_POINTS}
    return {
        skill: [(q.text, q.instance_id) for q in queries if q.instance_id == 0 or q.instance_id in seen]
        for skill, queries in sets.items()
    }


def flatten_skills(summary: dict) -> dict:
    """liftgs.evaluation.skills' summary as one flat row: the present queries' keys as they are
    (mask_iou, ...), each skill's as "<skill>.<key>"."""
    row = dict(summary["present"])
    for skill in SKILLS:
        row.update({f"{skill}.{k}": v for k, v in summary.get(skill, {}).items()})
    return row


def zero_shot(model: LiftGS, clip: ClipTextTower, store: Store, scans: list[Path], style: RoomStyle) -> dict:
    """The model on every room's query sets (flatten_skills of evaluation.skills' summary)."""
    results = SkillResults()
    for scan in scans:
        cloud = store.scene(scan.name).chunk(0)
        results.extend(model_skills(model, clip, cloud, room_sets(scan, style, cloud)))
    return flatten_skills(summarize_skills(results))


def colour_masks(rgb: np.ndarray, xyz: np.ndarray, words: list[str | None]) -> list[np.ndarray]:
    """Baseline (a), a colour lookup: rgb [N,3] uint8, xyz [N,3] metres, a colour word per query (None:
    the query names none) -> a mask [N] bool per query: the points whose nearest palette colour
    (chromaticity 3 rgb / sum, the cue the stub SAM separates regions by) is the query's, largest piece
    kept (inference.cleanup); empty for a query without a colour word."""
    table = color_table()
    palette = 3 * table / table.sum(axis=1, keepdims=True)
    colour = rgb.astype(np.float32)
    chroma = 3 * colour / np.maximum(colour.sum(axis=1, keepdims=True), 1.0)
    nearest = np.argmin(((chroma[:, None, :] - palette[None]) ** 2).sum(-1), axis=1)
    empty = np.zeros(len(xyz), bool)
    return [largest_component(xyz, nearest == COLOR_NAMES.index(w)) if w else empty for w in words]


def colour_word(text: str) -> str | None:
    """The first palette colour word of a text, if any."""
    return next((w for w in text.split() if w in COLOR_NAMES), None)


def colour_method(cloud: Chunk) -> Method:
    """Baseline (a) as an evaluation.skills method on one room: colour_masks, text sensitivity from the
    texts rotated by one, "no match" where the mask is empty (the colour is not in the room, or the text
    names none)."""

    def answer(texts: list[str]) -> tuple[list[np.ndarray], list[float], list[bool]]:
        masks = colour_masks(cloud.rgb, cloud.xyz, [colour_word(t) for t in texts])
        rolled = masks[1:] + masks[:1]
        sensitivity = [
            1.0 - mask_iou(m, r, empty=1.0) if len(texts) > 1 else 0.0
            for m, r in zip(masks, rolled, strict=True)
        ]
        return masks, sensitivity, [not m.any() for m in masks]

    return answer


@dataclass(frozen=True)
class Thresholds:
    """The training-free rows' thresholds, fitted on the validation rooms: lifting's cosine a point needs
    to join a query's mask and its "no match" score, the ceiling's "no match" cosine."""

    min_cosine: float
    no_match: float
    ceiling_no_match: float


def lifting_thresholds(clip: ClipTextTower, store: Store, scans: list[Path], style: RoomStyle) -> Thresholds:
    """Baseline (b)'s two thresholds, fitted on these (validation) rooms: the cosine a point needs to join
    a query's mask (LIFTING_COSINES' best mean IoU over the present queries, each set lifted on its own),
    then the "no match" score (evaluation.lifting.no_match_threshold, every query of a room lifted
    together); and the ceiling's "no match" cosine (evaluation.ceiling), fitted the same way."""
    background = clip.encode_texts(list(ROOM_SURFACES))[0]
    rooms = []
    for scan in scans:
        scene = store.scene(scan.name)
        cloud = scene.chunk(0)
        rooms.append((cloud, lift_features(scene, cloud.xyz), room_sets(scan, style, cloud)))

    def mean_iou(min_cosine: float) -> float:
        ious = []
        for cloud, features, sets in rooms:
            for skill in PRESENT_SKILLS:
                if sets[skill]:
                    text = clip.encode_texts([t for t, _ in sets[skill]])[0]
                    masks = lifted_answers(features, cloud.xyz, text, background, min_cosine)[0]
                    ious += [
                        mask_iou(m, cloud.gt_instance == i)
                        for m, (_, i) in zip(masks, sets[skill], strict=True)
                    ]
        return float(np.mean(ious)) if ious else 0.0

    min_cosine = max(LIFTING_COSINES, key=mean_iou)
    scores, ceiling, absent = [], [], []
    for cloud, features, sets in rooms:
        every = [q for queries in sets.values() for q in queries]
        text = clip.encode_texts([t for t, _ in every])[0]
        scores += lifted_answers(features, cloud.xyz, text, background, min_cosine)[1]
        ceiling += ceiling_scores(features, cloud.gt_instance, text, MIN_POINTS)
        absent += [i == 0 for _, i in every]
    return Thresholds(min_cosine, no_match_threshold(scores, absent), no_match_threshold(ceiling, absent))


def baseline_rows(
    clip: ClipTextTower,
    thresholds: Thresholds,
    splits: list[tuple[str, Store, list[Path], RoomStyle]],
    seed: int | None,
) -> list[dict]:
    """Rows of baselines (a) colour lookup and (b) lifting, and of the pseudo-labels' ceiling
    (evaluation.ceiling: lifting with the true objects), their thresholds given, per split: each on
    every room's query sets, scored as the model is (a room's points lifted once for both)."""

    def encode(texts: list[str]) -> np.ndarray:
        return clip.encode_texts(texts)[0]

    rows = []
    for split, store, scans, style in splits:
        results = {model: SkillResults() for model in BASELINES}
        for scan in scans:
            scene = store.scene(scan.name)
            cloud = scene.chunk(0)
            features = lift_features(scene, cloud.xyz)
            methods = {
                "colour": colour_method(cloud),
                "lifting": lifting_method(
                    features, cloud.xyz, encode, thresholds.no_match, thresholds.min_cosine
                ),
                "ceiling": ceiling_method(
                    features, cloud.gt_instance, encode, thresholds.ceiling_no_match, MIN_POINTS
                ),
            }
            sets = room_sets(scan, style, cloud)
            for model, method in methods.items():
                results[model].extend(method_skills(method, cloud.xyz, cloud.gt_instance, sets))
        rows += [
            {"seed": seed, "model": model, "split": split, **flatten_skills(summarize_skills(result))}
            for model, result in results.items()
        ]
    return rows


def object_classes(style: RoomStyle) -> list[int]:
    """Label ids of a style's object categories (fine-tuning's instance classes)."""
    return [LABEL_IDS[c] for c in style.categories]


def name_answers(
    prediction: Prediction, present: set[int], classes: list[int]
) -> tuple[list[float], list[float]]:
    """The text-seeded slot of each category name (the last len(classes) rows, in `classes` order): its
    probability of answering its own name, for the names the room has and for those it lacks."""
    if prediction.text_slots != len(classes):
        return [], []
    own = prediction.correspondence.float().softmax(-1)[-len(classes) :, : len(classes)].diagonal()
    rows = list(zip(classes, own.tolist(), strict=True))
    return [p for c, p in rows if c in present], [p for c, p in rows if c not in present]


def finetune_metrics(
    model: LiftGS, clip: ClipTextTower, store: Store, scans: list[Path], classes: list[int]
) -> dict:
    """Instance mAP / AP50 over the category names (and the mAP of the learnable queries' and of the text
    slots' predictions alone), Acc@0.25 / 0.5 of the rooms' referring expressions, and how the category
    names' text slots answer (mean p of their own name, present / absent names)."""
    names = dict(CATEGORIES)
    text = embed_queries(clip, [names[c] for c in classes])
    per_scene, results, present_p, absent_p = [], [], [], []
    by_family: tuple[list, list] = ([], [])  # the learnable queries' predictions alone, the text slots'
    for scan in scans:
        cloud = store.scene(scan.name).chunk(0)
        prediction = run_model(model, cloud.xyz, cloud.rgb, text).predictions[-1]
        here = set(np.unique(cloud.gt_label[cloud.gt_instance > 0]).tolist())
        answers = name_answers(prediction, here, classes)
        present_p, absent_p = present_p + answers[0], absent_p + answers[1]
        split = len(prediction.masks) - prediction.text_slots  # rows are scored one by one: no work twice
        families = [
            instance_predictions(
                replace(
                    prediction, masks=prediction.masks[rows], correspondence=prediction.correspondence[rows]
                ),
                classes,
                xyz=cloud.xyz,
            )
            for rows in (slice(0, split), slice(split, None))
        ]
        for kept, predictions in zip(by_family, families, strict=True):
            kept.append((cloud.gt_instance, cloud.gt_label, predictions))
        per_scene.append((cloud.gt_instance, cloud.gt_label, families[0] + families[1]))
        rows = json.loads((scan / REFER_FILE).read_text())
        expressions = [Expression(r["scene_id"], r["object_id"], r["description"]) for r in rows]
        present = set(np.unique(cloud.gt_instance).tolist())
        results += ground_expressions(model, clip, cloud, [e for e in expressions if e.object_id in present])
    inst, learnable, text_slots = (
        summarize(average_precision(scenes, classes), [names[c] for c in classes])
        for scenes in (per_scene, *by_family)
    )
    acc = grounding_accuracy(results)["overall"]
    mean = {
        k: float(np.mean(v)) if v else None for k, v in (("present_p", present_p), ("absent_p", absent_p))
    }
    return {
        "mAP": inst["mAP"],
        "AP50": inst["AP50"],
        "Acc@0.25": acc["Acc@0.25"],
        "Acc@0.5": acc["Acc@0.5"],
        "mAP_learnable": learnable["mAP"],
        "mAP_text_slots": text_slots["mAP"],
        **mean,
    }


def stub_bundles(work: Path) -> dict[str, Path]:
    """The work folder's stub bundles {name: folder}: built once (in a folder of their own, then renamed
    into place) and reused after, so benchmarks sharing a --keep folder never rewrite files another is
    reading, and kept rooms are queried with the bundles that labeled them."""
    final = work / "bundles"
    if not final.exists():
        part = Path(tempfile.mkdtemp(dir=work, prefix="bundles."))
        build_stubs(part)
        try:
            part.rename(final)
        except OSError:  # another benchmark put its own there first
            shutil.rmtree(part)
    return {folder.name: folder for folder in final.iterdir() if folder.is_dir()}


def train_to_plateau(
    stores: list[Store],
    run: Path,
    config: TrainConfig,
    score: Callable[[LiftGS], float],
    eval_every: int,
    patience: int,
    budget_s: float | None = None,
    stop_step: int | None = None,
    min_step: int = 0,
) -> tuple[Path, list[tuple[int, float, float]]]:
    """Train in pieces of `eval_every` steps on one schedule (config.steps is the cap), scoring the model
    after each; returns the best step's checkpoint (RUN/best.pt) and the (step, score, seconds since
    the start) history. With `budget_s`, no piece starts that the last piece's time says would end past
    the budget (training and scoring both count); with `stop_step`, none starts after that step (a step
    budget on the config.steps schedule, the same on any machine); patience stops no run before
    `min_step` (the early plateau of a run is not its end). A run finished before with the same
    settings (RUN/history.json) is reused; one cut short (RUN/progress.json, rewritten after every piece)
    goes on from its last scored piece, with the time it had spent counted against the budget, and ends
    as an uninterrupted run would. A run finished under a lower stop_step goes on the same way when the
    step budget is raised (or dropped): its steps are those of the longer run, which only stops later.
    Other settings are an error, not silently mixed (a config field added since the run was kept, at its
    default, is not another setting: same_settings)."""
    settings = {"config": repr(config), "eval_every": eval_every, "patience": patience, "budget_s": budget_s}
    if stop_step is not None:
        settings["stop_step"] = stop_step
    if min_step:  # absent when 0, so runs kept before the rule keep their settings
        settings["min_step"] = min_step
    record, progress = run / "history.json", run / "progress.json"
    finished = json.loads(record.read_text()) if record.exists() else None
    if finished is not None and raised_step_budget(finished["settings"], settings, config):
        history = finished["history"]
        stopped = stops_after(history, patience, budget_s, stop_step, min_step)
        print(f"{run}: step budget raised, going on after step {history[-1][0]}", flush=True)
        write_json(progress, {"settings": settings, "history": history, "stopped": stopped})
        record.unlink()
    for kept in (record, progress):
        if kept.exists() and not same_settings(json.loads(kept.read_text())["settings"], settings, config):
            raise SystemExit(f"{kept}: kept from a run with other settings; remove {run} or change --keep")
    if record.exists():
        print(f"reused {run} (finished before)", flush=True)
        return run / "best.pt", [tuple(h) for h in json.loads(record.read_text())["history"]]
    history: list[tuple[int, float, float]] = []
    stopped = False
    if progress.exists() and (run / "checkpoint.pt").exists():
        state = json.loads(progress.read_text())
        history, stopped = [tuple(h) for h in state["history"]], state["stopped"]
        print(f"resuming {run} after step {history[-1][0]}", flush=True)
    best = max((value for _, value, _ in history), default=-np.inf)
    start = time.perf_counter() - (history[-1][2] if history else 0)
    done = history[-1][0] if history else 0
    for until in range(done + eval_every, config.steps + eval_every, eval_every):
        if stopped:
            break
        first = until == eval_every
        # a run killed while scoring holds the piece's checkpoint already: this trains no step again
        train(stores, run, config, resume=not first, overwrite=first, progress=False, until=until)
        value = score(load_model(run)[0])
        history.append((min(until, config.steps), value, round(time.perf_counter() - start)))
        if value > best:
            best = value
            shutil.copy(run / "checkpoint.pt", run / "best.pt")
        stopped = stops_after(history, patience, budget_s, stop_step, min_step)
        write_json(progress, {"settings": settings, "history": history, "stopped": stopped})
    write_json(record, {"settings": settings, "history": history})
    progress.unlink(missing_ok=True)
    return run / "best.pt", history


def raised_step_budget(kept: dict, settings: dict, config: TrainConfig) -> bool:
    """Whether `kept` (a finished run's settings) are `settings` (of `config`) but for a lower stop_step."""
    kept, settings = dict(kept), dict(settings)
    kept_stop, new_stop = kept.pop("stop_step", None), settings.pop("stop_step", None)
    return (
        same_settings(kept, settings, config)
        and kept_stop is not None
        and (new_stop is None or new_stop > kept_stop)
    )


def same_settings(kept: dict, settings: dict, config: TrainConfig) -> bool:
    """Whether a kept run's settings are `settings` (whose "config" is repr(config)). A config field that
    the kept run's text does not name at all and that holds its default is one added since, whose default
    keeps the old behaviour (the rule for new fields): it is left out of the comparison."""
    if kept == settings:
        return True
    kept_rest, new_rest = dict(kept), dict(settings)
    kept_text = kept_rest.pop("config", "")
    new_rest.pop("config", None)
    named = set(re.findall(r"(\w+)=", kept_text))
    return kept_rest == new_rest and kept_text == _repr_without_new_defaults(config, named)


def _repr_without_new_defaults(value: object, named: set[str]) -> str:
    """The dataclass repr of value, nested dataclasses too, without the fields that are not in `named`
    and hold their default."""
    if not is_dataclass(value) or isinstance(value, type):
        return repr(value)
    parts = []
    for f in fields(value):
        if not f.repr:
            continue
        v = getattr(value, f.name)
        if f.name not in named and v == _field_default(f):
            continue
        parts.append(f"{f.name}={_repr_without_new_defaults(v, named)}")
    return f"{type(value).__qualname__}({', '.join(parts)})"


def _field_default(f: Field) -> object:
    if f.default is not MISSING:
        return f.default
    if f.default_factory is not MISSING:
        return f.default_factory()
    return MISSING  # no default: never left out


def stops_after(
    history: list, patience: int, budget_s: float | None, stop_step: int | None, min_step: int = 0
) -> bool:
    """Whether a run whose (step, score, seconds) history this is stops here: `patience` scores without
    improvement on the best (not before step `min_step`), a next piece (as long as the last
    one) that would end past `budget_s`, or `stop_step` reached."""
    values = [value for _, value, _ in history]
    bad = len(values) - 1 - int(np.argmax(values))  # scores since the best (the first best on ties)
    step, now = history[-1][0], history[-1][2]
    bad = bad if step >= min_step else 0
    last = history[-2][2] if len(history) > 1 else 0
    return (
        bad >= patience
        or (budget_s is not None and 2 * now - last > budget_s)
        or (stop_step is not None and step >= stop_step)
    )


def finetune_run_name(args: argparse.Namespace, seed: int, ratio: float, init: str, variant: str) -> str:
    """The kept folder of one fine-tuning run: seed, ratio and start, then the pretraining variant (for
    pretrained starts) and each fine-tuning setting that differs from its default, so that runs of other
    settings sit beside the default's and the default's names stay those of the runs kept before."""
    tune = "" if args.text_no_match == LossWeights().text_no_match else f"-tnm{args.text_no_match}"
    tune += "-ml" if args.finetune_match_learnable else ""
    tune += "" if args.finetune_lr == FINETUNE_LR else f"-lr{args.finetune_lr:g}"
    return f"ft-{seed}-{ratio}-{init}{variant if init == 'pretrained' else ''}{tune}"


def write_json(path: Path, value: object) -> None:
    """path holds value as JSON, whole or not at all (written beside it, then renamed over it)."""
    part = path.with_name(path.name + ".part")
    part.write_text(json.dumps(value))
    part.replace(path)


def write_results(args: argparse.Namespace, zero_rows: list, tune_rows: list, seconds: float) -> None:
    """args.out as JSON: every row so far (rewritten after each run, so a run cut short keeps its
    numbers)."""
    args.out.write_text(
        json.dumps(
            {
                "zero_shot": zero_rows,
                "finetune": tune_rows,
                "args": {k: str(v) for k, v in vars(args).items()},
                "seconds": round(seconds),
            },
            indent=2,
        )
    )


def mean_std(rows: list[dict], key: str) -> str:
    """mean ± sample standard deviation (ddof=1) over the rows' values; the mean alone for one value."""
    values = [r[key] for r in rows if r.get(key) is not None]
    if len(values) < 2:
        return f"{values[0]:.3f} (one seed)" if values else "-"
    return f"{np.mean(values):.3f} ± {np.std(values, ddof=1):.3f}"


SPLITS = ("train", "heldout", "final", "shifted")
SKILL_COLUMNS = ("unique_colour", "shared_colour", "category")


def print_tables(zero_rows: list[dict], tune_rows: list[dict], ratios: list[float]) -> None:
    """The zero-shot tables (per skill; all present queries) and the fine-tuning table, mean ± sample
    std over the seeds the rows hold (a seed's rooms are its room sample, baselines included)."""
    seeds = sorted({r["seed"] for r in zero_rows if r["model"] not in BASELINES})
    over = f"mean ± sample std (ddof=1) over seeds {seeds}"
    print(f"\n(a) zero-shot, {over}" + ("" if seeds else " (not pretrained)") + ":")
    groups = [
        (model, split, [r for r in zero_rows if r["model"] == model and r["split"] == split])
        for model in (*BASELINES, "untrained", "pretrained")
        for split in SPLITS
    ]
    groups = [(BASELINES.get(model, model), split, rows) for model, split, rows in groups if rows]
    print(
        "| model | rooms | unique colour IoU | shared colour IoU | category-only IoU | no match F1 (P / R) |"
    )
    print("|---|---|---|---|---|---|")
    for label, split, rows in groups:
        cells = [mean_std(rows, f"{skill}.mask_iou") for skill in SKILL_COLUMNS]
        f1, p, r = (mean_std(rows, f"absent.no_match_{k}") for k in ("f1", "precision", "recall"))
        print(f"| {label} | {split} | " + " | ".join(cells) + f" | {f1} ({p} / {r}) |")
    print("\n(a) every present query:")
    print("| model | rooms | mask IoU | best slot IoU | text sensitivity | Acc@0.25 | Acc@0.5 |")
    print("|---|---|---|---|---|---|---|")
    keys = ("mask_iou", "oracle_iou", "text_sensitivity", "Acc@0.25", "Acc@0.5")
    for label, split, rows in groups:
        print(f"| {label} | {split} | " + " | ".join(mean_std(rows, k) for k in keys) + " |")
    if not tune_rows:  # --quick, --baselines-only: no fine-tuning ran
        print("\n(b) fine-tuning: not run")
        return
    print("\n(b) fine-tuning, held-out rooms, mean ± sample std (ddof=1) over seeds:")
    print(
        "| data | init | seeds | mAP | AP50 | Acc@0.25 | Acc@0.5 | p(own name): absent / present names "
        "| best step at the cap |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for ratio in [0.0, *ratios]:  # 0%: the pretrained model before fine-tuning
        for init in ("scratch", "pretrained") if ratio else ("pretrained",):
            rows = [r for r in tune_rows if r["ratio"] == ratio and r["init"] == init]
            cells = [mean_std(rows, k) for k in ("mAP", "AP50", "Acc@0.25", "Acc@0.5")]
            cells.append(f"{mean_std(rows, 'absent_p')} / {mean_std(rows, 'present_p')}")
            capped = [r for r in rows if r.get("step_cap")]  # a run still improving when the cap stopped it
            cells.append(
                f"{sum(r['best_step'] >= r['step_cap'] for r in capped)} of {len(capped)}" if capped else "-"
            )
            print(f"| {ratio:.0%} | {init} | {len(rows)} | " + " | ".join(cells) + " |")


# --quick: the benchmark's first 200 steps on fewer rooms, zero-shot only, for a reviewer to see the pipeline,
# the baselines and the start of learning (1,262 s alone on a 2-core AMD EPYC; not the targets: held-out
# mask IoU 0.14; benchmarks/RESULTS.md, 2026-12-21 night)
QUICK = {
    "train_rooms": 6,
    "val_rooms": 2,
    "heldout_rooms": 3,
    "shifted_rooms": 3,
    "seeds": 2,
    "max_steps": 2000,
    "pretrain_stop_step": 200,
    "eval_every": 100,
    "ratios": "",
    "pretrain_minutes": 0.0,
}


def add_room_options(parser: argparse.ArgumentParser) -> None:
    """The rooms: how many per split, which held-out range, their style and sampling, --quick."""
    parser.add_argument("--train-rooms", type=int, default=24)
    parser.add_argument("--heldout-rooms", type=int, default=4)
    parser.add_argument(
        "--heldout-split",
        choices=("heldout", "final"),
        default="heldout",
        help="Held-out rooms scored: the development range (what defaults were chosen on) or the final "
        "range of fresh seeds, for the headline, scored once at the end (SPLIT_RANGES).",
    )
    parser.add_argument(
        "--shifted-rooms",
        type=int,
        default=4,
        help="Rooms of the shifted held-out set (style shifted, its own seed range; 0: none).",
    )
    parser.add_argument(
        "--style",
        choices=list(STYLES),
        default="grounding",
        help="Style of the training, validation and held-out rooms (labeler/synth/style.py); basic is the "
        "first miniature, where colour alone tells objects apart.",
    )
    parser.add_argument(
        "--resample-rooms",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="Seed k trains and is scored on room sample k of each split (validation rooms stay), so the "
        "spread counts the rooms drawn; --no-resample-rooms: the same rooms for every seed.",
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help="A short form (QUICK: 6 training rooms, 2 seeds, the first 200 steps, zero-shot only); other "
        "flags still apply.",
    )


def add_run_options(parser: argparse.ArgumentParser) -> None:
    """Seeds, the pretraining schedule, its budget and its stopping rule."""
    parser.add_argument("--report-train-rooms", type=int, default=4, help="Training rooms scored in (a).")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument(
        "--first-seed", type=int, default=0, help="Seeds run are first-seed .. first-seed + seeds - 1."
    )
    parser.add_argument(
        "--pretrain-minutes",
        type=float,
        default=60.0,
        help="Wall-clock budget of one seed's pretraining, validation scoring included (0: none).",
    )
    parser.add_argument("--text-queries", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--max-steps", type=int, default=2000, help="Pretraining step cap.")
    parser.add_argument(
        "--pretrain-stop-step",
        type=int,
        default=None,
        help="Pretraining stops after this step of the --max-steps schedule: a step budget that is the "
        "same on every machine (e.g. to compare with a run that a wall-clock budget ended there).",
    )


def add_finetune_options(parser: argparse.ArgumentParser) -> None:
    """Fine-tuning's schedule, patience and ratios; training windows."""
    parser.add_argument("--finetune-max-steps", type=int, default=800)
    parser.add_argument("--eval-every", type=int, default=100)
    parser.add_argument(
        "--finetune-eval-every",
        type=int,
        default=None,
        help="Fine-tuning's scoring interval (default: --eval-every).",
    )
    parser.add_argument("--val-rooms", type=int, default=3, help="Validation rooms that judge the plateau.")
    parser.add_argument("--patience", type=int, default=3)
    parser.add_argument(
        "--pretrain-min-steps",
        type=int,
        default=None,
        help="Pretraining's patience stops no run before this step (default: half of --max-steps): "
        "on the grounding rooms validation IoU dips for the first 500 steps and rises after "
        "(benchmarks/RESULTS.md, 2026-12-24).",
    )
    parser.add_argument(
        "--finetune-patience", type=int, default=None, help="Fine-tuning's patience (default: --patience)."
    )
    parser.add_argument("--ratios", default=",".join(map(str, RATIOS)))
    parser.add_argument(
        "--window", type=int, default=0, help="Frames per training window chunk (0: whole-room chunks)."
    )


def add_variant_options(parser: argparse.ArgumentParser) -> None:
    """The pretraining and fine-tuning variants measured beside the defaults; --baselines-only."""
    parser.add_argument(
        "--query-source",
        choices=QUERY_SOURCES,
        default="clip_image",
        help="Pretraining's pseudo-queries (#16: caption or both label the rooms with the stub captioner).",
    )
    parser.add_argument(
        "--absent-queries",
        type=int,
        default=4,
        help="Pseudo-queries per sample of other rooms' segments, answered no-match (data.absent_queries).",
    )
    parser.add_argument(
        "--absent-candidates",
        type=int,
        default=1,
        help="Each absent pseudo-query the nearest miss of K draws (data.absent_candidates).",
    )
    parser.add_argument(
        "--text-no-match",
        type=float,
        default=LossWeights().text_no_match,
        help="Fine-tuning's no-match weight of absent category names' slots (losses.text_no_match).",
    )
    parser.add_argument(
        "--finetune-match-learnable",
        action="store_true",
        help="Fine-tuning also matches targets among the learnable queries (finetune.match_learnable).",
    )
    parser.add_argument(
        "--finetune-lr",
        type=float,
        default=FINETUNE_LR,
        help="Fine-tuning's peak learning rate (pretraining's 1e-3 by default), same warmup and decay.",
    )
    parser.add_argument(
        "--inits", default="scratch,pretrained", help="Fine-tuning starts run in each cell (comma list)."
    )
    parser.add_argument(
        "--baselines-only",
        action="store_true",
        help="Score the training-free baselines on the rooms and stop (no training).",
    )


def add_output_options(parser: argparse.ArgumentParser) -> None:
    """Where the results and the work folder go."""
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "learning.json")
    parser.add_argument(
        "--keep",
        type=Path,
        default=None,
        help="Work folder kept after the run (rooms, stores, checkpoints); a later run with the same "
        "folder reuses the rooms and every run that finished (e.g. fine-tuning cells after pretraining) "
        "and goes on with a run that was cut short from its last scored piece.",
    )


def ratios_of(args: argparse.Namespace) -> list[float]:
    """--ratios as numbers."""
    return [float(r) for r in args.ratios.split(",") if r]


def inits_of(args: argparse.Namespace) -> list[str]:
    """--inits as a list."""
    return [i for i in args.inits.split(",") if i]


def parse_args() -> argparse.Namespace:
    """The benchmark's arguments (--quick's presets where no flag was given)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for add in (add_room_options, add_run_options, add_finetune_options, add_variant_options):
        add(parser)
    add_output_options(parser)
    args = parser.parse_args()
    if args.quick:  # the preset's values, except where a flag was given
        parser.set_defaults(**QUICK)
        args = parser.parse_args()
    if set(inits_of(args)) - {"scratch", "pretrained"}:
        parser.error(f"--inits takes scratch and/or pretrained, got {args.inits!r}")
    return args


@dataclass
class Bench:
    """One benchmark run: its arguments, work folder, stub models, style, validation rooms (and lifting's
    thresholds fitted on them), each seed's room sample (built once), the pretraining config, and every
    row so far (written to args.out after each run)."""

    args: argparse.Namespace
    work: Path
    bundles: dict[str, Path]
    sam: SamBundle
    clip: ClipImageTower
    text: ClipTextTower
    captions: SegmentCaptions | None
    style: RoomStyle
    val_store: Store
    val_scans: list[Path]
    start: float
    zero_rows: list[dict] = field(default_factory=list)
    tune_rows: list[dict] = field(default_factory=list)
    samples: dict[int, dict] = field(default_factory=dict)

    @classmethod
    def open(cls, args: argparse.Namespace, work: Path, start: float) -> Bench:
        bundles = stub_bundles(work)
        sam, clip = SamBundle(bundles["sam-batched"]), ClipImageTower(bundles["clip"])
        text = ClipTextTower(bundles["clip"])
        captions = None
        if args.query_source != "clip_image":
            captions = SegmentCaptions(Captioner(str(bundles["captioner"]), CaptionConfig()), text)
        style = room_style(args.style)
        val_store, val_scans = build_split(work, "val", args.val_rooms, sam, clip, args.window, style=style)
        return cls(args, work, bundles, sam, clip, text, captions, style, val_store, val_scans, start)

    @property
    def seeds(self) -> range:
        return range(self.args.first_seed, self.args.first_seed + self.args.seeds)

    @property
    def classes(self) -> list[int]:
        return object_classes(self.style)

    def rooms_of(self, seed: int) -> dict:
        """A seed's splits {name: (store, scans, style)} (its room sample), built once."""
        args = self.args
        sample = seed if args.resample_rooms else 0
        if sample not in self.samples:
            train = self.split("train", args.train_rooms, sample, self.captions)
            held = self.split(args.heldout_split, args.heldout_rooms, sample)
            self.samples[sample] = {
                "train": (train[0], train[1][: args.report_train_rooms], self.style),
                "train-all": train,
                args.heldout_split: (*held, self.style),
            }
            if args.shifted_rooms:
                shifted = self.split("shifted", args.shifted_rooms, sample, style=SHIFTED)
                self.samples[sample]["shifted"] = (*shifted, SHIFTED)
        return self.samples[sample]

    def split(
        self,
        name: str,
        rooms: int,
        sample: int,
        captions: SegmentCaptions | None = None,
        style: RoomStyle | None = None,
    ) -> tuple[Store, list[Path]]:
        """build_split with this run's models and window (the run's style unless another is given)."""
        return build_split(
            self.work,
            name,
            rooms,
            self.sam,
            self.clip,
            self.args.window,
            captions,
            style or self.style,
            sample,
        )

    def scored(self, seed: int) -> list[tuple[str, Store, list[Path], RoomStyle]]:
        return [(name, *split) for name, split in self.rooms_of(seed).items() if name != "train-all"]

    def pretrain_config(self) -> TrainConfig:
        args = self.args
        return TrainConfig(
            steps=args.max_steps,
            checkpoint_every=args.max_steps,
            preview_every=0,
            warmup=20,
            lr=PRETRAIN_LR,
            text_queries=args.text_queries,
            data=DataConfig(
                width=64,
                height=48,
                query_source=args.query_source,
                absent_queries=args.absent_queries,
                absent_candidates=args.absent_candidates,
            ),
        )

    @property
    def variant(self) -> str:
        """Runs of a pretraining variant are kept beside the default's; fine-tuning from scratch is shared."""
        args = self.args
        variant = f"-absent{args.absent_queries}" if args.absent_queries else ""
        if args.absent_queries and args.absent_candidates > 1:
            variant += f"-hard{args.absent_candidates}"
        return variant + ("" if self.style == BASIC else f"-{self.style.name}")

    def write(self) -> None:
        write_results(self.args, self.zero_rows, self.tune_rows, time.perf_counter() - self.start)


def score_baselines(bench: Bench) -> None:
    """The training-free rows, on the rooms the model rows are scored on (each seed's sample)."""
    args = bench.args
    thresholds = lifting_thresholds(bench.text, bench.val_store, bench.val_scans, bench.style)
    for seed in bench.seeds if args.resample_rooms else bench.seeds[:1]:
        seed_or_none = seed if args.resample_rooms else None
        bench.zero_rows += baseline_rows(bench.text, thresholds, bench.scored(seed), seed_or_none)
    print(
        f"data: {args.train_rooms} training, {args.val_rooms} validation, {args.heldout_rooms} "
        f"held-out and {args.shifted_rooms} shifted rooms per sample ({args.style} style) in "
        f"{time.perf_counter() - bench.start:.0f} s; lifting's thresholds (cosine, no match) "
        f"{thresholds.min_cosine:.2f}, {thresholds.no_match:.3f}, the ceiling's (no match) "
        f"{thresholds.ceiling_no_match:.3f} (fitted on the validation rooms)",
        flush=True,
    )


def pretrain_seed(bench: Bench, seed: int) -> Path:
    """Pretrain one seed to its plateau on validation IoU, score it and the untrained model on every split,
    and (when fine-tuning follows) the pretrained model's fine-tuning metrics before any 3D label (the
    start the pretrained cells build on). Returns the best checkpoint."""
    args, text, style = bench.args, bench.text, bench.style
    t0 = time.perf_counter()
    base = bench.pretrain_config()
    config = replace(base, seed=seed, data=replace(base.data, seed=seed))
    torch.manual_seed(seed)
    untrained = build_model("small", text.spec.embed_dim, FuseOptions().voxel, args.text_queries).eval()
    best, history = train_to_plateau(
        [bench.rooms_of(seed)["train-all"][0]],
        bench.work / f"pretrain-{seed}{bench.variant}",
        config,
        lambda m: zero_shot(m, text, bench.val_store, bench.val_scans, style)["mask_iou"],
        args.eval_every,
        args.patience,
        args.pretrain_minutes * 60 or None,
        args.pretrain_stop_step,
        args.max_steps // 2 if args.pretrain_min_steps is None else args.pretrain_min_steps,
    )
    model = load_model(best)[0]
    rows = {}
    for split, store, scans, split_style in bench.scored(seed):
        for name, net in (("pretrained", model), ("untrained", untrained)):
            rows[name, split] = {
                "seed": seed,
                "model": name,
                "split": split,
                **zero_shot(net, text, store, scans, split_style),
            }
    best_step = max(history, key=lambda h: h[1])[0]
    first = rows["pretrained", "train"]
    first.update(best_step=best_step, history=history, pretrain_seconds=history[-1][2])
    bench.zero_rows += rows.values()
    if ratios_of(args):
        held_store, held_scans, _ = bench.rooms_of(seed)[args.heldout_split]
        before = finetune_metrics(model, text, held_store, held_scans, bench.classes)
        bench.tune_rows.append({"seed": seed, "ratio": 0.0, "init": "pretrained", "best_step": 0, **before})
    print(
        f"seed {seed}: pretrained to step {best_step} of {history[-1][0]} in "
        f"{time.perf_counter() - t0:.0f} s; held-out IoU "
        f"{rows['pretrained', args.heldout_split]['mask_iou']:.3f}, training-room IoU "
        f"{first['mask_iou']:.3f}",
        flush=True,
    )
    bench.write()
    return best


def finetune_cell(bench: Bench, seed: int, ratio: float, init: str, pretrained: dict[int, Path]) -> None:
    """One fine-tuning run (seed, data ratio, start) to its plateau on the validation rooms' mAP +
    Acc@0.25, scored on the held-out rooms."""
    args, text = bench.args, bench.text
    tune = FinetuneConfig(
        clip=str(bench.bundles["clip"]),
        init=str(pretrained[seed]) if init == "pretrained" else None,
        data_ratio=ratio,
        min_points=20,
        match_learnable=args.finetune_match_learnable,
    )
    base = bench.pretrain_config()
    config = replace(
        base,
        lr=args.finetune_lr,
        steps=args.finetune_max_steps,
        checkpoint_every=args.finetune_max_steps,
        seed=seed,
        data=replace(base.data, seed=seed, absent_queries=0),  # a pretraining setting
        finetune=tune,
        losses=replace(base.losses, text_no_match=args.text_no_match),
    )

    def score(m: LiftGS) -> float:
        metrics = finetune_metrics(m, text, bench.val_store, bench.val_scans, bench.classes)
        return (metrics["mAP"] or 0.0) + (metrics["Acc@0.25"] or 0.0)

    best, history = train_to_plateau(
        [bench.rooms_of(seed)["train-all"][0]],
        bench.work / finetune_run_name(args, seed, ratio, init, bench.variant),
        config,
        score,
        args.finetune_eval_every or args.eval_every,
        args.finetune_patience or args.patience,
    )
    held_store, held_scans, _ = bench.rooms_of(seed)[args.heldout_split]
    metrics = finetune_metrics(load_model(best)[0], text, held_store, held_scans, bench.classes)
    bench.tune_rows.append(
        {
            "seed": seed,
            "ratio": ratio,
            "init": init,
            "text_no_match": args.text_no_match,
            "match_learnable": args.finetune_match_learnable,
            "lr": args.finetune_lr,
            "best_step": max(history, key=lambda h: h[1])[0],
            "step_cap": args.finetune_max_steps,
            **metrics,
        }
    )
    print(f"  seed {seed} fine-tune {ratio:.0%} {init}: {metrics}", flush=True)
    bench.write()


def main() -> None:
    keep_freed_memory()  # schemas.cpu: freed tensors' pages are reused, not faulted in again
    args = parse_args()
    start = time.perf_counter()
    with contextlib.nullcontext(args.keep) if args.keep else tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        bench = Bench.open(args, work, start)
        score_baselines(bench)
        if not args.baselines_only:
            # fine-tuning from scratch alone (--inits scratch) needs no pretraining, nor its zero-shot rows
            starts = inits_of(args)
            pretrained = {s: pretrain_seed(bench, s) for s in bench.seeds if "pretrained" in starts}
            for seed in bench.seeds:
                for ratio in ratios_of(args):
                    for init in starts:
                        finetune_cell(bench, seed, ratio, init, pretrained)
    total = time.perf_counter() - start
    write_results(args, bench.zero_rows, bench.tune_rows, total)
    print_tables(bench.zero_rows, bench.tune_rows, [] if args.baselines_only else ratios_of(args))
    print(f"\ntotal {total:.0f} s")


if __name__ == "__main__":
    main()
