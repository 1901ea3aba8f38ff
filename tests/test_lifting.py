"""The training-free lifting baseline (evaluation.lifting) against a float64 point-by-point reference of
the same rule, and on a labeled synthetic room: it finds the stub's colour-and-category queries."""

from __future__ import annotations

import numpy as np

from liftgs.evaluation.lifting import DEPTH_TOLERANCE, lift_features, lifted_masks, lifting_method
from liftgs.evaluation.skills import method_skills, summarize_skills


def _reference_features(scene, xyz: np.ndarray) -> np.ndarray:
    """Point by point, frame by frame, in float64: project into the depth map (nearest pixel), keep the
    frame when the depth agrees within the tolerance, project into the colour grid, add the unit feature
    of the segment there; the unit mean."""
    out = np.zeros((len(xyz), scene.array("labels", "segments/features").shape[1]))
    for t in range(scene.num_frames):
        frame = scene.frame(t)
        feats = scene.segments(t).features.astype(np.float64)
        world_to_cam = np.linalg.inv(frame.cam_to_world.astype(np.float64))
        for i, p in enumerate(xyz.astype(np.float64)):
            c = world_to_cam[:3, :3] @ p + world_to_cam[:3, 3]
            if c[2] <= 1e-6:
                continue
            ud, vd, wd = frame.K_depth.astype(np.float64) @ c
            ud, vd = int(np.rint(ud / wd)), int(np.rint(vd / wd))
            h, w = frame.depth.shape
            if not (0 <= ud < w and 0 <= vd < h):
                continue
            d = float(frame.depth[vd, ud])
            if not (d > 0 and abs(d - c[2]) <= DEPTH_TOLERANCE):
                continue
            uc, vc, wc = frame.K_color.astype(np.float64) @ c
            uc, vc = int(np.rint(uc / wc)), int(np.rint(vc / wc))
            h, w = frame.semantics.shape
            if 0 <= uc < w and 0 <= vc < h and frame.semantics[vc, uc] >= 0:
                f = feats[frame.semantics[vc, uc]]
                out[i] += f / np.linalg.norm(f)
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    return np.where(norm > 0, out / np.maximum(norm, 1e-12), 0.0)


def test_lifted_features_equal_a_point_by_point_reference(labeled_store):
    scene = labeled_store.scene(labeled_store.scenes()[0])
    cloud = scene.chunk(0)
    rng = np.random.default_rng(0)
    pick = rng.choice(len(cloud.xyz), 300, replace=False)
    lifted = lift_features(scene, cloud.xyz)
    assert lifted.shape == (len(cloud.xyz), scene.array("labels", "segments/features").shape[1])
    np.testing.assert_allclose(lifted[pick], _reference_features(scene, cloud.xyz[pick]), atol=2e-3)
    felt = np.linalg.norm(lifted, axis=1)
    assert 0.5 < (felt > 0).mean() <= 1.0  # most points are seen inside some segment
    np.testing.assert_allclose(felt[felt > 0], 1.0, atol=1e-5)


def test_each_point_goes_to_its_nearest_query():
    xyz = np.array([[0, 0, 0], [0.01, 0, 0], [5, 0, 0], [5.01, 0, 0], [9, 9, 9]], np.float32)
    features = np.array([[1, 0], [0.9, 0.1], [0, 1], [0.2, 0.8], [0, 0]], np.float32)
    text = np.array([[1, 0], [0, 1]], np.float32)
    masks = lifted_masks(features, xyz, text)
    assert masks[0].tolist() == [True, True, False, False, False]
    assert masks[1].tolist() == [False, False, True, True, False]  # the unseen point belongs to no query


def test_lifting_finds_the_stub_queries_on_a_labeled_room(lifted_room):
    room = lifted_room
    method = lifting_method(room.features, room.cloud.xyz, room.encode, 0.5)
    summary = summarize_skills(
        method_skills(method, room.cloud.xyz, room.cloud.gt_instance, {"unique_colour": room.queries})
    )
    summary = summary["unique_colour"]
    assert summary["queries"] == len(room.queries)
    assert summary["mask_iou"] > 0.5 and summary["Acc@0.25"] > 0.5, summary
    assert summary["text_sensitivity"] > 0.9  # masks made from the text follow it
