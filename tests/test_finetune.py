"""Fine-tuning with 3D labels: scene selection by data ratio, the labeled samples (category and
expression queries, per-point targets), the 3D loss, --init and the CLI."""

from __future__ import annotations

import json
from dataclasses import replace
from itertools import islice
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from liftgs.schemas.categories import ROOM_SURFACES
from liftgs.schemas.text_tower import ClipTextTower
from liftgs.trainer.checkpoint import build_model
from liftgs.trainer.cli import main as train_main
from liftgs.trainer.data.labeled import FinetuneConfig, LabeledDataset, select_scenes
from liftgs.trainer.finetune import point_loss
from liftgs.trainer.losses.grounding import dice_loss, mask_bce
from liftgs.trainer.model.decoder import Prediction
from liftgs.trainer.model.gaussians import Gaussians
from liftgs.trainer.model.lift_gs import SampleOutput
from liftgs.trainer.objective import LossWeights
from liftgs.trainer.train import init_weights


def test_select_scenes_is_seeded_nested_and_at_least_one():
    names = [f"s{i}" for i in range(20)]
    assert select_scenes(names, 0.1, 0) == select_scenes(names, 0.1, 0)
    assert len(select_scenes(names, 0.2, 0)) == 4 and len(select_scenes(names, 0.01, 0)) == 1
    assert set(select_scenes(names, 0.2, 0)) <= set(select_scenes(names, 0.5, 0))  # more data adds scenes
    assert select_scenes(names, 1.0, 3) == sorted(names)
    with pytest.raises(ValueError, match="data_ratio"):
        select_scenes(names, 0.0, 0)


def test_instseg_samples_query_categories_of_gt_instances(labeled_store, stub_bundles):
    config = FinetuneConfig(clip=str(stub_bundles["clip"]), task="instseg", min_points=5, max_targets=2)
    dataset = LabeledDataset([labeled_store], config)
    clip = ClipTextTower(stub_bundles["clip"])
    scene = labeled_store.scene(labeled_store.scenes()[0])
    left_out = 0
    for _, sample in islice(iter(dataset), 3):
        chunk = scene.chunk(sample.ref.chunk)
        assert len(sample.targets) and sample.targets.shape[1] == len(chunk.xyz)
        for target, token in zip(sample.targets.numpy(), sample.target_tokens.tolist(), strict=True):
            ids = np.unique(chunk.gt_instance[target])
            assert len(ids) == 1 and ids[0] > 0 and target.sum() == (chunk.gt_instance == ids[0]).sum()
            label = np.bincount(chunk.gt_label[target]).argmax()
            name = dataset.names[int(label)]
            assert name not in ROOM_SURFACES
            expected = torch.from_numpy(clip.encode_texts([name])[0][0])
            assert torch.allclose(sample.tokens[token], expected)
        # every category name the chunk lacks is a query, as at evaluation (a distractor answered
        # no-match); a category in the chunk is queried only if it has a target (max_targets=2 leaves
        # some out), never taught as absent
        in_chunk = {
            dataset.names[int(np.bincount(chunk.gt_label[chunk.gt_instance == i]).argmax())]
            for i in np.unique(chunk.gt_instance)
            if i > 0
        } & set(dataset.names.values())
        targeted = {
            dataset.names[int(np.bincount(chunk.gt_label[t]).argmax())] for t in sample.targets.numpy()
        }
        queried = {
            n
            for n in dataset.names.values()
            if any(torch.equal(q, dataset.embedding[n]) for q in sample.tokens)
        }
        assert queried == (set(dataset.names.values()) - in_chunk) | targeted
        assert len(sample.tokens) == len(queried) > len(sample.targets)
        left_out += len(in_chunk - targeted)
    assert left_out, "max_targets=2 should leave some present category without a target"


def test_instseg_samples_can_query_only_the_chunks_categories(labeled_store, stub_bundles):
    config = FinetuneConfig(
        clip=str(stub_bundles["clip"]), task="instseg", min_points=5, max_targets=2, all_categories=False
    )
    for _, sample in islice(iter(LabeledDataset([labeled_store], config)), 3):
        assert sorted(set(sample.target_tokens.tolist())) == list(range(len(sample.tokens)))


