"""liftgs-label --captioner (#16) end to end: captions and their CLIP text embeddings in the labels part,
their provenance, the server path's cache and failures, liftgs-inspect, and pretraining on caption
queries (data.query_source)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from liftgs.labeler.cli import main as label_main
from liftgs.labeler.fuse_cli import main as fuse_main
from liftgs.labeler.scans import open_scan
from liftgs.labeler.stubs.vlm_server import StubVlmServer
from liftgs.labeler.synth.room import OBJECT_CATEGORIES
from liftgs.labeler.synth.scan import read_ground_truth
from liftgs.schemas.inspect_cli import main as inspect_main
from liftgs.schemas.store import Store
from liftgs.schemas.text_tower import ClipTextTower
from liftgs.trainer.data.dataset import DataConfig, StoreDataset
from liftgs.trainer.data.views import pick_queries
from liftgs.trainer.pretrain import PretrainTask
from liftgs.trainer.train import TrainConfig, train

FAST = ["--set", "amg.points_per_side=12", "--set", "min_segment_pixels=30", "--frame-stride", "2"]


def _label(stub_bundles, scan: Path, out: Path, *extra: str):
    args = [str(scan), "--sam", str(stub_bundles["sam-batched"]), "--clip", str(stub_bundles["clip"])]
    return CliRunner().invoke(label_main, [*args, "--out", str(out), *FAST, *extra])


@pytest.fixture(scope="module")
def captioned_store(stub_bundles, synth_scan, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("captions") / "store.zarr"
    store = Store.create(out)  # a store of the first schema version, which had no captions
    meta = json.loads((out / "zarr.json").read_text())
    meta["attributes"]["liftgs"]["schema_version"] = 1
    (out / "zarr.json").write_text(json.dumps(meta))
    assert Store.open(out).attrs["schema_version"] == 1
    result = _label(stub_bundles, synth_scan, out, "--captioner", str(stub_bundles["captioner"]))
    assert result.exit_code == 0, result.output
    assert store.attrs["schema_version"] == 2  # raised: a version-1 reader must refuse it
    assert "captions (" in result.output and "0 empty" in result.output, result.output
    result = CliRunner().invoke(fuse_main, [str(synth_scan), "--out", str(out)])
    assert result.exit_code == 0, result.output
    return out


def test_every_segment_has_a_caption_that_names_its_colour(captioned_store, stub_bundles, synth_scan):
    scene = Store.open(captioned_store).scene(synth_scan.name)
    assert scene.has_captions
    text = ClipTextTower(stub_bundles["clip"])
    truth_reader = open_scan(synth_scan)
    colours = {i["instance_id"]: i["color"] for i in read_ground_truth(synth_scan)["instances"]}
    named = checked = 0
    for t in range(scene.num_frames):
        segs = scene.segments(t)
        assert len(segs.captions) == len(segs.features) == len(segs.caption_features)
        assert segs.caption_features.dtype == np.float16
        norms = np.linalg.norm(segs.caption_features.astype(np.float32), axis=1)
        np.testing.assert_allclose(norms, 1.0, atol=2e-3)
        expected, _ = text.encode_texts(segs.captions)  # the stored embedding is the caption's
        np.testing.assert_allclose(segs.caption_features.astype(np.float32), expected, atol=2e-3)
        frame = scene.frame(t)
        instance = truth_reader.load(truth_reader.records[frame.frame_index]).instance
        step = frame.semantics.shape[0] // instance.shape[0]
        semantics = frame.semantics[::step, ::step]
        for s, caption in enumerate(segs.captions):
            ids, counts = np.unique(instance[semantics == s], return_counts=True)
            owner = int(ids[np.argmax(counts)])
            if owner in colours and counts.max() >= 0.9 * counts.sum() and segs.area[s] >= 400:
                checked += 1
                named += caption.split()[:2] == ["a", colours[owner]]
    assert checked >= 4 and named >= 0.75 * checked, (named, checked)


def test_provenance_names_the_captioner_and_inspect_shows_captions(captioned_store, synth_scan):
    scene = Store.open(captioned_store).scene(synth_scan.name)
    captioner = scene.part_attrs("labels")["provenance"]["captioner"]
    assert captioner["kind"] == "onnx" and len(captioner["sha256"]["decoder_with_past_model.onnx"]) == 64
    assert captioner["settings"]["decoding"] == "greedy" and captioner["captions"] > 0
    result = CliRunner().invoke(inspect_main, [str(captioned_store), synth_scan.name])
    assert result.exit_code == 0 and "valid" in result.output, result.output
    assert "captions:" in result.output and any(f" {c}" in result.output for c in OBJECT_CATEGORIES)


def test_pretraining_on_caption_queries_keeps_image_features_as_the_feature_target(captioned_store, tmp_path):
    store = Store.open(captioned_store)
    scene = store.scene(store.scenes()[0])
    rows = {
        name: np.concatenate([getattr(scene.segments(t), name) for t in range(scene.num_frames)])
        for name in ("features", "caption_features")
    }

    def rows_of(values: np.ndarray, name: str) -> bool:
        table = rows[name].astype(np.float32)
        return all(np.abs(table - v).max(1).min() == 0 for v in values)

    for source, query_rows in (("clip_image", "features"), ("caption", "caption_features")):
        data = StoreDataset([store], DataConfig(width=64, height=48, query_source=source))
        for ref in data.refs[:3]:
            sample = data.load(ref, 0, 0)
            assert len(sample.queries) and rows_of(sample.queries.numpy(), query_rows)
            assert rows_of(sample.features.numpy(), "features")  # the feature loss's targets
    segments = scene.segments(0)
    chosen = np.arange(len(segments.features))
    image = segments.features.astype(np.float32)
    mixed = pick_queries(segments.caption_features, chosen, image, "both", np.random.default_rng(0))
    from_caption = np.all(mixed == segments.caption_features.astype(np.float32), axis=1)
    from_image = np.all(mixed == image, axis=1)
    assert np.all(from_caption | from_image)
    differ = np.any(segments.caption_features.astype(np.float32) != image, axis=1)
    assert differ.any() and from_caption[differ].any() and from_image[differ].any()
    run = tmp_path / "run"
    data = DataConfig(width=32, height=24, min_pixels=20, query_source="caption")
    train([store], run, TrainConfig(steps=3, warmup=1, preview_every=0, data=data), progress=False)
    assert (run / "checkpoint.pt").is_file()


def test_caption_queries_need_captioned_labels(labeled_store):
    with pytest.raises(ValueError, match=r"labeled without captions.*--captioner"):
        PretrainTask([labeled_store], DataConfig(query_source="caption"))
    with pytest.raises(ValueError, match="query_source 'words'"):
        DataConfig(query_source="words")


def test_server_labels_resume_from_the_cache(stub_bundles, synth_scan, tmp_path):
    out = tmp_path / "store.zarr"
    with StubVlmServer(stub_bundles["captioner"]) as server:
        first = _label(
            stub_bundles, synth_scan, out, "--captioner", server.url, "--captioner-concurrency", "3"
        )
        assert first.exit_code == 0, first.output
        asked = server.chat_requests
        assert asked > 0 and server.max_in_flight <= 3
        cache = out / "caches" / "captions" / f"{synth_scan.name}.jsonl"
        assert len(cache.read_text().splitlines()) == asked
        again = _label(stub_bundles, synth_scan, out, "--captioner", server.url, "--overwrite")
        assert again.exit_code == 0, again.output
        assert server.chat_requests == asked and f"{asked} from the cache" in again.output
    scene = Store.open(out).scene(synth_scan.name)
    provenance = scene.part_attrs("labels")["provenance"]["captioner"]
    assert (
        provenance["kind"] == "server" and provenance["url"] == server.url and provenance["cached"] == asked
    )
    captions = [c for t in range(scene.num_frames) for c in scene.segments(t).captions]
    assert captions and all(c.split()[-1] in OBJECT_CATEGORIES for c in captions)  # the stub's words


def test_a_failing_server_fails_frames_and_keeps_what_was_committed(stub_bundles, synth_scan, tmp_path):
    out = tmp_path / "store.zarr"
    with StubVlmServer(stub_bundles["captioner"]) as server:
        assert _label(stub_bundles, synth_scan, out, "--captioner", server.url).exit_code == 0
    before = Store.open(out).scene(synth_scan.name)
    committed = before.part_attrs("labels")["commit"]
    with StubVlmServer(stub_bundles["captioner"], faults=["garbage"] * 1000) as server:
        (out / "caches").rename(tmp_path / "old-caches")  # nothing cached: every frame must ask
        result = _label(
            stub_bundles, synth_scan, out, "--captioner", server.url, "--captioner-retries", "1",
            "--overwrite", "--on-error", "fail",
        )  # fmt: skip
        assert result.exit_code == 1 and "not a chat-completions answer" in result.output, result.output
    assert Store.open(out).scene(synth_scan.name).part_attrs("labels")["commit"] == committed
    with StubVlmServer(stub_bundles["captioner"], faults=["garbage"] * 1000) as server:
        result = _label(
            stub_bundles, synth_scan, out, "--captioner", server.url, "--captioner-retries", "0",
            "--overwrite",
        )  # fmt: skip
        # every scene asked for failed: exit 1, the scene and its cause named once in the summary
        assert result.exit_code == 1, result.output
        summary = result.output.strip().splitlines()[-1]
        assert f"1 failed: {synth_scan.name}: the captioner answered none of its frames" in summary
        assert summary.count(synth_scan.name) == 1 and "unreadable" not in summary
    assert Store.open(out).scene(synth_scan.name).part_attrs("labels")["commit"] == committed


def test_frames_the_server_fails_are_recorded_and_counted(stub_bundles, synth_scan, tmp_path):
    out = tmp_path / "store.zarr"
    # the first frame's segments get garbage on every try; the other frames are answered
    with StubVlmServer(stub_bundles["captioner"], faults=["garbage"] * 2) as server:
        result = _label(
            stub_bundles, synth_scan, out, "--captioner", server.url, "--captioner-retries", "1",
            "--captioner-concurrency", "1",
        )  # fmt: skip
        assert result.exit_code == 0, result.output
        assert "1 frames failed in the captioner" in result.output, result.output
    rows = Store.open(out).frame_table().to_pylist()
    failed = [r for r in rows if r["status"] == "failed"]
    assert len(failed) == 1 and failed[0]["reason"].startswith("captioner: ")


def test_a_captioner_bundle_missing_a_file_fails_before_labeling(stub_bundles, synth_scan, tmp_path):
    broken = tmp_path / "captioner"
    broken.mkdir()
    for f in Path(stub_bundles["captioner"]).iterdir():
        if f.name != "tokenizer.json":
            (broken / f.name).write_bytes(f.read_bytes())
    result = _label(stub_bundles, synth_scan, tmp_path / "s.zarr", "--captioner", str(broken))
    assert result.exit_code == 2 and "tokenizer.json: missing" in result.output
    assert not (tmp_path / "s.zarr").exists() or not Store.open(tmp_path / "s.zarr").scenes()
