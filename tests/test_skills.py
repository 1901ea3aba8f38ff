"""Grounding skills scored per query set (evaluation.skills), and the lifting baseline's thresholds."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from liftgs.evaluation.lifting import lifted_masks, no_match_threshold
from liftgs.evaluation.skills import method_skills, model_skills, no_match_summary, summarize_skills
from liftgs.inference.query import select_masks
from liftgs.trainer.model.decoder import Prediction


def test_no_match_precision_recall_and_f1_by_hand():
    absent = [True, True, True, False, False, False, False]
    said = [True, True, False, True, False, False, False]  # 2 of 3 absent found, 1 present refused
    summary = no_match_summary(absent, said)
    assert summary["no_match_precision"] == pytest.approx(2 / 3)
    assert summary["no_match_recall"] == pytest.approx(2 / 3)
    assert summary["no_match_f1"] == pytest.approx(2 / 3)
    assert (summary["queries"], summary["present_queries"]) == (3, 4)
    never = no_match_summary(absent, [False] * 7)
    assert never["no_match_precision"] is None and never["no_match_recall"] == 0 and never["no_match_f1"] == 0
    assert no_match_summary([False, False], [True, False])["no_match_f1"] is None  # nothing absent asked


def test_the_no_match_threshold_is_the_f1_best_one():
    """Against a brute force over every threshold on a fine grid."""
    rng = np.random.default_rng(0)
    absent = rng.random(40) < 0.3
    scores = np.where(absent, rng.normal(0.4, 0.2, 40), rng.normal(0.7, 0.2, 40))
    t = no_match_threshold(list(scores), list(absent))

    def f1(threshold: float) -> float:
        said = scores < threshold
        return 2 * (said & absent).sum() / (said.sum() + absent.sum())

    grid = np.linspace(scores.min() - 0.1, scores.max() + 0.1, 20001)
    assert f1(t) == pytest.approx(max(f1(g) for g in grid))


def test_lifted_masks_drop_points_below_the_cosine():
    xyz = np.array([[0, 0, 0], [0.01, 0, 0], [0.02, 0, 0]], np.float32)
    features = np.array([[1, 0], [0.6, 0.8], [0, 1]], np.float32)
    text = np.array([[1, 0], [0, 1]], np.float32)
    assert lifted_masks(features, xyz, text)[0].tolist() == [True, False, False]
    assert lifted_masks(features, xyz, text, min_cosine=0.9)[1].tolist() == [False, False, True]


def test_a_slot_surer_of_no_match_answers_no_match():
    """The chosen slot's no-match column (paper eq. 2's extra column) against its query's probability."""
    masks = torch.tensor([[5.0, 5.0, -5.0], [5.0, -5.0, -5.0]])
    corr = torch.tensor([[3.0, 0.0, 0.0], [0.0, 0.0, 3.0]])  # slot 0: query 0; slot 1: no match
    a, b = select_masks(Prediction(masks, corr, text_slots=2), [(0, 1), (1, 2)])
    assert not a.says_no_match and b.says_no_match
    assert b.no_match == pytest.approx(float(corr[1].softmax(-1)[-1]))


def test_method_skills_score_each_set_and_ask_every_query_for_no_match():
    xyz = np.array([[0, 0, 0], [0.05, 0, 0], [3, 0, 0], [3.05, 0, 0]], np.float32)
    gt = np.array([1, 1, 2, 2])
    answers = {"the red box": [1, 1, 0, 0], "the box": [0, 0, 1, 1], "the blue lamp": [0, 0, 0, 0]}
    asked: list[list[str]] = []

    def method(texts: list[str]):
        asked.append(texts)
        masks = [np.array(answers[t], bool) for t in texts]
        return masks, [1.0] * len(texts), [not m.any() for m in masks]

    sets = {
        "unique_colour": [("the red box", 1)],
        "category": [("the box", 1)],
        "absent": [("the blue lamp", 0)],
    }
    results = method_skills(method, xyz, gt, sets)
    summary = summarize_skills(results)
    assert summary["unique_colour"]["mask_iou"] == 1.0 and summary["category"]["mask_iou"] == 0.0
    assert summary["present"]["queries"] == 2 and summary["present"]["mask_iou"] == 0.5
    assert summary["absent"]["no_match_f1"] == 1.0
    assert asked[-1] == ["the red box", "the box", "the blue lamp"]  # the no-match decode: every query


def test_the_model_is_scored_per_skill(labeled_store, stub_bundles, synth_scan):
    from liftgs.labeler.synth.queries import skill_queries
    from liftgs.labeler.synth.scan import read_ground_truth
    from liftgs.schemas.text_tower import ClipTextTower
    from liftgs.trainer.checkpoint import build_model

    clip = ClipTextTower(stub_bundles["clip"])
    torch.manual_seed(0)
    model = build_model("small", clip.spec.embed_dim, 0.05, True).eval()
    cloud = labeled_store.scene(synth_scan.name).chunk(0)
    queries = skill_queries(
        read_ground_truth(synth_scan), ["box", "table", "cylinder", "sphere", "chair", "lamp"]
    )
    sets = {k: [(q.text, q.instance_id) for q in v][:2] for k, v in queries.items()}  # two per set: fast
    summary = summarize_skills(model_skills(model, clip, cloud, sets))
    assert (
        summary["unique_colour"]["queries"] == len(sets["unique_colour"]) == 2
    )  # basic rooms: colours unique
    assert "shared_colour" not in summary  # no object shares a colour in a basic room
    assert summary["absent"]["queries"] == 2 and summary["absent"]["present_queries"] == 2 + len(
        sets["category"]
    )
    assert 0.0 <= summary["present"]["mask_iou"] <= 1.0