def test_refer_samples_target_the_expressions_object(labeled_store, stub_bundles, synth_scan):
    config = FinetuneConfig(clip=str(stub_bundles["clip"]), task="refer", min_points=5)
    dataset = LabeledDataset([labeled_store], config)
    rows = {
        r["description"]: r["object_id"] for r in json.loads((synth_scan / "liftgs_refer.json").read_text())
    }
    clip = ClipTextTower(stub_bundles["clip"])
    embedded = {d: clip.encode_texts([d])[0][0] for d in rows}
    scene = labeled_store.scene(labeled_store.scenes()[0])
    checked = 0
    for _, sample in islice(iter(dataset), 4):
        chunk = scene.chunk(sample.ref.chunk)
        for target, token in zip(sample.targets.numpy(), sample.target_tokens.tolist(), strict=True):
            (object_id,) = np.unique(chunk.gt_instance[target])
            candidates = [d for d, e in embedded.items() if np.allclose(e, sample.tokens[token].numpy())]
            assert any(rows[d] == object_id for d in candidates)
            checked += 1
    assert checked


def test_point_loss_matches_the_terms_on_a_known_assignment():
    n = 50
    targets = torch.zeros(2, n, dtype=torch.bool)
    targets[0, :20], targets[1, 30:] = True, True
    masks = torch.randn(3, n)
    masks[2] = torch.where(targets[0], 6.0, -6.0)  # mask 2 is target 0, mask 0 is target 1
    masks[0] = torch.where(targets[1], 6.0, -6.0)
    corr = torch.full((3, 3), -4.0)
    corr[2, 0] = corr[0, 1] = 4.0
    corr[1, 2] = 4.0  # mask 1: no match
    g = Gaussians(
        *(torch.zeros(n, k) for k in (3, 4, 3)), torch.zeros(n), torch.zeros(n, 3), torch.zeros(n, 2)
    )
    out = SampleOutput(g, [Prediction(masks, corr)])
    weights = LossWeights(pixels=n)
    terms = point_loss(out, targets, torch.tensor([0, 1]), weights)
    matched = masks[[2, 0]]
    assert terms["mask_bce"] == pytest.approx(15 * float(mask_bce(matched, targets.float())), rel=1e-5)
    assert terms["dice"] == pytest.approx(6 * float(dice_loss(matched, targets.float())), rel=1e-5)
    assert float(terms["total"]) < 1.0


@pytest.mark.parametrize("match_learnable", [False, True])
def test_point_loss_trains_the_learnable_queries_masks_only_when_asked(match_learnable):
    """Two targets of distinct names go to their names' text-seeded slots; with match_learnable they
    are also Hungarian-matched among the learnable queries (pretraining's objective): learnable query 1
    is target 0 and query 0 is target 1, so the mask BCE is the mean of both matchings' and those two
    queries' masks get its gradient. Without it the learnable masks get none."""
    n, learnable = 40, 3
    targets = torch.zeros(2, n, dtype=torch.bool)
    targets[0, :15], targets[1, 25:] = True, True
    init = torch.randn(learnable + 2, n)
    init[1], init[0] = torch.where(targets[0], 5.0, -5.0), torch.where(targets[1], 5.0, -5.0)
    masks = init.clone().requires_grad_(True)
    corr = torch.full((learnable + 2, 3), -3.0)
    corr[1, 0] = corr[0, 1] = corr[2, 2] = 3.0  # query 2: no match
    g = Gaussians(
        *(torch.zeros(n, k) for k in (3, 4, 3)), torch.zeros(n), torch.zeros(n, 3), torch.zeros(n, 2)
    )
    out = SampleOutput(g, [Prediction(masks, corr, text_slots=2)])
    weights = LossWeights(pixels=n)
    terms = point_loss(out, targets, torch.tensor([0, 1]), weights, match_learnable=match_learnable)
    (terms["mask_bce"] + terms["dice"]).backward()
    text_bce = float(mask_bce(init[learnable:], targets.float()))
    learnable_bce = float(mask_bce(init[[1, 0]], targets.float()))
    grad = masks.grad.abs().sum(1)
    if match_learnable:
        expected = 15 * (text_bce + learnable_bce) / 2
        assert float(terms["mask_bce"]) == pytest.approx(expected, rel=1e-5)
        assert grad[0] > 0 and grad[1] > 0 and grad[2] == 0
    else:
        assert float(terms["mask_bce"]) == pytest.approx(15 * text_bce, rel=1e-5)
        assert float(grad[:learnable].sum()) == 0.0
    assert float(grad[learnable:].min()) > 0


