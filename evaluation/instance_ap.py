"""Instance-segmentation AP with the ScanNet benchmark's rules (its evaluate_semantic_instance.py,
re-implemented): per class and IoU threshold, each ground-truth instance takes the best-scored prediction
whose IoU exceeds the threshold (further ones are false positives carrying the lower score), predictions
smaller than 100 points are dropped, ground truth smaller than 100 points is not evaluated, an unmatched
prediction is a false positive only if at most `threshold` of its points lie on void or too-small ground
truth, and AP is the benchmark's step integration of the precision-recall curve. Thresholds: 0.50 to 0.90
in steps of 0.05 (numpy.arange(0.5, 0.95, 0.05), as the benchmark) for AP, plus 0.25 for AP25.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

OVERLAPS = np.append(np.arange(0.5, 0.95, 0.05), 0.25)
MIN_POINTS = 100


@dataclass(frozen=True)
class InstancePrediction:
    """mask [P] bool over the scene's points, predicted class id, confidence."""

    mask: np.ndarray
    label: int
    score: float


@dataclass
class _Gt:
    count: int
    matches: list[tuple[int, int]]  # (prediction id, intersection)


@dataclass
class _Pred:
    count: int
    score: float
    void: int  # points on void ground truth
    matches: list[tuple[int, int]]  # (ground-truth key, intersection)


def _match_scene(
    gt_instance: np.ndarray, gt_label: np.ndarray, predictions: list[InstancePrediction], labels: list[int]
) -> tuple[dict[int, dict[int, _Gt]], dict[int, list[_Pred]]]:
    """Per class: ground-truth instances (by id) with their overlapping predictions, and predictions with
    their overlapping ground truth."""
    gts: dict[int, dict[int, _Gt]] = {c: {} for c in labels}
    void = ~np.isin(gt_label, labels) | (gt_instance <= 0)
    for inst in np.unique(gt_instance[~void]):
        points = gt_instance == inst
        label = int(np.bincount(gt_label[points]).argmax())
        gts[label][int(inst)] = _Gt(int(points.sum()), [])
    preds: dict[int, list[_Pred]] = {c: [] for c in labels}
    for p in predictions:
        mask = np.asarray(p.mask, bool)
        count = int(mask.sum())
        if p.label not in gts or count < MIN_POINTS:
            continue
        pred = _Pred(count, float(p.score), int((mask & void).sum()), [])
        pid = len(preds[p.label])
        ids, inter = np.unique(gt_instance[mask & ~void], return_counts=True)
        for inst, n in zip(ids.tolist(), inter.tolist(), strict=True):
            if inst in gts[p.label]:
                pred.matches.append((inst, n))
                gts[p.label][inst].matches.append((pid, n))
        preds[p.label].append(pred)
    return gts, preds


def _step_ap(y_true: np.ndarray, y_score: np.ndarray, hard_false_negatives: int) -> float:
    """The benchmark's precision-recall curve and its step integration."""
    order = np.argsort(y_score, kind="stable")
    scores, truth = y_score[order], y_true[order]
    cumsum = np.cumsum(truth)
    _, first = np.unique(scores, return_index=True)
    n, n_true = len(scores), (cumsum[-1] if len(cumsum) else 0)
    cumsum = np.append(cumsum, 0)  # index -1 reads 0
    precision, recall = np.zeros(len(first) + 1), np.zeros(len(first) + 1)
    for k, i in enumerate(first):
        below = cumsum[i - 1]
        tp = n_true - below
        fp = n - i - tp
        fn = below + hard_false_negatives
        precision[k] = tp / (tp + fp)
        recall[k] = tp / (tp + fn) if tp + fn else 0.0
    precision[-1], recall[-1] = 1.0, 0.0
    padded = np.concatenate([[recall[0]], recall, [0.0]])
    widths = 0.5 * (padded[:-2] - padded[2:])
    return float(precision @ widths)


