"""ScanNet-format predictions over mesh vertices: nearest-point transfer against brute force, vertex
order of a binary PLY in ScanNet's layout, a misaligned mesh refused, and liftgs-eval --meshes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from liftgs.evaluation.instance_ap import InstancePrediction, average_precision
from liftgs.evaluation.scannet_format import (
    MeshError,
    PredictionFileError,
    point_for_vertex,
    read_mesh_vertices,
    read_predictions,
    write_predictions,
)


def write_scannet_ply(path: Path, vertices: np.ndarray) -> None:
    """A binary PLY laid out as ScanNet's _vh_clean_2.ply (xyz float, rgba uchar, int faces), written
    without open3d."""
    v = np.zeros(len(vertices), [("xyz", "<f4", 3), ("rgba", "u1", 4)])
    v["xyz"], v["rgba"] = vertices, 128
    faces = np.zeros(len(vertices) // 3, [("n", "u1"), ("idx", "<i4", 3)])
    faces["n"], faces["idx"] = 3, np.arange(len(faces) * 3).reshape(-1, 3)
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nproperty uchar alpha\n"
        f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(header.encode() + v.tobytes() + faces.tobytes())


def test_vertices_take_their_nearest_point_within_the_distance():
    rng = np.random.default_rng(0)
    points = rng.uniform(0, 4, (3000, 3))
    vertices = np.concatenate(
        [points[rng.permutation(3000)[:2000]] + rng.normal(0, 0.02, (2000, 3)), rng.uniform(10, 11, (300, 3))]
    )  # a part of the room no frame saw
    nearest = point_for_vertex(points, vertices, max_distance=0.1)
    distances = np.linalg.norm(vertices[:, None] - points[None], axis=-1)  # brute force [V,P]
    expected = np.where(distances.min(1) <= 0.1, distances.argmin(1), -1)
    np.testing.assert_array_equal(nearest, expected)
    assert (nearest[2000:] == -1).all()


def test_mesh_vertex_order_and_a_misaligned_mesh(tmp_path: Path):
    rng = np.random.default_rng(1)
    vertices = rng.uniform(0, 3, (999, 3)).astype(np.float32)
    write_scannet_ply(tmp_path / "scene0000_00_vh_clean_2.ply", vertices)
    read = read_mesh_vertices(tmp_path / "scene0000_00_vh_clean_2.ply")
    np.testing.assert_array_equal(read, vertices.astype(np.float64))
    with pytest.raises(
        MeshError, match=r"aligned.ply: only 0% of its 999 vertices.*frame of the scan's poses"
    ):
        point_for_vertex(vertices + np.float32(5.0), read, source="aligned.ply")


def test_eval_cli_writes_predictions_over_mesh_vertices(run_args, labeled_store, tmp_path):
    from liftgs.evaluation.cli import main as eval_main

    scene = labeled_store.scenes()[0]
    xyz = labeled_store.scene(scene).chunk(0).xyz
    rng = np.random.default_rng(2)
    vertices = np.concatenate([xyz[rng.permutation(len(xyz))] + rng.normal(0, 0.01, xyz.shape), xyz[:30] + 9])
    write_scannet_ply(tmp_path / "scans" / scene / f"{scene}_vh_clean_2.ply", vertices)
    args = [*run_args, "--task", "instseg"]
    points_run = CliRunner().invoke(eval_main, [*args, "--out", str(tmp_path / "points")])
    mesh_run = CliRunner().invoke(
        eval_main, [*args, "--out", str(tmp_path / "mesh"), "--meshes", str(tmp_path / "scans")]
    )
    assert points_run.exit_code == 0 and mesh_run.exit_code == 0, mesh_run.output
    report = json.loads((tmp_path / "mesh" / "instseg.json").read_text())
    assert report["scannet_pred"]["indexes"] == "mesh vertices" and scene in report["scannet_pred"]["meshes"]
    nearest = point_for_vertex(
        xyz, read_mesh_vertices(tmp_path / "scans" / scene / f"{scene}_vh_clean_2.ply")
    )
    listing = (tmp_path / "mesh" / "scannet_pred" / f"{scene}.txt").read_text()
    assert listing.count("\n") >= 1  # at least one predicted instance to compare
    assert listing == (tmp_path / "points" / "scannet_pred" / f"{scene}.txt").read_text()
    for line in listing.splitlines():
        mask_file = line.split()[0]
        on_points = np.loadtxt(tmp_path / "points" / "scannet_pred" / mask_file, dtype=np.uint8)
        on_vertices = np.loadtxt(tmp_path / "mesh" / "scannet_pred" / mask_file, dtype=np.uint8)
        assert len(on_vertices) == len(vertices)
        np.testing.assert_array_equal(on_vertices, np.where(nearest >= 0, on_points[nearest], 0))
    missing = CliRunner().invoke(eval_main, [*args, "--out", str(tmp_path / "x"), "--meshes", str(tmp_path)])
    assert missing.exit_code == 2 and f"no mesh for scene {scene}" in missing.output


def test_prediction_files_round_trip_to_the_in_memory_ap(tmp_path: Path):
    """Scores that differ in the 7th digit stay apart in the files (they tied with %.6f and the official
    script then ranked them otherwise): writer -> reader -> AP equals the in-memory AP to 1e-12."""
    rng = np.random.default_rng(1)
    gt_instance = np.repeat(np.arange(1, 9), 150)
    gt_label = np.where(gt_instance % 2, 5, 7)
    predictions = []
    for k in range(16):  # overlapping guesses with scores that agree to six digits
        inst = rng.integers(1, 9)
        start = (inst - 1) * 150 + rng.integers(-60, 60)
        m = np.zeros(len(gt_instance), bool)
        m[max(0, start) : start + 150] = True
        predictions.append(InstancePrediction(m, int(rng.choice([5, 7])), 0.9 + k * 1e-8))
    path = write_predictions(tmp_path / "pred", "scene0000_00", predictions)
    back = read_predictions(path, num_points=len(gt_instance))
    assert [p.score for p in back] == [p.score for p in predictions]
    assert all(
        (a.mask == b.mask).all() and a.label == b.label for a, b in zip(back, predictions, strict=True)
    )
    ours = average_precision([(gt_instance, gt_label, predictions)], [5, 7])
    theirs = average_precision([(gt_instance, gt_label, back)], [5, 7])
    np.testing.assert_allclose(theirs, ours, atol=1e-12, rtol=0)


def test_bad_prediction_files_name_the_file_and_line(tmp_path: Path):
    (tmp_path / "pred_mask").mkdir()
    (tmp_path / "pred_mask" / "a.txt").write_text("0\n1\n")
    path = tmp_path / "scene.txt"
    for text, message in (
        ("pred_mask/a.txt chair 0.5\n", "scene.txt:1: expected '<mask file> <label id> <confidence>'"),
        ("../outside.txt 3 0.5\n", "lies outside"),
        ("pred_mask/missing.txt 3 0.5\n", "missing.txt: expected one 0/1 value per line"),
    ):
        path.write_text(text)
        with pytest.raises(PredictionFileError, match=message):
            read_predictions(path)
    path.write_text("pred_mask/a.txt 3 0.5\n")
    with pytest.raises(PredictionFileError, match="2 values, expected 5"):
        read_predictions(path, num_points=5)


def _gt_file(path: Path, labels_and_sizes: list[tuple[int, int]], void: int) -> np.ndarray:
    """A benchmark GT file: label * 1000 + instance per vertex (instances 1.., then `void` zeros)."""
    values = [np.full(n, label * 1000 + k + 1) for k, (label, n) in enumerate(labels_and_sizes)]
    values.append(np.zeros(void, np.int64))
    data = np.concatenate(values)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, data, fmt="%d")
    return data


def test_liftgs_eval_scores_any_methods_files_over_the_benchmark_classes(tmp_path: Path):
    """A chair predicted on a sofa: over ScanNet20 (the benchmark's class set) it is a false positive;
    with --classes chair the sofa is void and the same files score AP 1 (and the output says that this is
    not the benchmark's class set)."""
    from liftgs.evaluation.cli import main as eval_main

    gt = _gt_file(tmp_path / "gt" / "scene0000_00.txt", [(5, 200), (6, 200)], void=100)  # chair, sofa
    on = lambda lo, hi: np.isin(np.arange(len(gt)), np.arange(lo, hi))  # noqa: E731
    predictions = [InstancePrediction(on(0, 200), 5, 0.5), InstancePrediction(on(200, 400), 5, 0.9)]
    write_predictions(tmp_path / "pred", "scene0000_00", predictions)
    args = ["--task", "instseg", "--pred", str(tmp_path / "pred"), "--gt", str(tmp_path / "gt")]
    result = CliRunner().invoke(eval_main, [*args, "--out", str(tmp_path / "a")])
    assert result.exit_code == 0, result.output
    scored = json.loads((tmp_path / "a" / "instseg.json").read_text())
    assert scored["class_set"] == "ScanNet20" and "not the benchmark" not in result.output
    in_memory = average_precision([(np.where(gt > 0, gt, 0), gt // 1000, predictions)], [5, 6])
    assert scored["classes"]["chair"]["AP50"] == pytest.approx(in_memory[0, 0]) and in_memory[0, 0] < 1.0
    assert scored["classes"]["sofa"]["AP50"] == 0.0 and scored["classes"]["bed"]["AP50"] is None
    result = CliRunner().invoke(eval_main, [*args, "--classes", "chair", "--out", str(tmp_path / "b")])
    assert result.exit_code == 0 and "not a benchmark's class set" in result.output, result.output
    assert json.loads((tmp_path / "b" / "instseg.json").read_text())["classes"]["chair"]["AP50"] == 1.0
    # a class table with splits (ScanNet200's head / common / tail, as the user's file gives them)
    table = tmp_path / "classes.json"
    table.write_text(
        json.dumps(
            {"categories": {"5": "chair", "6": "sofa"}, "splits": {"head": ["chair"], "tail": ["sofa"]}}
        )
    )
    result = CliRunner().invoke(eval_main, [*args, "--categories", str(table), "--out", str(tmp_path / "d")])
    assert result.exit_code == 0 and "mean head" in result.output and "mean tail" in result.output, (
        result.output
    )
    splits = json.loads((tmp_path / "d" / "instseg.json").read_text())["splits"]
    assert splits["tail"]["AP50"] == 0.0 and splits["head"]["AP50"] == pytest.approx(
        in_memory[0, 0], abs=1e-6
    )
    # the scenes are those with predictions (as in the official script); each needs its ground truth
    write_predictions(tmp_path / "pred", "scene0001_00", predictions)
    result = CliRunner().invoke(eval_main, [*args, "--out", str(tmp_path / "c")])
    assert result.exit_code == 2 and "no ground truth for scene0001_00" in result.output, result.output


# The ScanNet200 benchmark's constant files in their real layout (BenchmarkScripts/ScanNet200/), with a few
# made-up classes: ids are raw category ids; VALID_PANOPTIC_IDS are left out of the instance task.
CONSTANTS = """### constants ###
VALID_CLASS_IDS_20 = (1, 5)
VALID_CLASS_IDS_200 = (
1, 2, 7, 31)

CLASS_LABELS_200 = (
'wall', 'office chair', 'couch',
'lamp')
SCANNET_COLOR_MAP_200 = {0: (0., 0., 0.), 1: (174., 199., 232.)}
VALID_PANOPTIC_IDS = (1, 3)
"""
SPLITS = """HEAD_CATS_SCANNET_200 = ['office chair', 'wall']
COMMON_CATS_SCANNET_200 = ["couch"]
TAIL_CATS_SCANNET_200 = ["lamp"]
"""


def test_the_benchmarks_own_scannet200_files_give_its_class_set_and_splits_without_running_them(
    tmp_path: Path,
):
    """`--categories scannet200_constants.py` (the user's copy of the benchmark script) is parsed, never
    executed: classes by raw category id less wall/floor, the head/common/tail split from
    scannet200_splits.py beside it, and GT labels mapped with the label table's raw `id` column."""
    from liftgs.evaluation.cli import main as eval_main
    from liftgs.schemas.categories import CategoryError, load_categories, load_class_splits

    bench = tmp_path / "ScanNet200"
    bench.mkdir()
    (bench / "scannet200_constants.py").write_text(CONSTANTS)
    assert load_categories(bench / "scannet200_constants.py") == {2: "office chair", 7: "couch", 31: "lamp"}
    assert load_class_splits(bench / "scannet200_constants.py") == {}  # no splits file yet
    (bench / "scannet200_splits.py").write_text(SPLITS)
    assert load_class_splits(bench / "scannet200_constants.py") == {
        "head": ["office chair", "wall"],
        "common": ["couch"],
        "tail": ["lamp"],
    }
    evil = tmp_path / "evil" / "scannet200_constants.py"
    evil.parent.mkdir()
    marker = tmp_path / "ran"
    evil.write_text(f"import pathlib\npathlib.Path({str(marker)!r}).touch()\nVALID_CLASS_IDS_200 = (1,)\n")
    with pytest.raises(CategoryError, match="missing CLASS_LABELS_200"):
        load_categories(evil)
    evil.write_text("VALID_CLASS_IDS_200 = tuple(range(3))\nCLASS_LABELS_200 = ('a', 'b', 'c')\n")
    with pytest.raises(CategoryError, match="not a literal"):
        load_categories(evil)
    assert not marker.exists()
    # scored with raw ids: vertices labelled 2 * 1000 + k (an office chair) and 7 * 1000 + k (a couch)
    gt = _gt_file(tmp_path / "gt" / "scene0000_00.txt", [(2, 200), (7, 200)], void=100)
    on = lambda lo, hi: np.isin(np.arange(len(gt)), np.arange(lo, hi))  # noqa: E731
    write_predictions(tmp_path / "pred", "scene0000_00", [InstancePrediction(on(0, 200), 2, 0.9)])
    args = ["--task", "instseg", "--pred", str(tmp_path / "pred"), "--gt", str(tmp_path / "gt")]
    result = CliRunner().invoke(
        eval_main,
        [*args, "--categories", str(bench / "scannet200_constants.py"), "--out", str(tmp_path / "o")],
    )
    assert result.exit_code == 0, result.output
    assert "not a benchmark's class set" not in result.output and "mean head" in result.output
    scored = json.loads((tmp_path / "o" / "instseg.json").read_text())
    assert scored["class_set"] == "ScanNet200"
    assert scored["classes"]["office chair"]["AP50"] == 1.0 and scored["classes"]["couch"]["AP50"] == 0.0
    assert scored["classes"]["lamp"]["AP50"] is None and "wall" not in scored["classes"]
    assert scored["splits"]["head"]["AP50"] == 1.0 and scored["splits"]["common"]["AP50"] == 0.0
    # GT from annotation files (--label-map) is mapped to the raw ids ScanNet200 counts in, not nyu40 ids
    from liftgs.schemas.categories import label_column_for
    from liftgs.schemas.scannet_labels import read_label_map

    (tmp_path / "labels.tsv").write_text(TSV)
    column = label_column_for(bench / "scannet200_constants.py")
    assert read_label_map(tmp_path / "labels.tsv", column).by_name == {"office chair": 2, "couch": 7}


TSV = (
    "id\traw_category\tcategory\tcount\tnyu40id\teigen13id\tnyuClass\tnyu40class\teigen13class\n"
    "2\toffice chair\tchair\t90\t5\t4\tchair\tchair\tChair\n"
    "7\tcouch\tsofa\t40\t6\t9\tsofa\tsofa\tSofa\n"
)


def test_ground_truth_from_scannets_annotation_files(tmp_path: Path):
    """segs.json + aggregation.json + the label table, in their real layouts: each vertex takes its
    object's instance (objectId + 1) and nyu40 label; an unlisted category and unsegmented vertices are 0."""
    from liftgs.evaluation.evaluate import score_predictions
    from liftgs.evaluation.scannet_gt import axis_alignment, scene_gt
    from liftgs.schemas.scannet_labels import read_label_map

    scan = tmp_path / "scans" / "scene0000_00"
    scan.mkdir(parents=True)
    segments = np.repeat([10, 11, 12, 13, 14, 15], 100)  # 600 vertices in 6 over-segments
    (scan / "scene0000_00_vh_clean_2.0.010000.segs.json").write_text(
        json.dumps(
            {"params": {"kThresh": "0.0001"}, "sceneId": "scene0000_00", "segIndices": segments.tolist()}
        )
    )
    groups = [
        {"id": 0, "objectId": 0, "segments": [10, 11], "label": "office chair"},
        {"id": 1, "objectId": 1, "segments": [12], "label": "couch"},
        {"id": 2, "objectId": 2, "segments": [13], "label": "mystery"},
    ]
    (scan / "scene0000_00.aggregation.json").write_text(
        json.dumps({"sceneId": "scannet.scene0000_00", "appId": "Aggregator.v2", "segGroups": groups})
    )
    (tmp_path / "labels.tsv").write_text(TSV)
    labels = read_label_map(tmp_path / "labels.tsv")
    values = scene_gt(scan, labels)
    expected = np.concatenate([np.full(200, 5001), np.full(100, 6002), np.zeros(300, int)])
    np.testing.assert_array_equal(values, expected)
    # scored from the annotation files = scored from the equivalent GT file
    chair = InstancePrediction(np.arange(600) < 200, 5, 0.8)
    write_predictions(tmp_path / "pred", "scene0000_00", [chair])
    (tmp_path / "gt").mkdir()
    np.savetxt(tmp_path / "gt" / "scene0000_00.txt", expected, fmt="%d")
    from_files = score_predictions("instseg", tmp_path / "pred", tmp_path / "gt", tmp_path / "a")
    tsv = tmp_path / "labels.tsv"
    from_annotations = score_predictions(
        "instseg", tmp_path / "pred", tmp_path / "scans", tmp_path / "b", label_map=tsv
    )
    assert from_files.classes == from_annotations.classes and from_files.classes["chair"].AP == 1.0
    with pytest.raises(PredictionFileError, match="needs the label table"):
        score_predictions("instseg", tmp_path / "pred", tmp_path / "scans", tmp_path / "c")
    # ScanRefer's frame
    assert axis_alignment(scan) is None
    (scan / "scene0000_00.txt").write_text(
        "axisAlignment = 0 1 0 -1 -1 0 0 2 0 0 1 0 0 0 0 1\ncolorHeight = 968\n"
    )
    np.testing.assert_array_equal(axis_alignment(scan)[:2], [[0, 1, 0, -1], [-1, 0, 0, 2]])


def test_liftgs_eval_scores_scanrefer_boxes_in_the_axis_aligned_frame(tmp_path: Path):
    """ScanRefer-format predicted boxes against the annotated objects' vertices, taken in the frame of
    <scene>.txt's axisAlignment: a box right in that frame scores IoU ~1, the same box in the scan's frame
    does not; a missing prediction scores 0 and is counted."""
    from liftgs.evaluation.cli import main as eval_main

    scene = "scene0000_00"
    scan = tmp_path / "scans" / scene
    rng = np.random.default_rng(2)
    vertices = np.concatenate([rng.uniform(0, 1, (300, 3)), rng.uniform(2, 3, (300, 3))])  # two objects
    write_scannet_ply(scan / f"{scene}_vh_clean_2.ply", vertices)
    segments = np.repeat([0, 1], 300)
    (scan / f"{scene}_vh_clean_2.0.010000.segs.json").write_text(
        json.dumps({"segIndices": segments.tolist()})
    )
    groups = [
        {"id": 0, "objectId": 0, "segments": [0], "label": "office chair"},
        {"id": 1, "objectId": 1, "segments": [1], "label": "couch"},
    ]
    (scan / f"{scene}.aggregation.json").write_text(json.dumps({"sceneId": scene, "segGroups": groups}))
    c, s = np.cos(np.pi / 6), np.sin(np.pi / 6)
    align = np.array([[c, -s, 0, 1.0], [s, c, 0, 0.5], [0, 0, 1, 0], [0, 0, 0, 1]])
    (scan / f"{scene}.txt").write_text("axisAlignment = " + " ".join(map(str, align.ravel())) + "\n")
    aligned = vertices @ align[:3, :3].T + align[:3, 3]

    def corners(points: np.ndarray) -> list:
        lo, hi = points.min(0), points.max(0)
        return [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]

    refer = [
        {"scene_id": scene, "object_id": 0, "ann_id": "0", "object_name": "office_chair", "description": "a"},
        {"scene_id": scene, "object_id": 1, "ann_id": "0", "object_name": "couch", "description": "b"},
        {"scene_id": scene, "object_id": 1, "ann_id": "1", "object_name": "couch", "description": "c"},
    ]
    predictions = [
        {"scene_id": scene, "object_id": 0, "ann_id": "0", "bbox": corners(aligned[:300])},
        {"scene_id": scene, "object_id": 1, "ann_id": "0", "bbox": corners(vertices[300:])},  # scan frame
    ]
    (tmp_path / "refer.json").write_text(json.dumps(refer))
    (tmp_path / "pred.json").write_text(json.dumps(predictions))
    args = ["--task", "refer", "--pred", str(tmp_path / "pred.json"), "--refer", str(tmp_path / "refer.json")]
    result = CliRunner().invoke(
        eval_main, [*args, "--gt", str(tmp_path / "scans"), "--out", str(tmp_path / "o")]
    )
    assert result.exit_code == 0, result.output
    scored = json.loads((tmp_path / "o" / "refer.json").read_text())
    assert scored["missing"] == 1 and scored["overall"]["count"] == 3
    assert scored["overall"]["Acc@0.5"] == pytest.approx(1 / 3)  # only the box given in the aligned frame
    assert scored["unique"]["count"] == 3  # each object is the only described one of its class


def test_scannet200_classes_over_a_store_need_points_fused_with_raw_ids(tmp_path: Path):
    from store_fixtures import write_points

    from liftgs.evaluation.class_sets import check_label_column
    from liftgs.evaluation.run import EvalDataError
    from liftgs.schemas.store import Store

    constants = tmp_path / "scannet200_constants.py"
    constants.write_text(CONSTANTS)
    store = Store.create(tmp_path / "s.zarr")
    write_points(store, "scene0000_00")  # fused without --label-map
    with pytest.raises(EvalDataError, match="--label-column id"):
        check_label_column(store, ["scene0000_00"], str(constants))
    check_label_column(store, ["scene0000_00"], None)  # other class files: nothing to check