def test_init_weights_loads_the_pretrained_model(trained_run):
    state = torch.load(trained_run / "checkpoint.pt", weights_only=True)
    model = build_model("small", state["text_dim"])
    init_weights(model, trained_run, state["text_dim"], 0.05)
    for k, v in model.state_dict().items():
        assert torch.equal(v, state["model"][k]), k
    with pytest.raises(ValueError, match="text embeddings"):
        init_weights(model, trained_run, state["text_dim"] + 1, 0.05)


def test_finetune_cli_from_a_pretrained_run(trained_run, labeled_store, stub_bundles, tmp_path: Path):
    config = tmp_path / "ft.json"
    config.write_text('{"warmup": 1, "losses": {"pixels": 512}}')
    args = ["--store", str(labeled_store.root), "--config", str(config), "--steps", "2", "--finetune"]
    args += ["--clip", str(stub_bundles["clip"])]
    result = CliRunner().invoke(
        train_main, [*args, "--out", str(tmp_path / "ft"), "--init", str(trained_run)]
    )
    assert result.exit_code == 0, result.output
    state = torch.load(tmp_path / "ft" / "checkpoint.pt", weights_only=True)
    assert state["config"]["finetune"]["init"] == str(trained_run)
    rows = (tmp_path / "ft" / "scalars.csv").read_text().splitlines()
    assert rows[0].split(",")[2:] == ["mask_bce", "dice", "token", "total"] and len(rows) == 3
    missing = CliRunner().invoke(train_main, [*args[:-2], "--out", str(tmp_path / "x")])
    assert missing.exit_code != 0 and "needs --clip" in missing.output
    bad = CliRunner().invoke(train_main, [*args, "--out", str(tmp_path / "y"), "--data-ratio", "0"])
    assert bad.exit_code == 2 and "data_ratio" in bad.output


def test_finetune_loss_falls_from_scratch(labeled_store, stub_bundles, tmp_path: Path):
    from liftgs.trainer.train import TrainConfig, train

    tune = FinetuneConfig(clip=str(stub_bundles["clip"]), task="instseg", min_points=5)
    config = TrainConfig(steps=12, warmup=2, lr=1e-3, preview_every=0, finetune=tune)
    config = replace(config, data=replace(config.data, augment=None))
    losses = train([labeled_store], tmp_path / "run", config, progress=False)
    assert np.mean(losses[-3:]) < 0.8 * np.mean(losses[:3])


def test_finetuning_teaches_absent_category_names_no_match(labeled_store, stub_bundles, tmp_path: Path):
    """The text-seeded slots of category names the chunk lacks answer no-match with weight
    losses.text_no_match: after the same steps, their no-match probability is higher at 1.0 than at
    DETR's 0.1 (the weight every other unmatched query keeps)."""
    from liftgs.inference.query import load_model
    from liftgs.trainer.train import TrainConfig, train

    tune = FinetuneConfig(clip=str(stub_bundles["clip"]), task="instseg", min_points=5)
    samples = [s for _, s in islice(iter(LabeledDataset([labeled_store], tune)), 4)]
    config = TrainConfig(steps=5, warmup=1, lr=3e-3, preview_every=0, text_queries=True, finetune=tune)
    config = replace(config, data=replace(config.data, augment=None))

    def absent_no_match(run: Path) -> float:
        model = load_model(run)[0]
        probs = []
        for s in samples:
            with torch.no_grad():
                out = model(s.xyz, s.rgb, torch.tensor([0, len(s.xyz)]), [s.tokens])[0]
            pred = out.predictions[-1]
            absent = sorted(set(range(len(s.tokens))) - set(s.target_tokens.tolist()))
            rows = len(pred.masks) - pred.text_slots + torch.tensor(absent)
            probs += pred.correspondence[rows].softmax(-1)[:, -1].tolist()
        assert probs, "every sample queries some absent category"
        return float(np.mean(probs))

    strong = replace(config, losses=replace(config.losses, text_no_match=1.0))
    weak = replace(config, losses=replace(config.losses, text_no_match=0.1))
    train([labeled_store], tmp_path / "strong", strong, progress=False)
    train([labeled_store], tmp_path / "weak", weak, progress=False)
    strong_p, weak_p = absent_no_match(tmp_path / "strong"), absent_no_match(tmp_path / "weak")
    assert strong_p > weak_p + 0.05, (strong_p, weak_p)