def average_precision(
    scenes: list[tuple[np.ndarray, np.ndarray, list[InstancePrediction]]], labels: list[int]
) -> np.ndarray:
    """scenes: (gt_instance [P] int (<= 0 = none), gt_label [P] int class ids, predictions) per scene;
    labels: the evaluated class ids (others are void). -> AP [len(labels), len(OVERLAPS)] (NaN where a
    class has no evaluated ground truth; 0 where it has ground truth but no prediction, and also where it
    has both but no prediction counts at a threshold, e.g. all lie on void: there the official script
    raises IndexError at y_true_sorted_cumsum[-1]; 0 is what it would score)."""
    matched = [_match_scene(gi, gl, preds, labels) for gi, gl, preds in scenes]
    ap = np.full((len(labels), len(OVERLAPS)), np.nan)
    for li, label in enumerate(labels):
        for oi, th in enumerate(OVERLAPS):
            y_true, y_score, hard_fn = [], [], 0
            has_gt = has_pred = False
            for gts, preds in matched:
                evaluated = {k: g for k, g in gts[label].items() if g.count >= MIN_POINTS}
                has_gt |= bool(evaluated)
                has_pred |= bool(preds[label])
                hard_fn += _score_ground_truth(evaluated, preds[label], th, y_true, y_score)
                _score_unmatched(gts[label], preds[label], th, y_true, y_score)
            if has_gt and has_pred:
                ap[li, oi] = _step_ap(np.array(y_true, float), np.array(y_score, float), hard_fn)
            elif has_gt:
                ap[li, oi] = 0.0
    return ap


def _score_ground_truth(
    evaluated: dict, preds: list, th: float, y_true: list[int], y_score: list[float]
) -> int:
    """Each evaluated ground-truth instance of one class and scene against the class's predictions at
    overlap `th`, as the benchmark's script: its best match a true positive, a second match's lower score
    a false positive (appended to y_true / y_score). Returns the instances nothing matched (hard misses)."""
    taken: set[int] = set()
    missed = 0
    for g in evaluated.values():
        score = None
        for pid, inter in g.matches:
            pred = preds[pid]
            if pid in taken or inter / (g.count + pred.count - inter) <= th:
                continue
            if score is None:
                score = pred.score
                taken.add(pid)
            else:  # a second match: the lower score is a false positive
                y_true.append(0)
                y_score.append(min(score, pred.score))
                score = max(score, pred.score)
        if score is None:
            missed += 1
        else:
            y_true.append(1)
            y_score.append(score)
    return missed


def _score_unmatched(gts: dict, preds: list, th: float, y_true: list[int], y_score: list[float]) -> None:
    """Predictions that overlap no ground truth of their class above `th`: false positives, unless more
    than `th` of their points lie on void or on instances too small to evaluate (then ignored)."""
    for pred in preds:
        overlaps = [inter / (gts[k].count + pred.count - inter) for k, inter in pred.matches]
        if any(o > th for o in overlaps):
            continue
        ignored = pred.void + sum(inter for k, inter in pred.matches if gts[k].count < MIN_POINTS)
        if ignored / pred.count <= th:
            y_true.append(0)
            y_score.append(pred.score)


def summarize(ap: np.ndarray, names: list[str]) -> dict:
    """{"mAP", "AP50", "AP25", "classes": {name: {"AP", "AP50", "AP25"}}} from average_precision's array;
    a class without ground truth has None and is left out of the means (as the benchmark's nanmean)."""
    per_class = np.stack(
        [ap[:, ~np.isclose(OVERLAPS, 0.25)].mean(1), ap[:, np.isclose(OVERLAPS, 0.5)][:, 0], ap[:, -1]], 1
    )  # [L, 3]; a class's row is all NaN or none

    def value(x: float) -> float | None:
        return None if np.isnan(x) else round(float(x), 6)

    keys = ("AP", "AP50", "AP25")
    means = [value(np.nanmean(col)) if not np.isnan(col).all() else None for col in per_class.T]
    return {
        "mAP": means[0],
        "AP50": means[1],
        "AP25": means[2],
        "classes": {
            n: dict(zip(keys, map(value, row), strict=True)) for n, row in zip(names, per_class, strict=True)
        },
    }


def summarize_splits(summary: dict, splits: dict[str, list[str]]) -> dict[str, dict[str, float | None]]:
    """Means over named groups of classes (ScanNet200's head / common / tail, the paper's Table 2):
    {split: {"mAP", "AP50", "AP25"}} from `summarize`'s per-class values; classes without ground truth
    are left out, as in the overall means."""
    out = {}
    for split, names in splits.items():
        rows = [summary["classes"][n] for n in names if n in summary["classes"]]
        out[split] = {
            key: (
                round(float(np.mean(vals)), 6)
                if (vals := [r[key] for r in rows if r[key] is not None])
                else None
            )
            for key in ("AP", "AP50", "AP25")
        }
        out[split]["mAP"] = out[split].pop("AP")
    return out
