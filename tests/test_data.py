"""The training data stream: rank and worker splits, resumable positions, multi-view samples, consistent
augmentations, offset collation."""

from __future__ import annotations

from dataclasses import replace
from itertools import islice

import numpy as np
import pytest
import torch

from liftgs.trainer.data.augment import AugmentConfig, augment, vertical_rotation
from liftgs.trainer.data.dataset import DataConfig, StoreDataset, collate, index_samples
from liftgs.trainer.data.views import points_in_view

PLAIN = DataConfig(width=32, height=24, min_pixels=20, augment=None)


def _indices(dataset, n: int, workers: int = 0) -> list[tuple[int, int]]:
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=None, collate_fn=lambda x: x, num_workers=workers
    )
    return [sample.index for _, sample in islice(iter(loader), n)]


def test_ranks_split_each_epoch_and_agree_on_position(labeled_store):
    refs = index_samples([labeled_store])
    assert refs and all(r.chunk > 0 for r in refs)  # window chunks when the scene has them
    ranks = [StoreDataset([labeled_store], PLAIN, rank=r, world=2) for r in range(2)]
    per_epoch = len(ranks[0].order(0)) // 2
    streams = [list(islice(iter(d), per_epoch + 1)) for d in ranks]
    seen = [[s.index for _, s in stream[:per_epoch]] for stream in streams]
    assert not set(seen[0]) & set(seen[1]), "ranks see disjoint samples"
    assert sorted(seen[0] + seen[1]) == [(0, i) for i in range(2 * per_epoch)]  # together: the epoch
    assert [p for p, _ in streams[0]] == [p for p, _ in streams[1]]  # one position for every rank
    assert streams[0][-1][1].index[0] == 1  # then the next epoch


def test_workers_deliver_the_single_process_order_and_resume(labeled_store):
    dataset = StoreDataset([labeled_store], PLAIN)
    n = len(dataset.refs) + 3  # across an epoch boundary
    single = _indices(dataset, n)
    assert _indices(dataset, n, workers=2) == single
    positions = [p for p, _ in islice(iter(dataset), 5)]
    resumed = StoreDataset([labeled_store], PLAIN, start=positions[-1])
    assert _indices(resumed, n - 5, workers=2) == single[5:]


def test_multi_view_samples_share_out_the_queries(labeled_store):
    config = replace(PLAIN, views=3, max_segments=7)
    dataset = StoreDataset([labeled_store], config)
    scene = labeled_store.scene(dataset.refs[0].scene)
    for _, sample in islice(iter(dataset), 4):
        assert len(sample.views) == 3
        tokens = torch.cat([v.tokens for v in sample.views])
        assert tokens.tolist() == list(range(len(sample.queries))) and len(tokens) <= 7
        ref = sample.ref
        lo, hi = scene.chunk_frame_offsets[ref.chunk], scene.chunk_frame_offsets[ref.chunk + 1]
        visible = set(scene.array("points", "chunk_frames")[int(lo) : int(hi)].tolist())
        frames = [tuple(v.cam_to_world.flatten().tolist()) for v in sample.views]
        assert len(set(frames)) == 3, "three different frames"
        labeled_visible = {t for t, f in enumerate(scene.frame_indices) if int(f) in visible}
        poses = {tuple(scene.frame(t).cam_to_world.flatten().tolist()) for t in labeled_visible}
        assert set(frames) <= poses, "every view sees the chunk"
        for v in sample.views:  # each view's masks are its own segments' pixels
            for mask, token in zip(v.masks, v.tokens, strict=True):
                assert torch.equal(mask, v.pixel_segment == token)


def _project(xyz: np.ndarray, cam_to_world: np.ndarray, K: np.ndarray) -> np.ndarray:
    cam = (xyz - cam_to_world[:3, 3]) @ cam_to_world[:3, :3]  # R^T (x - t), row vectors
    return (cam @ K.T)[:, :2] / cam[:, 2:3]


