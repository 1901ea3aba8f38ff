"""liftgs-query and liftgs-eval on a briefly trained model: mask selection by correspondence, the files
they write, and their errors."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest
import torch
from click.testing import CliRunner

from liftgs.evaluation.cli import main as eval_main
from liftgs.evaluation.run import instance_predictions
from liftgs.inference.answer import AnswerRecord, Latency, QueryReport, answer_lines
from liftgs.inference.cli import main as query_main
from liftgs.inference.query import decode_queries, embed_queries, encode_cloud, load_model, select_masks
from liftgs.labeler.synth.room import CATEGORIES, OBJECT_CATEGORIES
from liftgs.schemas.text_tower import ClipTextTower
from liftgs.trainer.model.decoder import Prediction


def test_select_masks_by_correspondence_over_spans():
    masks = torch.tensor([[5.0, -5, 5], [-5.0, 5, 5], [5.0, 5, -5]])  # [m=3, N=3]
    # tokens: query A = token 0, query B = tokens 1-2, column 3 = no match
    corr = torch.tensor([[0.0, 2, 2, 0], [0.0, 2.5, -9, 0], [4.0, 0, 0, 0]])
    answers = select_masks(Prediction(masks, corr), [(0, 1), (1, 3)])
    assert [a.mask_index for a in answers] == [2, 0]  # mask 0's span sum beats mask 1's single peak
    probs = corr.softmax(-1)
    assert answers[1].score == float(probs[0, 1:3].sum())
    np.testing.assert_array_equal(answers[0].mask, [True, True, False])


def test_select_masks_answers_a_query_with_its_own_text_seeded_slots():
    """With text-seeded slots a query is answered by a slot its own tokens seeded, even where a learnable
    query's correspondence to the query is higher; without them every row competes."""
    masks = torch.tensor([[5.0, 5, 5], [5.0, -5, -5], [-5.0, 5, -5], [-5.0, -5, 5]])  # 1 learnable + 3 slots
    corr = torch.tensor([[0.0, 9, 9, 0], [1.0, 0, 0, 0], [0.0, 1, 0, 0], [0.0, 0.5, 0, 0]])
    seeded = select_masks(Prediction(masks, corr, text_slots=3), [(0, 1), (1, 3)])
    assert [a.mask_index for a in seeded] == [
        1,
        2,
    ]  # query B: slots 2-3 seeded by tokens 1-2, 2 scores higher
    assert seeded[1].score == float(corr.softmax(-1)[2, 1:3].sum())
    assert [a.mask_index for a in select_masks(Prediction(masks, corr), [(0, 1), (1, 3)])] == [1, 0]


def test_an_empty_answer_is_printed_as_one():
    def record(query, score, points, highest, box):
        return AnswerRecord(query, score, 0, points, highest, points == 0, *box, "a.ply", None)

    report = QueryReport(
        "scene0000_00",
        "store:scene0000_00",
        10,
        5,
        0.16,
        Latency(0.1, 0.0, 0.3, 0.05),
        [
            record("red box", 0.9, 3, 0.8, ([0, 0, 0], [1, 1, 1])),
            record("the yellow lamp", 1.0, 0, 0.49, (None, None)),
        ],
    )
    found, empty, _ = answer_lines(report, "q")
    assert found.startswith("'red box': score 0.900, 3 points, box [0, 0, 0]")
    assert "empty mask: no point above probability 0.5 (highest 0.490)" in empty and "box" not in empty


def test_instance_predictions_take_the_best_class():
    masks = torch.tensor([[5.0, 5, -5, -5], [-5.0, -5, -5, -5], [-5.0, 5, 5, 5]])
    corr = torch.tensor([[0.0, 3, 0], [5.0, 0, 0], [2.0, 0, 0]])  # 2 classes + no match
    preds = instance_predictions(Prediction(masks, corr), classes=[7, 9])
    assert [p.label for p in preds] == [9, 7]  # the empty mask is dropped
    expected = corr[0].softmax(-1)[1] * masks[0, :2].sigmoid().mean()
    assert abs(preds[0].score - float(expected)) < 1e-6


def test_embed_queries_pooled_and_per_token(stub_bundles):
    clip = ClipTextTower(stub_bundles["clip"])
    pooled = embed_queries(clip, ["red box", "the blue ball near the wall"])
    assert pooled.tokens.shape[0] == 2 and pooled.spans == [(0, 1), (1, 2)]
    per_token = embed_queries(clip, ["red box", "the blue ball near the wall"], per_token=True)
    ids, lengths = clip.tokenize(["red box", "the blue ball near the wall"])
    assert lengths.tolist() == (ids != clip.spec.pad_id).sum(1).tolist()  # the stub pads with 0
    assert per_token.spans == [(0, lengths[0]), (lengths[0], lengths[0] + lengths[1])]
    norms = per_token.tokens.norm(dim=1)  # unit rows: every token carries its position's code
    assert torch.allclose(norms, torch.ones(len(norms)), atol=1e-5)
    second = per_token.tokens[lengths[0] :]  # "the blue ball near the wall", wrapped: no two rows alike
    assert (second @ second.T - torch.eye(len(second))).max() < 0.99


