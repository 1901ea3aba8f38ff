"""The bundles' pixel preprocessing by lookup table (labeler.bundles.normalise_table) against the
elementwise formula it replaces, value for value: SAM's (v - mean) / std, padded, channel-first, and
CLIP's (v / 255 - mean) / std on each resized crop."""

from __future__ import annotations

import cv2
import numpy as np

from liftgs.labeler.bundles import ClipImageTower, SamBundle, normalise_table


def test_the_lookup_is_the_formula_for_every_value():
    mean, std = (0.48145466, 0.4578275, 0.40821073), (0.26862954, 0.26130258, 0.27577711)
    v = np.arange(256, dtype=np.float32)
    m, sd = np.asarray(mean, np.float32)[:, None], np.asarray(std, np.float32)[:, None]
    expected = (v[None] / 255.0 - m) / sd
    assert np.array_equal(normalise_table(mean, std, divide=255.0), expected)


def test_sam_and_clip_inputs_equal_the_elementwise_preprocessing(stub_bundles):
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    sam = SamBundle(stub_bundles["sam-batched"])
    pixels, (nh, nw) = sam.pixels(rgb)
    resized = cv2.resize(rgb, (nw, nh), interpolation=cv2.INTER_LINEAR).astype(np.float32)
    x = (resized - np.asarray(sam.spec.pixel_mean, np.float32)) / np.asarray(sam.spec.pixel_std, np.float32)
    s = sam.spec.image_size
    expected = np.zeros((s, s, 3), np.float32)
    expected[:nh, :nw] = x
    assert pixels.shape == (1, 3, s, s) and np.array_equal(pixels, expected.transpose(2, 0, 1)[None])
    clip = ClipImageTower(stub_bundles["clip"])
    crops = [rng.integers(0, 256, (n, n, 3), dtype=np.uint8) for n in (8, 500)]  # enlarged, shrunk
    side = clip.spec.image_size
    mean, std = np.asarray(clip.spec.mean, np.float32), np.asarray(clip.spec.std, np.float32)
    for crop, got in zip(crops, clip.preprocess(crops), strict=True):
        interpolation = cv2.INTER_AREA if crop.shape[0] > side else cv2.INTER_CUBIC
        y = cv2.resize(crop, (side, side), interpolation=interpolation).astype(np.float32) / 255.0
        assert np.array_equal(got, ((y - mean) / std).transpose(2, 0, 1))