def test_augmentation_keeps_every_point_on_its_pixel(labeled_store):
    dataset = StoreDataset([labeled_store], PLAIN)
    sample = dataset.load(dataset.refs[0], 0, 0)
    view = sample.views[0]
    xyz, rgb = sample.xyz.numpy(), sample.rgb.numpy()
    inside = points_in_view(xyz, view)
    assert len(inside) > 100
    config = AugmentConfig(scale=(0.5, 2.0), brightness=0.2, contrast=0.3, hue=0.05)
    rng = np.random.default_rng(3)
    xyz2, rgb2, views2 = augment(xyz, rgb, [view], config, rng)
    before = _project(
        xyz[inside].astype(np.float64), view.cam_to_world.double().numpy(), view.K.double().numpy()
    )
    after = _project(
        xyz2[inside].astype(np.float64), views2[0].cam_to_world.double().numpy(), view.K.double().numpy()
    )
    np.testing.assert_allclose(after, before, atol=1e-3)
    pose = views2[0].cam_to_world.double().numpy()
    np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-6)  # still rigid
    # rotation about z (up) and a uniform scale: heights scale, horizontal distances from the origin too
    s = xyz2[:, 2].sum() / xyz[:, 2].sum()
    np.testing.assert_allclose(xyz2[:, 2], s * xyz[:, 2], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.hypot(*xyz2[:, :2].T), s * np.hypot(*xyz[:, :2].T), rtol=1e-4, atol=1e-5)
    assert 0.5 <= s <= 2.0
    # one colour transform for points and images: the same affine map of RGB (hue turn, gain, offset),
    # fitted on the image's unclipped pixels by least squares, applied to the points
    x, y = view.image.numpy().reshape(-1, 3), views2[0].image.numpy().reshape(-1, 3)
    keep = np.all((y > 0.02) & (y < 0.98), axis=1)
    design = np.concatenate([x[keep], np.ones((keep.sum(), 1))], axis=1)
    fit = np.linalg.lstsq(design, y[keep], rcond=None)[0]  # [4,3]
    assert not np.allclose(fit[:3], np.diag(np.diag(fit[:3])), atol=1e-3), "the hue turn mixes channels"
    predicted = np.concatenate([rgb / 255, np.ones((len(rgb), 1))], axis=1) @ fit
    unclipped = np.all((rgb2 > 5) & (rgb2 < 250), axis=1)
    np.testing.assert_allclose(rgb2[unclipped] / 255, predicted[unclipped], atol=3 / 255)


def test_vertical_rotation_is_about_the_named_axis():
    for axis in range(3):
        R = vertical_rotation(0.7, axis)
        assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1)
        assert np.allclose(R[:, axis], np.eye(3)[axis])


def test_collate_offsets_and_feature_bank(labeled_store):
    dataset = StoreDataset([labeled_store], replace(PLAIN, views=2))
    samples = [s for _, s in islice(iter(dataset), 3)]
    batch = collate(samples)
    counts = [len(s.xyz) for s in samples]
    assert batch.offsets.tolist() == np.cumsum([0, *counts]).tolist()
    assert torch.equal(batch.xyz[counts[0] : counts[0] + counts[1]], samples[1].xyz)
    assert torch.equal(batch.bank, torch.cat([s.queries for s in samples]))
    first = np.cumsum([0] + [len(s.queries) for s in samples])
    for b, s in enumerate(samples):
        for v, orig in zip(batch.views[b], s.views, strict=True):
            rows = v.pixel_segment[v.pixel_segment >= 0]
            assert torch.equal(batch.bank[rows], s.queries[orig.pixel_segment[orig.pixel_segment >= 0]])
            assert (rows >= first[b]).all() and (rows < first[b + 1]).all()


def test_too_few_samples_for_the_world_is_an_error(labeled_store):
    with pytest.raises(ValueError, match="cannot be split over"):
        StoreDataset([labeled_store], PLAIN, rank=0, world=10_000)


def test_segment_size_threshold_scales_the_papers_with_resolution():
    assert DataConfig(width=512, height=512).segment_min_pixels == 1024  # appendix A.1
    assert DataConfig(width=64, height=48).segment_min_pixels == 12
    assert DataConfig(width=64, height=48, min_pixels=100).segment_min_pixels == 100


