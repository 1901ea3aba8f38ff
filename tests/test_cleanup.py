"""Clean answers: a mask keeps its largest connected piece (inference.cleanup), checked against open3d's
DBSCAN with min_points=1 (whose clusters are exactly the connected pieces of the radius graph), and
through liftgs-query's option."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from click.testing import CliRunner

from liftgs.inference.cleanup import largest_component
from liftgs.inference.cli import main as query_main


def _open3d_largest(
    xyz: np.ndarray, mask: np.ndarray, radius: float, weights: np.ndarray | None = None
) -> np.ndarray:
    members = np.flatnonzero(mask)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz[members].astype(np.float64)))
    labels = np.asarray(cloud.cluster_dbscan(eps=radius, min_points=1))
    mass = [
        (weights[members][labels == k].sum() if weights is not None else (labels == k).sum(), -k)
        for k in range(labels.max() + 1)
    ]
    out = np.zeros_like(mask)
    out[members[labels == -max(mass)[1]]] = True
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_largest_component_matches_open3d(seed: int):
    rng = np.random.default_rng(seed)
    # an object (a dense blob), stray points around the room, a second smaller blob
    blob = rng.normal([1.0, 1.0, 0.5], 0.15, (800, 3))
    small = rng.normal([3.0, 2.0, 0.5], 0.05, (120, 3))
    strays = rng.uniform(0, 4, (200, 3))
    xyz = np.concatenate([blob, small, strays]).astype(np.float32)
    mask = rng.random(len(xyz)) < 0.8
    ours = largest_component(xyz, mask, 0.16)
    np.testing.assert_array_equal(ours, _open3d_largest(xyz, mask, 0.16))
    assert ours.sum() < mask.sum() and not (ours & ~mask).any()
    assert ours[:800].sum() > 0.9 * mask[:800].sum()  # the blob is kept, strays are not
    np.testing.assert_array_equal(largest_component(xyz, mask, 0.0), mask)  # radius 0: every fragment


def test_the_piece_with_the_most_probability_wins_over_the_one_with_more_points():
    """A mask that spills onto a second object: 300 points the model doubts (p 0.55) and 200 it is sure
    of (p 0.98); by count the first piece wins, by probability mass the second."""
    rng = np.random.default_rng(0)
    doubted = rng.normal([1.0, 1.0, 0.5], 0.1, (300, 3))
    sure = rng.normal([3.0, 1.0, 0.5], 0.08, (200, 3))
    xyz = np.concatenate([doubted, sure]).astype(np.float32)
    weights = np.concatenate([np.full(300, 0.55), np.full(200, 0.98)]) + rng.uniform(-0.02, 0.02, 500)
    mask = np.ones(500, bool)
    by_mass = largest_component(xyz, mask, 0.16, weights)
    np.testing.assert_array_equal(by_mass, _open3d_largest(xyz, mask, 0.16, weights))
    assert by_mass[300:].sum() > 190 and not by_mass[:300].any()
    by_count = largest_component(xyz, mask, 0.16)
    assert by_count[:300].sum() > 280 and not by_count[300:].any()


def test_largest_component_edge_cases():
    xyz = np.zeros((3, 3), np.float32)
    for mask in (np.zeros(3, bool), np.array([False, True, False])):
        np.testing.assert_array_equal(largest_component(xyz, mask), mask)


def test_query_keeps_the_largest_piece_unless_told_not_to(run_args, labeled_store, tmp_path: Path):
    scene = labeled_store.scenes()[0]
    counts = {}
    for radius in ("0", "0.16"):
        out = tmp_path / radius
        args = [*run_args, "--scene", scene, "--out", str(out), "--component-radius", radius]
        result = CliRunner().invoke(query_main, [*args, "the red box", "the blue sphere"])
        assert result.exit_code == 0, result.output
        answers = json.loads((out / "answers.json").read_text())
        assert answers["component_radius"] == float(radius)
        masks = np.load(out / "masks.npz")["masks"]
        counts[radius] = masks.sum(1)
        assert [a["points"] for a in answers["answers"]] == masks.sum(1).tolist()
    assert np.all(counts["0.16"] <= counts["0"])
    xyz = labeled_store.scene(scene).chunk(0).xyz
    raw = np.load(tmp_path / "0" / "masks.npz")
    clean = np.load(tmp_path / "0.16" / "masks.npz")["masks"]
    for r, p, c in zip(raw["masks"], raw["probabilities"], clean, strict=True):
        np.testing.assert_array_equal(c, _open3d_largest(xyz, r, 0.16, p) if r.any() else r)