def test_one_encoding_answers_every_query_set_as_the_full_forward(trained_run, stub_bundles, labeled_store):
    model = load_model(trained_run)[0]
    clip = ClipTextTower(stub_bundles["clip"])
    cloud = labeled_store.scene(labeled_store.scenes()[0]).chunk(0)
    encoded = encode_cloud(model, cloud.xyz, cloud.rgb)
    x, c = torch.from_numpy(cloud.xyz), torch.from_numpy(cloud.rgb)
    for texts in (["red box"], ["blue wall", "green ball", "the box"]):
        text = embed_queries(clip, texts)
        decoded = decode_queries(model, encoded, text)
        with torch.no_grad():
            full = model(x, c, torch.tensor([0, len(x)]), [text.tokens])[0]
        assert torch.equal(decoded.gaussians.means, full.gaussians.means)
        for ours, reference in zip(decoded.predictions, full.predictions, strict=True):
            assert ours.correspondence.shape == (len(reference.masks), len(texts) + 1)
            assert torch.allclose(ours.masks, reference.masks, atol=1e-5)
            assert torch.allclose(ours.correspondence, reference.correspondence, atol=1e-5)


def test_query_cli_writes_answers_ply_and_png(run_args, labeled_store, tmp_path: Path):
    scene = labeled_store.scenes()[0]
    out = tmp_path / "q"
    args = run_args
    result = CliRunner().invoke(
        query_main, [*args, "--scene", scene, "--out", str(out), "red box", "green ball"]
    )
    assert result.exit_code == 0, result.output
    assert "latency: load" in result.output
    answers = json.loads((out / "answers.json").read_text())
    assert set(answers["latency"]) == {"load_s", "text_s", "encode_s", "decode_s"}
    cloud = labeled_store.scene(scene).chunk(0)
    masks = np.load(out / "masks.npz")["masks"]
    assert masks.shape == (2, len(cloud.xyz)) and masks.sum(1).tolist() == [
        a["points"] for a in answers["answers"]
    ]
    probabilities = np.load(out / "masks.npz")["probabilities"]
    for a, p in zip(answers["answers"], probabilities, strict=True):
        assert 0 <= a["score"] <= 1
        assert a["max_probability"] == pytest.approx(float(p.max()), abs=1e-6)
        assert (a["points"] == 0) == (a["max_probability"] <= 0.5)
        ply = o3d.io.read_point_cloud(str(out / a["ply"]))
        assert len(ply.points) == len(cloud.xyz)
        highlighted = (np.asarray(ply.colors)[:, 0] > 0.99) & (np.asarray(ply.colors)[:, 2] < 0.5)
        assert highlighted.sum() >= a["points"] * 0.99  # the masked points (plus any already that colour)
        if a["points"]:
            picked = cloud.xyz[highlighted]
            assert np.all(np.asarray(a["box_min"]) <= picked.min(0) + 1e-3)
        png = cv2.imread(str(out / a["png"]))
        assert png.shape[1] == 4 * 320 and png.shape[0] == 240
    tokens = CliRunner().invoke(
        query_main, [*args, "--scene", scene, "--out", str(out), "--tokens", "red box"]
    )
    assert tokens.exit_code == 0, tokens.output
    bad = CliRunner().invoke(query_main, [*args[:-2], "--store", str(tmp_path), "--scene", scene, "x"])
    assert bad.exit_code == 2 and "liftgs-query:" in bad.output
    missing = CliRunner().invoke(query_main, ["--ckpt", str(tmp_path), *args[2:], "--scene", scene, "x"])
    assert missing.exit_code == 2 and "no checkpoint" in missing.output
    if not torch.cuda.is_available():
        no_gpu = CliRunner().invoke(query_main, [*args, "--scene", scene, "--device", "cuda", "x"])
        assert no_gpu.exit_code == 2 and "0 CUDA device(s) visible" in no_gpu.output, no_gpu.output


