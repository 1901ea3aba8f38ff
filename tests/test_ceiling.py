"""The pseudo-labels' ceiling (evaluation.ceiling: lifting with the true objects) against a float64 loop
over the objects, and on a labeled synthetic room."""

from __future__ import annotations

import numpy as np

from liftgs.evaluation.ceiling import ceiling_method, ceiling_scores, instance_features
from liftgs.evaluation.skills import method_skills, summarize_skills


def _room(rng: np.random.Generator):
    """Three objects (ids 2, 5, 9; 9 has 2 points) and background, unit features with some rows unseen."""
    gt = np.repeat([0, 2, 5, 9], [30, 40, 50, 2])
    features = rng.normal(size=(len(gt), 8)).astype(np.float32)
    features[gt == 2, 0] += 4.0  # object 2 leans to axis 0, object 5 to axis 1
    features[gt == 5, 1] += 4.0
    features /= np.linalg.norm(features, axis=1, keepdims=True)
    features[rng.random(len(gt)) < 0.2] = 0.0  # no segment saw these points
    return features, gt


def test_object_features_are_the_unit_means_of_their_seen_points():
    features, gt = _room(np.random.default_rng(0))
    ids, means = instance_features(features, gt, min_points=1)
    assert ids.tolist() == [2, 5, 9]
    for i, mean in zip(ids, means, strict=True):
        rows = [features[p].astype(np.float64) for p in range(len(gt)) if gt[p] == i and features[p].any()]
        reference = np.sum(rows, axis=0)
        np.testing.assert_allclose(mean, reference / np.linalg.norm(reference), atol=1e-6)
    assert instance_features(features, gt, min_points=3)[0].tolist() == [2, 5]  # 9 has too few points


def test_a_query_takes_the_nearest_object_whole_and_says_no_match_below_the_threshold():
    features, gt = _room(np.random.default_rng(1))
    text = {"a": [1.0, 0, 0, 0, 0, 0, 0, 0], "b": [0, 1.0, 0, 0, 0, 0, 0, 0], "c": [0, 0, 0, 0, 0, 0, 0, 1.0]}

    def encode(texts: list[str]) -> np.ndarray:
        return np.array([text[t] for t in texts], np.float32)

    scores = ceiling_scores(features, gt, encode(["a", "b", "c"]), min_points=3)
    assert scores[0] > 0.8 and scores[1] > 0.8 and abs(scores[2]) < 0.3
    method = ceiling_method(features, gt, encode, threshold=0.5, min_points=3)
    masks, sensitivities, said = method(["a", "b", "c"])
    assert (masks[0] == (gt == 2)).all() and (masks[1] == (gt == 5)).all()
    assert said == [False, False, True]
    assert sensitivities[0] == 1.0  # rotated, "a" gets object 5's points: no overlap with object 2's
    assert method(["a"])[1] == [0.0]  # nothing to rotate with


def test_a_room_without_objects_answers_no_match_with_empty_masks():
    features, _ = _room(np.random.default_rng(2))
    method = ceiling_method(features, np.zeros(len(features), np.int64), lambda t: np.eye(8)[: len(t)], 0.0)
    masks, _, said = method(["a", "b"])
    assert not any(m.any() for m in masks) and said == [True, True]


def test_the_ceiling_finds_the_stub_colour_queries_on_a_labeled_room(lifted_room):
    """Each query's answer is a true object whole (IoU 1 or 0 with its own), most of them its own."""
    room = lifted_room
    method = ceiling_method(room.features, room.cloud.gt_instance, room.encode, -1.0)
    results = method_skills(method, room.cloud.xyz, room.cloud.gt_instance, {"unique_colour": room.queries})
    ious = [r.iou for r in results.present["unique_colour"]]
    assert all(iou in (0.0, 1.0) for iou in ious), ious
    summary = summarize_skills(results)
    assert summary["unique_colour"]["mask_iou"] > 0.5, summary
    assert summary["absent"]["no_match_recall"] is None  # threshold -1: nothing absent asked, none said