def test_samples_leave_out_points_no_labeled_frame_sees(labeled_store):
    """A sample's points are its chunk's points that some labeled frame listed by the chunk sees (nearest
    pixel depth within the fusion tolerance), checked point by point; fusion used unlabeled frames too,
    so some chunk loses points."""
    dataset = StoreDataset([labeled_store], PLAIN)
    dropped = 0
    for ref in {(r.scene, r.chunk): r for r in dataset.refs}.values():
        scene = labeled_store.scene(ref.scene)
        chunk = scene.chunk(ref.chunk)
        lo, hi = scene.chunk_frame_offsets[ref.chunk], scene.chunk_frame_offsets[ref.chunk + 1]
        listed = set(scene.array("points", "chunk_frames")[int(lo) : int(hi)].tolist())
        frames = [scene.frame(t) for t in range(scene.num_frames) if scene.frame_indices[t] in listed]
        expected = np.zeros(len(chunk.xyz), bool)
        for frame in frames:
            world_to_cam = np.linalg.inv(frame.cam_to_world)
            for i, p in enumerate(chunk.xyz.astype(np.float64)):
                x, y, z = world_to_cam[:3, :3] @ p + world_to_cam[:3, 3]
                if expected[i] or z <= 1e-6:
                    continue
                u = round(frame.K_depth[0, 0] * x / z + frame.K_depth[0, 2])
                v = round(frame.K_depth[1, 1] * y / z + frame.K_depth[1, 2])
                if 0 <= v < frame.depth.shape[0] and 0 <= u < frame.depth.shape[1]:
                    d = frame.depth[v, u]
                    expected[i] = bool(d > 0 and abs(d - z) <= 0.1)
        sample = dataset.load(ref, 0, 0)
        np.testing.assert_array_equal(sample.xyz.numpy(), chunk.xyz[expected])
        np.testing.assert_array_equal(sample.rgb.numpy(), chunk.rgb[expected])
        dropped += int((~expected).sum())
    assert dropped > 0


@pytest.fixture(scope="module")
def three_rooms(stub_bundles, tmp_path_factory):
    """Three synthetic rooms of 4 objects in one store, labeled with the stub bundles."""
    from liftgs.labeler.bundles import ClipImageTower, SamBundle
    from liftgs.labeler.synth.labeled import labeled_rooms
    from liftgs.schemas.store import Store

    root = tmp_path_factory.mktemp("rooms")
    store = Store.create(root / "store.zarr")
    sam, clip = SamBundle(stub_bundles["sam-batched"]), ClipImageTower(stub_bundles["clip"])
    labeled_rooms(store, root / "scans", [0, 1, 2], sam, clip, lambda seed: 4)
    return store


def _unit(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float64)
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def test_absent_queries_are_other_rooms_segments_unlike_any_here(three_rooms):
    config = replace(PLAIN, absent_queries=3)
    dataset = StoreDataset([three_rooms], config)
    features = {
        name: _unit(three_rooms.scene(name).array("labels", "segments/features")[:])
        for name in three_rooms.scenes()
    }
    total = 0
    for _, sample in islice(iter(dataset), 12):
        n = len(sample.features)
        absent = sample.queries[n:].numpy()
        assert torch.equal(sample.queries[:n], sample.features)  # the views' queries come first
        assert len(absent) <= 3
        total += len(absent)
        for q in _unit(absent):
            assert (features[sample.ref.scene] @ q).max() < config.absent_max_cosine
            others = [f for name, f in features.items() if name != sample.ref.scene]
            assert max((f @ q).max() for f in others) > 1 - 1e-3  # a segment of another room
        again = dataset.load(sample.ref, *sample.index)
        assert torch.equal(again.queries, sample.queries)  # seeded like the rest of the sample
    assert total >= 12  # most draws find a segment unlike this room's