def test_eval_cli_instseg_and_refer(run_args, labeled_store, tmp_path: Path):
    args = run_args
    out = tmp_path / "e"
    result = CliRunner().invoke(eval_main, [*args, "--task", "instseg", "--out", str(out)])
    assert result.exit_code == 0, result.output
    report = json.loads((out / "instseg.json").read_text())
    assert set(report["classes"]) == set(OBJECT_CATEGORIES)  # room surfaces left out
    assert report["mAP"] is None or 0 <= report["mAP"] <= 1
    # the synthetic rooms' categories are not a benchmark's class set: the output says so
    assert set(report["class_set"].split(",")) == set(OBJECT_CATEGORIES)
    assert "not a benchmark's class set (ScanNet20/200)" in result.output
    scene = labeled_store.scenes()[0]
    points = len(labeled_store.scene(scene).chunk(0).xyz)
    for line in (out / "scannet_pred" / f"{scene}.txt").read_text().splitlines():
        mask_file, label, score = line.split()
        assert CATEGORIES[int(label)] in OBJECT_CATEGORIES and 0 <= float(score) <= 1
        assert len((out / "scannet_pred" / mask_file).read_text().split()) == points
    cloud = labeled_store.scene(scene).chunk(0)
    objects = [int(i) for i in np.unique(cloud.gt_instance) if i > 0]
    refer = tmp_path / "refer.json"
    refer.write_text(
        json.dumps([{"scene_id": scene, "object_id": i, "description": "the red box"} for i in objects])
    )
    result = CliRunner().invoke(
        eval_main, [*args, "--task", "refer", "--refer", str(refer), "--out", str(out)]
    )
    assert result.exit_code == 0, result.output
    acc = json.loads((out / "refer.json").read_text())
    assert acc["overall"]["count"] == len(objects)
    assert acc["unique"]["count"] + acc["multiple"]["count"] == len(objects)
    assert acc["axis_aligned"] == []
    assert f"boxes of 1 scene(s) ({scene}) scored in the scan's own frame" in result.output
    # ScanRefer's frame: with the scans folder, boxes are taken after <scene>.txt's axisAlignment
    c, s_ = np.cos(np.pi / 6), np.sin(np.pi / 6)
    matrix = [c, -s_, 0, 1.5, s_, c, 0, -2.0, 0, 0, 1, 0, 0, 0, 0, 1]
    (tmp_path / "scans" / scene).mkdir(parents=True)
    (tmp_path / "scans" / scene / f"{scene}.txt").write_text("axisAlignment = " + " ".join(map(str, matrix)))
    result = CliRunner().invoke(
        eval_main,
        [
            *args,
            "--task",
            "refer",
            "--refer",
            str(refer),
            "--meshes",
            str(tmp_path / "scans"),
            "--out",
            str(out),
        ],
    )
    assert result.exit_code == 0, result.output
    aligned = json.loads((out / "refer.json").read_text())
    assert aligned["axis_aligned"] == [scene] and aligned["overall"]["count"] == len(objects)
    assert "scan's own frame" not in result.output
    missing = CliRunner().invoke(eval_main, [*args, "--task", "refer", "--out", str(out)])
    assert missing.exit_code == 2 and "needs --refer" in missing.output
    if not torch.cuda.is_available():
        no_gpu = CliRunner().invoke(eval_main, [*args, "--task", "instseg", "--device", "cuda:0"])
        assert no_gpu.exit_code == 2 and "use --device cpu" in no_gpu.output, no_gpu.output


def test_zero_shot_metrics_on_a_trained_model(trained_run, stub_bundles, labeled_store, synth_scan):
    from liftgs.evaluation.zero_shot import summarize_zero_shot, zero_shot_queries
    from liftgs.labeler.synth.scan import read_ground_truth

    model = load_model(trained_run)[0]
    clip = ClipTextTower(stub_bundles["clip"])
    cloud = labeled_store.scene(synth_scan.name).chunk(0)
    objects = read_ground_truth(synth_scan)["instances"]
    queries = [f"the {o['color']} {o['category']}" for o in objects]
    results = zero_shot_queries(model, clip, cloud, queries, [o["instance_id"] for o in objects])
    assert len(results) == len(objects)
    for r in results:
        assert 0 <= r.iou <= 1 and 0 <= r.sensitivity <= 1 and 0 <= r.box_iou <= 1
        assert r.oracle_iou >= r.iou  # the chosen slot is one of those the oracle picks from
    summary = summarize_zero_shot(results)
    assert summary["queries"] == len(objects) and 0 <= summary["Acc@0.5"] <= summary["Acc@0.25"] <= 1
    # the same query repeated for every object: rotating the texts changes nothing, so sensitivity is 0
    same = zero_shot_queries(model, clip, cloud, [queries[0]] * 3, [objects[0]["instance_id"]] * 3)
    assert all(r.sensitivity == 0.0 for r in same)
