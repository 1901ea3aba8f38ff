"""Automatic mask generation: each step against a brute-force reference, and batched == batch-1."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from liftgs.labeler.amg import (
    AmgConfig,
    MaskGenerator,
    box_iou,
    build_point_grid,
    generate_crop_boxes,
    is_box_near_crop_edge,
    mask_boxes,
    nms,
    remove_small_regions,
    stability_score,
)
from liftgs.labeler.bundles import SamBundle
from liftgs.labeler.config import LabelConfig, load_label_config
from liftgs.labeler.segments import paint_semantics

RNG = np.random.default_rng(0)


def test_point_grid_matches_segment_anything():
    grid = build_point_grid(4)
    assert grid.shape == (16, 2)
    np.testing.assert_allclose(grid[:4, 0], [0.125, 0.375, 0.625, 0.875])
    np.testing.assert_allclose(grid[:4, 1], 0.125)
    np.testing.assert_allclose(grid[4, 1], 0.375)


def test_crop_boxes():
    boxes, layers = generate_crop_boxes((480, 640), 1, 512 / 1500)
    assert boxes[0] == (0, 0, 640, 480) and layers == [0, 1, 1, 1, 1]
    overlap = int(512 / 1500 * 480 * (2 / 2))
    w, h = int(np.ceil((overlap + 640) / 2)), int(np.ceil((overlap + 480) / 2))
    assert boxes[1] == (0, 0, w, h) and boxes[4] == (w - overlap, h - overlap, 640, 480)


def test_stability_score_brute_force():
    logits = RNG.normal(0, 3, (5, 7, 9))
    ours = stability_score(logits, 0.0, 1.0)
    for i in range(5):
        inter = sum(1 for v in logits[i].ravel() if v > 1.0)
        union = sum(1 for v in logits[i].ravel() if v > -1.0)
        assert ours[i] == pytest.approx(inter / union)


def _iou_scalar(a, b):
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def test_box_iou_and_nms_brute_force():
    xy = RNG.uniform(0, 50, (30, 2))
    wh = RNG.uniform(5, 30, (30, 2))
    boxes = np.concatenate([xy, xy + wh], axis=1)
    scores = RNG.uniform(0, 1, 30)
    iou = box_iou(boxes, boxes)
    for i, j in itertools.product(range(30), range(30)):
        assert iou[i, j] == pytest.approx(_iou_scalar(boxes[i], boxes[j]))
    # brute force: walk by score, keep a box unless it overlaps a kept one above the threshold
    kept: list[int] = []
    for i in sorted(range(30), key=lambda k: -scores[k]):
        if all(_iou_scalar(boxes[i], boxes[k]) <= 0.5 for k in kept):
            kept.append(i)
    assert list(nms(boxes, scores, 0.5)) == kept


def test_mask_boxes_and_crop_edge_filter():
    masks = np.zeros((3, 10, 12), bool)
    masks[0, 2:5, 3:9] = True
    masks[1, 9, 11] = True
    boxes = mask_boxes(masks)
    np.testing.assert_array_equal(boxes, [[3, 2, 8, 4], [11, 9, 11, 9], [0, 0, 0, 0]])
    near = is_box_near_crop_edge(
        np.array([[0.0, 30, 50, 60], [30.0, 30, 50, 60]]), (100, 0, 300, 200), (0, 0, 300, 200)
    )
    assert list(near) == [True, False]  # x0 = 100 is the crop's left edge, not the image's


def test_remove_small_regions():
    mask = np.zeros((20, 20), bool)
    mask[2:12, 2:12] = True
    mask[5, 5] = False  # a one-pixel hole
    mask[17:19, 17:19] = True  # a 4-pixel island
    filled, changed = remove_small_regions(mask, 5, "holes")
    assert changed and filled[5, 5]
    cleaned, changed = remove_small_regions(filled, 5, "islands")
    assert changed and not cleaned[17:19, 17:19].any() and cleaned[2:12, 2:12].all()


def test_paint_semantics_small_objects_stay_on_top():
    from liftgs.labeler.amg import Mask

    big = np.zeros((20, 20), bool)
    big[:, :] = True
    small = np.zeros((20, 20), bool)
    small[5:10, 5:10] = True
    tiny = np.zeros((20, 20), bool)
    tiny[0, 0] = True
    masks = [
        Mask(m, int(m.sum()), np.zeros(4), 0.9, 0.96, np.zeros(2), (0, 0, 20, 20)) for m in (small, big, tiny)
    ]
    semantics, source = paint_semantics(masks, (20, 20), min_pixels=2)
    assert source == [1, 0]  # big first, then small; tiny dropped
    assert semantics[7, 7] == 1 and semantics[15, 15] == 0 and semantics[0, 0] == 0
    assert semantics.dtype == np.int32


def _reference_amg(sam: SamBundle, image: np.ndarray, cfg: AmgConfig) -> list[tuple[int, ...]]:
    """A straightforward AMG over single prompts, one mask at a time (no crops): boxes of the kept masks."""
    encoded = sam.encode(image)
    h, w = image.shape[:2]
    nh, nw = encoded.input_size
    cands = []
    for x, y in build_point_grid(cfg.points_per_side) * np.array([w, h]):
        low, iou = sam.decode_points(encoded, np.array([[x, y]]))
        for k in range(1, 4):
            if iou[0, k] <= cfg.pred_iou_thresh:
                continue
            valid = low[0, k, : int(np.ceil(nh / 4)), : int(np.ceil(nw / 4))]
            stab = (valid > 1.0).sum() / max((valid > -1.0).sum(), 1) if (valid > -1.0).any() else 1.0
            if stab < cfg.stability_score_thresh:
                continue
            mask = sam.upsample(encoded, low[0, k][None])[0] > 0
            if not mask.any():
                continue
            ys, xs = np.nonzero(mask)
            cands.append(((xs.min(), ys.min(), xs.max(), ys.max()), float(iou[0, k])))
    kept: list[tuple[int, ...]] = []
    for box, _ in sorted(cands, key=lambda c: -c[1]):
        if all(_iou_scalar(box, k) <= cfg.box_nms_thresh for k in kept):
            kept.append(box)
    return kept


def test_generator_equals_reference_and_batched_equals_batch1(stub_bundles, synth_scan):
    from liftgs.labeler.scans import open_scan

    reader = open_scan(synth_scan)
    image = reader.load(reader.records[2]).color
    cfg = AmgConfig(points_per_side=6, points_per_batch=16)
    one = MaskGenerator(SamBundle(stub_bundles["sam"]), cfg).generate(image)
    many = MaskGenerator(SamBundle(stub_bundles["sam-batched"]), cfg).generate(image)
    assert len(one) >= 3
    assert [tuple(m.box) for m in one] == [tuple(m.box) for m in many]
    for a, b in zip(one, many, strict=True):
        np.testing.assert_array_equal(a.segmentation, b.segmentation)
        assert a.pred_iou == pytest.approx(b.pred_iou, abs=1e-5)
    reference = _reference_amg(SamBundle(stub_bundles["sam"]), image, cfg)
    assert [tuple(int(v) for v in m.box) for m in one] == [tuple(int(v) for v in b) for b in reference]


def test_crop_layers_run_and_keep_masks_inside_the_image(stub_bundles, synth_scan):
    from liftgs.labeler.scans import open_scan

    reader = open_scan(synth_scan)
    image = reader.load(reader.records[0]).color
    cfg = AmgConfig(points_per_side=4, crop_n_layers=1, min_mask_region_area=20)
    masks = MaskGenerator(SamBundle(stub_bundles["sam-batched"]), cfg).generate(image)
    assert masks and all(m.segmentation.shape == image.shape[:2] for m in masks)
    assert {m.crop_box for m in masks} - {(0, 0, image.shape[1], image.shape[0])}, "crops contribute masks"


def test_packaged_config_matches_the_dataclass_defaults():
    assert load_label_config() == LabelConfig()
    cfg = load_label_config(overrides=["amg.points_per_side=8", "max_side=320"])
    assert cfg.amg.points_per_side == 8 and cfg.max_side == 320
    with pytest.raises(ValueError, match=r"^--set: unknown setting 'amg.nope'"):
        load_label_config(overrides=["amg.nope=1"])


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("amg.points_per_side=abc", "--set: amg.points_per_side must be an integer, got 'abc'"),
        ("amg.points_per_side=-4", "--set: amg.points_per_side must be >= 1, got -4"),
        ("amg.pred_iou_thresh=high", "--set: amg.pred_iou_thresh must be a number, got 'high'"),
        ("amg.pred_iou_thresh=1.5", "--set: amg.pred_iou_thresh must be in [0, 1], got 1.5"),
        ("max_side=2.5", "--set: max_side must be an integer, got 2.5"),
    ],
)
def test_settings_of_the_wrong_type_or_range_are_refused(override: str, message: str):
    with pytest.raises(ValueError) as err:
        load_label_config(overrides=[override])
    assert str(err.value) == message
    assert (
        load_label_config(overrides=["amg.pred_iou_thresh=1"]).amg.pred_iou_thresh == 1
    )  # an int is a number


def test_segment_boxes_brute_force():
    from liftgs.labeler.segments import segment_boxes

    semantics = RNG.integers(-1, 5, (30, 40)).astype(np.int32)
    semantics[semantics == 3] = -1  # segment 3 absent
    boxes = segment_boxes(semantics, 5)
    for s in range(5):
        ys, xs = np.nonzero(semantics == s)
        expected = [xs.min(), ys.min(), xs.max(), ys.max()] if len(xs) else [0, 0, 0, 0]
        np.testing.assert_array_equal(boxes[s], expected)
