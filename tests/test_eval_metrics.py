"""Evaluation metrics against hand-worked cases: ScanNet-protocol instance AP, box IoU and grounding Acc@k."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from liftgs.evaluation.grounding import GroundingResult, box_iou, grounding_accuracy, points_box
from liftgs.evaluation.instance_ap import OVERLAPS, InstancePrediction, average_precision, summarize

# 1000 points: instance 1 (class 4) on 0..199, instance 2 (class 5) on 200..449, void (class 1) 450..999
GT_INSTANCE = np.zeros(1000, int)
GT_INSTANCE[:200], GT_INSTANCE[200:450] = 1, 2
GT_LABEL = np.ones(1000, int)
GT_LABEL[:200], GT_LABEL[200:450] = 4, 5
LABELS = [4, 5]


def mask(*ranges: tuple[int, int]) -> np.ndarray:
    m = np.zeros(1000, bool)
    for lo, hi in ranges:
        m[lo:hi] = True
    return m


def ap_of(preds: list[InstancePrediction]) -> np.ndarray:
    return average_precision([(GT_INSTANCE, GT_LABEL, preds)], LABELS)


def test_perfect_predictions_score_one_and_missing_class_zero():
    ap = ap_of([InstancePrediction(mask((0, 200)), 4, 0.9)])
    assert np.all(ap[0] == 1.0) and np.all(ap[1] == 0.0)  # class 5 has ground truth, no prediction
    summary = summarize(ap, ["box", "table"])
    assert summary["mAP"] == 0.5 and summary["classes"]["box"] == {"AP": 1.0, "AP50": 1.0, "AP25": 1.0}


def test_duplicate_is_a_false_positive_below_the_match():
    # A: IoU 0.78 (points 0..155 of 200), B: IoU 0.6 (0..120); B's lower score makes it the FP, ranked
    # after the TP: precision 1 at every recall, AP 1 while A matches (thresholds 0.50 .. 0.75), then 0
    preds = [InstancePrediction(mask((0, 156)), 4, 0.9), InstancePrediction(mask((0, 120)), 4, 0.5)]
    ap = ap_of(preds)[0]
    expected = np.where(OVERLAPS < 0.78, 1.0, 0.0)
    np.testing.assert_allclose(ap, expected)
    assert summarize(ap_of(preds), ["box", "table"])["classes"]["box"]["AP"] == pytest.approx(6 / 9)


def test_higher_scored_false_positive_by_the_benchmark_integration():
    # A false positive (class 5's points predicted as class 4) scored 0.95 above a TP scored 0.5.
    # Scores ascending [0.5 TP, 0.95 FP]: curve points (p 0.5, r 1), (p 0, r 0), then the artificial
    # (p 1, r 0); recall padded [1, 1, 0, 0, 0] gives step widths [0.5, 0.5, 0]:
    # AP = 0.5 * 0.5 + 0 * 0.5 + 1 * 0 = 0.25.
    preds = [InstancePrediction(mask((0, 200)), 4, 0.5), InstancePrediction(mask((200, 450)), 4, 0.95)]
    np.testing.assert_allclose(ap_of(preds)[0], 0.25)


def test_predictions_on_void_and_tiny_ones_are_not_counted():
    void = InstancePrediction(mask((500, 900)), 4, 0.99)  # all on void points: ignored, not a FP
    tiny = InstancePrediction(mask((300, 350)), 4, 0.99)  # 50 points < 100: dropped
    ap = ap_of([InstancePrediction(mask((0, 200)), 4, 0.5), void, tiny])
    np.testing.assert_allclose(ap[0], 1.0)


def test_small_ground_truth_is_not_evaluated():
    gt_instance = GT_INSTANCE.copy()
    gt_instance[:150] = 3  # instance 1 shrinks to 50 points: below 100, class 4's only other is 3
    gt_label = GT_LABEL.copy()
    ap = average_precision([(gt_instance, gt_label, [InstancePrediction(mask((150, 200)), 4, 0.9)])], LABELS)
    assert ap[0, 0] == 0.0  # instance 3 (150 points) is evaluated and missed; the tiny prediction dropped
    gt_instance[:150] = 0
    gt_label[:150] = 1  # now class 4 has only the 50-point instance: no evaluated ground truth
    ap = average_precision([(gt_instance, gt_label, [])], LABELS)
    assert np.isnan(ap[0]).all()
    assert summarize(ap, ["box", "table"])["classes"]["box"]["AP"] is None


def test_box_iou_by_hand():
    a = np.array([[0, 0, 0], [2, 2, 2]], float)
    b = np.array([[1, 1, 1], [3, 3, 3]], float)
    assert box_iou(a, b) == pytest.approx(1 / 15)  # 1 / (8 + 8 - 1)
    assert box_iou(a, a) == pytest.approx(1.0, abs=1e-8) and box_iou(a, a + 5) == 0.0
    xyz = np.array([[0, 1, 2], [1, -1, 0.5], [0.5, 0, 3]])
    np.testing.assert_array_equal(points_box(xyz), [[0, -1, 0.5], [1, 1, 3]])


def test_grounding_accuracy_splits():
    results = [GroundingResult(0.6, False), GroundingResult(0.3, False), GroundingResult(0.1, True)]
    acc = grounding_accuracy(results)
    assert acc["overall"] == {"Acc@0.25": pytest.approx(2 / 3), "Acc@0.5": pytest.approx(1 / 3), "count": 3}
    assert acc["unique"]["Acc@0.25"] == 1.0 and acc["unique"]["Acc@0.5"] == 0.5
    assert acc["multiple"] == {"Acc@0.25": 0.0, "Acc@0.5": 0.0, "count": 1}
    assert grounding_accuracy([])["overall"]["Acc@0.5"] is None


def test_an_iou_of_exactly_one_half_fails_acc_at_one_half_as_in_scanrefer():
    """ScanRefer divides by union + 1e-8: a box IoU of exactly 0.5 does not count for Acc@0.5."""
    a = np.array([[0, 0, 0], [2, 1, 1]], float)
    b = np.array([[0, 0, 0], [1, 1, 1]], float)  # inside a: intersection 1, union 2
    iou = box_iou(a, b)
    assert iou < 0.5 and iou == pytest.approx(0.5, abs=1e-8)
    assert grounding_accuracy([GroundingResult(iou, False)])["overall"]["Acc@0.5"] == 0.0


def test_a_class_whose_predictions_all_fall_on_void_scores_zero_where_the_official_script_crashes():
    """Scoreable ground truth and predictions, none of which counts at a threshold (all on void): the
    official script raises IndexError at y_true_sorted_cumsum[-1]; liftgs scores 0."""
    ap = ap_of([InstancePrediction(mask((500, 900)), 4, 0.9)])
    np.testing.assert_array_equal(ap[0], 0.0)


def test_scanrefers_unique_and_multiple_count_described_objects_by_scanrefer_class():
    """ScanRefer's split: classes through the label table (otherfurniture and unmapped names are
    "others"); only objects that have descriptions count."""
    from liftgs.evaluation.run import Expression, scanrefer_class, scanrefer_multiple
    from liftgs.schemas.scannet_labels import LabelMap

    labels = LabelMap(
        Path("t.tsv"),
        "nyu40id",
        "",
        np.zeros(1, np.int32),
        {"office chair": 5, "chair": 5, "couch": 6, "box": 39},
    )
    expressions = [
        Expression("s", 1, "the chair by the door", "office_chair"),
        Expression("s", 1, "a chair", "office_chair"),
        Expression("s", 2, "the other chair", "chair"),
        Expression("s", 3, "the couch", "couch"),
        Expression("s", 4, "a box", "box"),
        Expression("s", 5, "a thing", "mystery"),
    ]
    multiple = scanrefer_multiple(expressions, scanrefer_class(None, labels, nyu40=True))  # type: ignore[arg-type]
    assert multiple == {1: True, 2: True, 3: False, 4: True, 5: True}


def test_reports_are_written_from_their_dataclass_and_read_back_through_it(tmp_path):
    """instseg.json / refer.json keep the benchmarks' keys ("AP50", "Acc@0.25") and read back equal."""
    import json

    from liftgs.evaluation.reports import Accuracy, ClassAP, InstanceReport, ReferReport, Source

    classes = {"chair": ClassAP(0.5, 0.6, 0.7), "bed": ClassAP(None, None, None)}
    source = Source(checkpoint_step=3, component_radius=0.16)
    inst = InstanceReport(
        ["s0"], "ScanNet20", 0.5, 0.6, 0.7, classes, source, {"head": ClassAP(0.5, 0.6, 0.7)}
    )
    path = inst.write(tmp_path)
    assert InstanceReport.read(path) == inst and inst.benchmark_classes
    data = json.loads(path.read_text())
    assert data["classes"]["chair"] == {"AP": 0.5, "AP50": 0.6, "AP25": 0.7} and data["checkpoint_step"] == 3
    assert data["splits"]["head"] == {"mAP": 0.5, "AP50": 0.6, "AP25": 0.7}
    refer = ReferReport(
        ["s0"], {"overall": Accuracy(0.5, 0.25, 4)}, Source(pred="p.json", gt="scans"), missing=1
    )
    path = refer.write(tmp_path)
    assert ReferReport.read(path) == refer
    assert json.loads(path.read_text())["overall"] == {"Acc@0.25": 0.5, "Acc@0.5": 0.25, "count": 4}


def test_any_class_with_prepare_predict_score_runs_as_an_evaluator(tmp_path):
    """The interface a new benchmark implements: prepare lists the scenes, predict runs once per scene in
    that order, score's report is written to OUT/<task>.json."""
    from liftgs.evaluation.evaluators import EVALUATORS, run_evaluator
    from liftgs.evaluation.reports import Accuracy, ReferReport, Source

    class Toy:
        task = "refer"

        def __init__(self):
            self.seen = []

        def prepare(self):
            return ["b", "a"]

        def predict(self, scene):
            self.seen.append(scene)

        def score(self):
            return ReferReport(self.seen, {"overall": Accuracy(1.0, 1.0, len(self.seen))}, Source())

    toy = Toy()
    report = run_evaluator(toy, tmp_path)
    assert toy.seen == ["b", "a"] and ReferReport.read(tmp_path / "refer.json") == report
    assert set(EVALUATORS) == {"instseg", "refer"} and all(len(pair) == 2 for pair in EVALUATORS.values())