def test_hard_absent_queries_are_the_nearest_misses_of_their_candidates(three_rooms):
    """absent_candidates K keeps, of K draws below the cap, the one closest to this room's segments: a
    near miss. Over the same samples its closeness is higher than plain draws' and still under the cap."""
    features = {
        name: _unit(three_rooms.scene(name).array("labels", "segments/features")[:])
        for name in three_rooms.scenes()
    }

    def closeness(candidates: int) -> list[float]:
        config = replace(PLAIN, absent_queries=2, absent_candidates=candidates)
        out = []
        for _, sample in islice(iter(StoreDataset([three_rooms], config)), 12):
            for q in _unit(sample.queries[len(sample.features) :].numpy()):
                out.append(float((features[sample.ref.scene] @ q).max()))
        return out

    plain, hard = closeness(1), closeness(6)
    assert hard and max(hard) < PLAIN.absent_max_cosine
    assert np.mean(hard) > np.mean(plain) + 0.05
    with pytest.raises(ValueError, match="absent_candidates"):
        replace(PLAIN, absent_candidates=0)


def test_a_store_of_one_scene_has_no_absent_queries(labeled_store):
    dataset = StoreDataset([labeled_store], replace(PLAIN, absent_queries=3))
    _, sample = next(iter(dataset))
    assert len(sample.queries) == len(sample.features)
    with pytest.raises(ValueError, match="absent_queries"):
        replace(PLAIN, absent_queries=-1)


def test_collated_absent_queries_leave_the_feature_bank_aligned(three_rooms):
    dataset = StoreDataset([three_rooms], replace(PLAIN, absent_queries=2))
    samples = [s for _, s in islice(iter(dataset), 3)]
    assert any(len(s.queries) > len(s.features) for s in samples)
    batch = collate(samples)
    assert torch.equal(batch.bank, torch.cat([s.features for s in samples]))
    for b, s in enumerate(samples):
        assert torch.equal(batch.queries[b], s.queries)
        for v, orig in zip(batch.views[b], s.views, strict=True):
            rows = v.pixel_segment[v.pixel_segment >= 0]
            assert torch.equal(batch.bank[rows], s.features[orig.pixel_segment[orig.pixel_segment >= 0]])


@pytest.mark.slow  # 40 s of training on 2 cores (make test-slow); the absent queries' sampling: above
def test_pretraining_with_absent_queries_answers_them_no_match(three_rooms, tmp_path):
    """The absent queries' text-seeded slots are matched to nothing, so the token loss pushes them to the
    no-match column: after the same steps their no-match probability is higher than a model's trained
    without absent queries."""
    from liftgs.inference.query import load_model
    from liftgs.trainer.train import TrainConfig, train

    data = replace(PLAIN, absent_queries=3)
    _, sample = next(iter(StoreDataset([three_rooms], data)))
    n = len(sample.features)
    assert len(sample.queries) > n

    def absent_no_match(run) -> float:
        model = load_model(run)[0]
        with torch.no_grad():
            out = model(sample.xyz, sample.rgb, torch.tensor([0, len(sample.xyz)]), [sample.queries])[0]
        pred = out.predictions[-1]
        first_slot = len(pred.masks) - pred.text_slots
        return float(pred.correspondence[first_slot + n :].softmax(-1)[:, -1].mean())

    config = TrainConfig(steps=10, warmup=1, lr=3e-3, preview_every=0, text_queries=True, data=data)
    train([three_rooms], tmp_path / "with", config, progress=False)
    train([three_rooms], tmp_path / "without", replace(config, data=PLAIN), progress=False)
    with_absent, without = absent_no_match(tmp_path / "with"), absent_no_match(tmp_path / "without")
    assert with_absent > without + 0.05, (with_absent, without)


def test_hue_jitter_turns_colours_about_the_grey_axis():
    """A third of a turn maps red to green to blue (the grey axis' symmetry); any turn is a rotation that
    keeps greys, the reference being the permutation matrix and Rodrigues' orthogonality."""
    from liftgs.trainer.data.augment import hue_rotation

    third = hue_rotation(1 / 3)
    assert third @ np.array([1.0, 0.0, 0.0]) == pytest.approx([0.0, 1.0, 0.0], abs=1e-12)
    assert third @ np.array([0.0, 1.0, 0.0]) == pytest.approx([0.0, 0.0, 1.0], abs=1e-12)
    small = hue_rotation(0.02)
    assert small @ small.T == pytest.approx(np.eye(3), abs=1e-12) and np.linalg.det(small) == pytest.approx(1)
    assert small @ np.full(3, 0.4) == pytest.approx(np.full(3, 0.4), abs=1e-12)
