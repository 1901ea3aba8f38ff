"""The parts' provenance as typed records (schemas.provenance): what liftgs-label and liftgs-fuse write is
read back through one reader each, stores written before the records read the same, and unknown keys
survive a round trip."""

from __future__ import annotations

import json
from dataclasses import asdict

import pytest

from liftgs.schemas.provenance import (
    FuseOptions,
    LabelMapRecord,
    LabelsProvenance,
    PointsProvenance,
)
from liftgs.schemas.store import StoreError


def test_what_the_clis_wrote_reads_back_through_the_records(labeled_store, stub_bundles):
    scene = labeled_store.scene(labeled_store.scenes()[0])
    raw_points = scene.part_attrs("points")["provenance"]
    points = scene.points_provenance()
    assert points.options == FuseOptions(window=3, window_stride=2)  # --window 3 --window-stride 2
    assert points.voxel == 0.05 and points.stage == "fuse" and points.label_map is None and not points.extra
    assert points.to_json() == raw_points  # the record writes exactly what it read: same keys, same order
    assert list(points.to_json()) == list(raw_points)
    raw_labels = scene.part_attrs("labels")["provenance"]
    labels = scene.labels_provenance()
    assert labels.config["amg"]["points_per_side"] == 16 and labels.frame_stride == 1
    assert set(labels.models) == {"sam", "clip"} and len(labels.models["sam"]["decoder.onnx"]) == 64
    assert labels.providers == "cpu" and labels.captioner is None and set(labels.bundles) == {"sam", "clip"}
    assert labels.to_json() == raw_labels and list(labels.to_json()) == list(raw_labels)


def test_an_older_stores_provenance_reads_with_the_defaults_of_its_time():
    """A points part written before visibility_step and tool_version were recorded, by a stage of its own."""
    old = {"voxel": 0.02, "frame_stride": 2, "depth_tolerance": 0.05, "stage": "demo"}
    points = PointsProvenance.from_json(old, "s.zarr/scenes/a/points")
    assert points.voxel == 0.02 and points.options.depth_tolerance == 0.05
    assert points.options.visibility_step == FuseOptions().visibility_step and points.stage == "demo"
    labels = LabelsProvenance.from_json({"stage": "label", "config": {"max_side": 640}})
    assert labels.frame_stride == 1 and labels.models is None and labels.config == {"max_side": 640}


def test_keys_this_version_does_not_know_survive_a_round_trip():
    written = {
        **asdict(FuseOptions(voxel=0.1)),
        "stage": "fuse",
        "tool_version": "9.9.9",
        "label_map": {"file": "/data/labels.tsv", "sha256": "ab" * 32, "column": "nyu40id"},
        "sensor": {"model": "a later liftgs records this"},
    }
    points = PointsProvenance.from_json(json.loads(json.dumps(written)), "p")
    assert points.label_map == LabelMapRecord("/data/labels.tsv", "ab" * 32, "nyu40id")
    assert points.extra == {"sensor": {"model": "a later liftgs records this"}}
    assert points.to_json() == written
    labels = {"stage": "label", "tool_version": "9.9.9", "frame_stride": 3, "config": {}, "gpu": "H100"}
    assert LabelsProvenance.from_json(labels).to_json() == labels


@pytest.mark.parametrize("voxel", [None, 0, -0.05, "0.05", True])
def test_a_points_part_without_a_usable_voxel_size_is_refused_naming_it(voxel):
    value = {"stage": "fuse"} if voxel is None else {"voxel": voxel}
    with pytest.raises(StoreError, match=r"s\.zarr/scenes/a/points: no fusion voxel size"):
        PointsProvenance.from_json(value, "s.zarr/scenes/a/points")
