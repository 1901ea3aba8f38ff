"""Stub bundles: signatures of real exports, masks of objects, colour words meet colour crops, category
words crops of that shape."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from liftgs.labeler.bundles import ClipImageTower, SamBundle
from liftgs.labeler.scans import open_scan
from liftgs.labeler.stubs import export_onnx
from liftgs.labeler.stubs.cli import main as stubs_main
from liftgs.labeler.synth.scan import read_ground_truth
from liftgs.pipelines.demo import interior_point
from liftgs.schemas.bundles import BundleError
from liftgs.schemas.text_tower import ClipTextTower


def _shapes(session) -> dict[str, list]:
    return {n.name: n.shape for n in [*session.get_inputs(), *session.get_outputs()]}


def test_sam_signatures_and_output_shapes(stub_bundles):
    one, many = SamBundle(stub_bundles["sam"]), SamBundle(stub_bundles["sam-batched"])
    assert not one.batched and many.batched
    official = _shapes(one.decoder)
    assert official["point_coords"][0] == 1 and official["mask_input"] == [1, 1, 256, 256]
    assert official["orig_im_size"] == [2] and official["has_mask_input"] == [1]
    assert _shapes(one.encoder)["image"] == ["batch", 3, 1024, 1024]
    rgb = np.random.default_rng(0).integers(0, 255, (120, 200, 3), dtype=np.uint8)
    image = one.encode(rgb)
    assert image.embeddings.shape == (1, 256, 64, 64) and image.input_size == (614, 1024)
    feed = {
        "image_embeddings": image.embeddings,
        "point_coords": np.array([[[10.0, 20.0], [0, 0]]], np.float32),
        "point_labels": np.array([[1.0, -1.0]], np.float32),
        "mask_input": np.zeros((1, 1, 256, 256), np.float32),
        "has_mask_input": np.zeros(1, np.float32),
        "orig_im_size": np.array([120, 200], np.float32),
    }
    masks, iou, low = one.decoder.run(None, feed)
    assert masks.shape == (1, 4, 120, 200) and iou.shape == (1, 4) and low.shape == (1, 4, 256, 256)
    pts = np.array([[5.0, 5.0], [100.0, 60.0], [190.0, 110.0]])
    low1, iou1 = one.decode_points(image, pts)
    lowb, ioub = many.decode_points(image, pts)
    assert low1.shape == (3, 4, 256, 256)
    np.testing.assert_allclose(lowb, low1, atol=1e-4)
    np.testing.assert_allclose(ioub, iou1, atol=1e-5)


def test_prompt_inside_an_object_returns_its_mask(stub_bundles, synth_scan_full_res: Path):
    sam = SamBundle(stub_bundles["sam-batched"])
    reader = open_scan(synth_scan_full_res)
    checked = 0
    for record in reader.records:
        frame = reader.load(record)
        image = sam.encode(frame.color)
        ids = [i for i in np.unique(frame.instance) if i > 0 and (frame.instance == i).sum() > 3000]
        pts = np.array([interior_point(frame.instance == i) for i in ids])
        low, iou = sam.decode_points(image, pts)
        best = np.argmax(iou[:, 1:], axis=1) + 1
        masks = sam.upsample(image, low[np.arange(len(ids)), best]) > 0
        for j, iid in enumerate(ids):
            gt = frame.instance == iid
            score = (masks[j] & gt).sum() / (masks[j] | gt).sum()
            assert score > 0.9, f"frame {record.frame_id} instance {iid}: IoU {score:.3f}"
            assert iou[j, best[j]] > 0.88
            checked += 1
    assert checked >= 8


def test_colour_word_is_nearest_to_its_object_crop(stub_bundles, synth_scan_full_res: Path):
    clip, text_tower = ClipImageTower(stub_bundles["clip"]), ClipTextTower(stub_bundles["clip"])
    assert clip.spec.embed_dim == 64 and text_tower.spec.embed_dim == 64 and text_tower.has_tokens
    gt = {i["instance_id"]: i["color"] for i in read_ground_truth(synth_scan_full_res)["instances"]}
    words = sorted(set(gt.values()))
    text, tokens = text_tower.encode_texts([f"the {w} object" for w in words])
    assert text.shape == (len(words), 64) and tokens.shape == (len(words), 77, 64)
    np.testing.assert_allclose(np.linalg.norm(text, axis=1), 1.0, atol=1e-5)
    reader = open_scan(synth_scan_full_res)
    frame = reader.load(reader.records[0])
    crops, names = [], []
    for iid in np.unique(frame.instance[frame.instance > 0]):
        mask = frame.instance == iid
        if mask.sum() < 400:
            continue
        ys, xs = np.nonzero(mask)
        crop = np.where(mask[..., None], frame.color, 0)[ys.min() : ys.max() + 1, xs.min() : xs.max() + 1]
        side = max(crop.shape[:2])
        square = np.zeros((side, side, 3), np.uint8)
        square[: crop.shape[0], : crop.shape[1]] = crop
        crops.append(square)
        names.append(gt[int(iid)])
    image = clip.encode_images(clip.preprocess(crops))
    sims = image @ text.T
    assert [words[k] for k in sims.argmax(axis=1)] == names
    others = sims.copy()
    others[np.arange(len(names)), sims.argmax(axis=1)] = -1
    # the crop's embedding is its colour plus its shape's category mixture: "the <colour> object" names half
    assert np.all(sims.max(axis=1) > 0.65) and np.all(others.max(axis=1) < 0.3), (
        "unrelated colours are far apart"
    )


def silhouette_stats_reference(valid: np.ndarray) -> np.ndarray:
    """The five statistics of labeler.stubs.clip.silhouette_stats, one silhouette [S,S] bool at a time."""
    rows, cols = np.nonzero(valid.any(1))[0], np.nonzero(valid.any(0))[0]
    if len(rows) == 0:
        return np.array([0.0, 0.0, 0.0, 0.0, 0.0])
    height, width = rows[-1] - rows[0] + 1, cols[-1] - cols[0] + 1
    per_row = valid[rows[0] : rows[-1] + 1].sum(1)
    k = np.arange(height)
    bands = [k < max(1.0, height / 4), (k >= height / 4) & (k < 3 * height / 4), k >= 3 * height / 4]
    widths = [per_row[b].mean() / width if b.any() else 0.0 for b in bands]
    return np.array([np.log(height / width), valid.sum() / (height * width), *widths])


def test_silhouette_statistics_match_a_per_row_reference():
    from liftgs.labeler.stubs.clip import silhouette_stats

    rng = np.random.default_rng(0)
    shapes = np.zeros((6, 40, 40), bool)
    shapes[0, 5:35, 10:20] = True  # tall rectangle: fill 1, every band full width
    shapes[1, 10:12, 3:39] = True  # two rows: the top band is one row, the middle one
    for i in range(2, 5):  # random blobs
        shapes[i] = rng.random((40, 40)) < 0.3 + 0.2 * i * (np.arange(40)[:, None] / 40)
    # shapes[5] empty
    ours = silhouette_stats(torch.from_numpy(shapes)).numpy()
    reference = np.stack([silhouette_stats_reference(v) for v in shapes[:5]])
    np.testing.assert_allclose(ours[:5], reference, atol=1e-5)
    np.testing.assert_allclose(ours[0], [np.log(3.0), 1.0, 1.0, 1.0, 1.0], atol=1e-6)
    assert np.all(np.isfinite(ours[5]))


def test_stub_clip_tells_categories_apart_by_shape_most_of_the_time(stub_bundles, unseen_rooms):
    """Ground-truth crops of rooms that calibrated nothing (seeds 300-302): the category word nearest each
    crop's embedding is its own category for most crops, as with real CLIP on object crops, but not all
    (box, cylinder and sphere silhouettes overlap)."""
    from liftgs.labeler.segments import segment_crop
    from liftgs.labeler.synth.room import OBJECT_CATEGORIES

    clip, text_tower = ClipImageTower(stub_bundles["clip"]), ClipTextTower(stub_bundles["clip"])
    words, _ = text_tower.encode_texts(OBJECT_CATEGORIES)
    hits, total = 0, 0
    for scan in unseen_rooms:
        category = {i["instance_id"]: i["category"] for i in read_ground_truth(scan)["instances"]}
        reader = open_scan(scan)
        for record in reader.records:
            frame = reader.load(record)
            ids = [
                i for i in np.unique(frame.instance) if i in category and (frame.instance == i).sum() >= 100
            ]
            crops = []
            for i in ids:
                ys, xs = np.nonzero(frame.instance == i)
                box = np.array([xs.min(), ys.min(), xs.max(), ys.max()])
                crops.append(segment_crop(frame.color, frame.instance == i, box, 0.1))
            if crops:
                nearest = (clip.encode_images(clip.preprocess(crops)) @ words.T).argmax(axis=1)
                hits += sum(OBJECT_CATEGORIES[k] == category[i] for k, i in zip(nearest, ids, strict=True))
                total += len(ids)
    assert total > 60
    assert 0.55 < hits / total < 0.95, f"{hits}/{total} crops nearest their category word"


def test_tokenizer_pads_and_truncates(stub_bundles):
    clip = ClipTextTower(stub_bundles["clip"])
    ids, lengths = clip.tokenize(["Red box", " ".join(["red"] * 100)])
    assert ids.shape == (2, 77) and ids.dtype == np.int64 and lengths.tolist() == [4, 77]
    assert ids[0, 0] == 1 and ids[0, 3] == 2 and np.all(ids[0, 4:] == 0)  # start, red, box, end, padding
    assert ids[1, 76] == 2  # truncated, the end token kept


def test_wrong_signature_lists_expected_and_found(stub_bundles, tmp_path: Path):
    bad = tmp_path / "bad-sam"
    shutil.copytree(stub_bundles["sam"], bad)

    class Wrong(torch.nn.Module):
        def forward(self, image_embeddings, point_coords):
            return image_embeddings.sum() + point_coords.sum()

    export_onnx(
        Wrong(),
        (torch.zeros(1, 256, 64, 64), torch.zeros(1, 2, 2)),
        bad / "decoder.onnx",
        input_names=["image_embeddings", "point_coords"],
        output_names=["masks"],
    )
    with pytest.raises(BundleError) as err:
        SamBundle(bad)
    text = str(err.value)
    assert "decoder.onnx" in text and "missing input 'point_labels'" in text
    assert "expected inputs:" in text and "found inputs:" in text and "point_coords rank 3 float32" in text
    with pytest.raises(BundleError, match="ONNX file is missing"):
        (bad / "encoder.onnx").unlink()
        SamBundle(bad)


def test_plain_exports_without_bundle_json(stub_bundles, tmp_path: Path):
    folder = tmp_path / "clip-plain"
    shutil.copytree(stub_bundles["clip"], folder)
    (folder / "bundle.json").unlink()
    text = ClipTextTower(folder)
    assert text.inferred and text.spec.token_output == "token_embeds" and text.spec.embed_dim == 64
    image = ClipImageTower(folder)
    assert image.inferred and image.spec.image_input == "image" and image.spec.embed_dim == 64
    assert not (folder / "bundle.json").exists()  # nothing is written into the user's model folder
    sam_folder = tmp_path / "sam-plain"
    shutil.copytree(stub_bundles["sam"], sam_folder)
    (sam_folder / "bundle.json").unlink()
    assert SamBundle(sam_folder).spec.encoder_input == "image"


def test_stubs_cli(tmp_path: Path):
    result = CliRunner().invoke(stubs_main, ["--out", str(tmp_path / "b")])
    assert result.exit_code == 0, result.output
    assert {"sam", "sam-batched", "clip"} <= {line.split()[0] for line in result.output.splitlines()}
    assert (tmp_path / "b" / "clip" / "tokenizer.json").exists()


def test_encoder_with_its_own_preprocessing_gives_the_same_embeddings(stub_bundles, tmp_path: Path):
    from liftgs.labeler.stubs.sam import export_sam_encoder

    folder = tmp_path / "sam-preprocess"
    shutil.copytree(stub_bundles["sam"], folder)
    export_sam_encoder(folder / "encoder.onnx", convention="hwc")
    (folder / "bundle.json").unlink()  # the convention is read from the input's shape
    other = SamBundle(folder)
    assert other.spec.encoder_input == "input_image" and other.spec.encoder_convention == "hwc"
    rgb = np.random.default_rng(3).integers(0, 255, (240, 320, 3), dtype=np.uint8)
    ours, theirs = SamBundle(stub_bundles["sam"]).encode(rgb), other.encode(rgb)
    assert theirs.input_size == ours.input_size == (768, 1024)
    np.testing.assert_allclose(theirs.embeddings, ours.embeddings, atol=1e-4)


def test_category_words_are_their_own_directions(stub_bundles):
    clip = ClipTextTower(stub_bundles["clip"])
    pooled, _ = clip.encode_texts(["box", "table", "red", "the red box", "the"])
    box, table, red, red_box, nothing = pooled
    assert (
        abs(box @ table) < 1e-5 and abs(box @ red) < 1e-5
    )  # categories orthogonal to colours and each other
    assert red_box @ red == pytest.approx(2**-0.5, abs=1e-3) and red_box @ box == pytest.approx(
        2**-0.5, abs=1e-3
    )
    assert abs(nothing @ red) < 5e-3 and abs(nothing @ box) < 5e-3  # "no colour" direction


def test_text_tower_embeds_relations_and_word_order(stub_bundles):
    """Relation words have directions of their own, the pooled text weighs the target phrase above the
    anchor phrase, and per-token rows carry their position: as a real text encoder, order matters."""
    from liftgs.labeler.stubs.clip import RELATIONS

    clip = ClipTextTower(stub_bundles["clip"])
    words, _ = clip.encode_texts([*RELATIONS, "red", "box"])
    cos = words @ words.T
    assert np.abs(cos - np.eye(len(words))).max() < 5e-3  # orthogonal to each other and to the words
    texts = [
        "the box closest to the blue sphere",
        "the box farthest from the blue sphere",
        "the red box near the blue sphere",
        "the blue sphere near the red box",
        "the red box",
        "red the box",
    ]
    pooled, tokens = clip.encode_texts(texts)
    assert pooled[0] @ pooled[1] < 0.8  # the relation decides what is asked
    assert pooled[2] @ pooled[3] < 0.95
    assert pooled[2] @ pooled[4] > pooled[3] @ pooled[4] + 0.2  # the target phrase leads
    assert pooled[4] @ pooled[5] == pytest.approx(1.0, abs=1e-5)  # no relation: a bag of words
    ids, lengths = clip.tokenize(texts)
    vocab = clip.tokenizer.get_vocab()
    red = [list(ids[q]).index(vocab["red"]) for q in (4, 5)]
    assert red == [2, 1] and lengths[4] == lengths[5]
    a, b = tokens[4][red[0]], tokens[5][red[1]]  # the same word at two positions
    assert 0.8 < a @ b / (np.linalg.norm(a) * np.linalg.norm(b)) < 0.9999
