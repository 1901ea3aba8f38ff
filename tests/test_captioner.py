"""Captioners (#16): prompt images as the paper draws them, the Hugging Face ONNX layout decoded with
its cache and checked against transformers' own generate, the stub bundle, the OpenAI-compatible server
path (concurrency, retries, garbage, cache), and the errors a user sees."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from liftgs.labeler.captioner import CaptionCache, Captioner, CaptionerError, ServerOptions
from liftgs.labeler.captioner.hf_onnx import OnnxCaptioner
from liftgs.labeler.captioner.prompt import context_window, prompt_image
from liftgs.labeler.scans import open_scan
from liftgs.labeler.stubs.captioner import export_captioner_stub
from liftgs.labeler.stubs.vlm_server import MODEL_NAME, StubVlmServer
from liftgs.labeler.synth.room import OBJECT_CATEGORIES
from liftgs.labeler.synth.scan import read_ground_truth
from liftgs.schemas.bundles import BundleError
from liftgs.schemas.captions import CaptionConfig, CaptionCounts, clean_caption

WALL = (140, 165, 220)


@pytest.fixture(scope="module")
def stub_bundle(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("captioner") / "stub"
    export_captioner_stub(out)
    return out


@pytest.fixture(scope="module")
def bundle_captions(stub_bundle) -> list[str]:
    """What the stub bundle itself (greedy, onnxruntime) answers for frame_with_objects' three segments:
    what every other path (beam search, the server, the cache) must give back."""
    image, semantics, boxes, _ = frame_with_objects()
    return Captioner(str(stub_bundle), CaptionConfig()).caption_frame(image, semantics, boxes).captions


def frame_with_objects() -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """A wall-coloured frame with three objects: (image [120,160,3], semantics, boxes [3,4], colours)."""
    image = np.full((120, 160, 3), WALL, np.uint8)
    semantics = np.full((120, 160), -1, np.int32)
    objects = [((40, 80, 50, 90), (205, 35, 35), "red"), ((10, 30, 10, 30), (35, 70, 210), "blue"),
               ((60, 110, 110, 150), (40, 165, 45), "green")]  # fmt: skip
    boxes = []
    for s, ((y0, y1, x0, x1), rgb, _) in enumerate(objects):
        image[y0:y1, x0:x1] = rgb
        semantics[y0:y1, x0:x1] = s
        boxes.append((x0, y0, x1 - 1, y1 - 1))
    return image, semantics, np.array(boxes, np.float32), [c for *_, c in objects]


def test_prompt_image_highlights_the_segment_and_boxes_it_in_red():
    image, semantics, boxes, _ = frame_with_objects()
    config = CaptionConfig(context=0.5, highlight_alpha=0.35, box_px=2)
    out = prompt_image(image, semantics == 0, boxes[0], config, side=80)
    assert out.shape == (80, 80, 3) and out.dtype == np.uint8
    # the box is 40 px, the window 80 px centred on it: scale 1, the segment sits at [20, 60)
    assert context_window(boxes[0], semantics.shape, 0.5) == (30, 20, 110, 100)
    expected = np.rint(0.65 * np.array([205, 35, 35]) + 0.35 * 255)
    assert np.array_equal(out[40, 40], expected)  # inside the segment: blended toward white
    assert np.array_equal(out[5, 5], WALL)  # context, untouched
    red = (out[..., 0] == 255) & (out[..., 1] == 0) & (out[..., 2] == 0)
    rows, cols = np.nonzero(red)
    assert rows.min() < 20 and rows.max() >= 60 and cols.min() < 20 and cols.max() >= 60  # around it
    assert not red[20:60, 20:60].any()  # the box never covers the segment


def test_prompt_window_past_the_image_border_is_black():
    image, semantics, boxes, _ = frame_with_objects()
    out = prompt_image(image, semantics == 1, boxes[1], CaptionConfig(context=1.0), side=60)
    assert np.array_equal(out[0, 0], [0, 0, 0])  # the window starts left of and above the frame


def test_clean_caption_counts_empty_and_overlong():
    counts = CaptionCounts()
    assert clean_caption('  "a red traffic light,"\n', 40, counts) == "a red traffic light"
    assert clean_caption("   ", 40, counts) == ""
    long = "the " + "very " * 30 + "big box"
    cut = clean_caption(long, 40, counts)
    assert len(cut) <= 40 and long.startswith(cut) and not cut.endswith(" ")
    assert (counts.captions, counts.empty, counts.truncated) == (3, 1, 1)


def test_stub_captioner_names_the_highlighted_colour_and_a_category(stub_bundle, bundle_captions):
    _, _, _, colours = frame_with_objects()
    words = [caption.split() for caption in bundle_captions]
    assert [w[:2] for w in words] == [["a", c] for c in colours]
    assert all(len(w) == 3 and w[2] in OBJECT_CATEGORIES for w in words), bundle_captions
    captioner = Captioner(str(stub_bundle), CaptionConfig())
    identity = captioner.identity()
    files = {"encoder_model.onnx", "decoder_model.onnx", "decoder_with_past_model.onnx", "tokenizer.json"}
    assert identity["kind"] == "onnx" and set(identity["sha256"]) >= files


def test_stub_captioner_names_colour_and_category_of_unseen_objects(stub_bundle, unseen_rooms):
    """Ground-truth instances of rooms that calibrated nothing (seeds 300-302), shown to the captioner
    as the labeler shows segments: the colour word is the instance's own for most (104 of 123 when
    written), the category word for about half (61; the 32-pixel silhouettes of box, cylinder and sphere
    overlap), but neither always, as a real captioner is right about most objects, not all."""
    captioner = Captioner(str(stub_bundle), CaptionConfig())
    colour_hits = category_hits = total = 0
    for scan in unseen_rooms:
        truth = {i["instance_id"]: (i["color"], i["category"]) for i in read_ground_truth(scan)["instances"]}
        reader = open_scan(scan)
        for record in reader.records:
            frame = reader.load(record)
            ids = [i for i in np.unique(frame.instance) if i in truth and (frame.instance == i).sum() >= 100]
            semantics = np.full(frame.instance.shape, -1, np.int32)
            boxes = []
            for s, i in enumerate(ids):
                semantics[frame.instance == i] = s
                ys, xs = np.nonzero(frame.instance == i)
                boxes.append([xs.min(), ys.min(), xs.max(), ys.max()])
            captions = captioner.caption_frame(frame.color, semantics, np.array(boxes, np.float32)).captions
            for caption, i in zip(captions, ids, strict=True):
                _, colour, category = caption.split()
                colour_hits += colour == truth[i][0]
                category_hits += category == truth[i][1]
                total += 1
    named = f"{colour_hits} colours and {category_hits} categories of {total} named"
    assert total > 60 and colour_hits / total > 0.75 and 0.4 < category_hits / total < 0.8, named


@pytest.mark.parametrize(("batch", "chunk"), [(1, 1), (2, 1), (2, 3), (3, 2), (16, 2), (16, 16)])
def test_captions_keep_segment_order_at_any_batch_and_chunk(stub_bundle, batch, chunk):
    """Segments are decoded `batch` at a time from chunks prepared and encoded `chunk` at a time (a
    chunk never spans two decoder batches): every split gives each segment its own caption."""
    image, semantics, boxes, colours = frame_with_objects()
    image, semantics = np.tile(image, (1, 2, 1)), np.tile(semantics, (1, 2))  # the three objects twice
    semantics[:, 160:] += np.where(semantics[:, 160:] >= 0, 3, 0)
    boxes = np.concatenate([boxes, boxes + np.array([160, 0, 160, 0], np.float32)])
    captioner = Captioner(str(stub_bundle), CaptionConfig(), batch=batch, encode_chunk=chunk)
    captions = captioner.caption_frame(image, semantics, boxes).captions
    one_at_a_time = [
        captioner.caption_frame(image, np.where(semantics == s, 0, -1), boxes[s : s + 1]).captions[0]
        for s in range(6)
    ]
    assert captions == one_at_a_time and [c.split()[1] for c in captions] == colours * 2
    assert captioner.caption_frame(image, semantics, boxes[:0]).captions == []


@pytest.mark.parametrize("merged", [False, True, None], ids=["decoder-pair", "merged", "no-cache"])
def test_real_hugging_face_export_decodes_as_transformers_generate(tmp_path, merged):
    """Greedy decoding of the export gives transformers' greedy `generate` (merged=None: an export of
    decoder_model.onnx alone, no cache, every step fed the whole prefix)."""
    pytest.importorskip("transformers")
    import torch
    from hf_captioner import export_tiny_captioner, tiny_model

    model = tiny_model()
    folder = export_tiny_captioner(tmp_path / "tiny", model, merged=bool(merged))
    if merged is None:
        (folder / "decoder_with_past_model.onnx").unlink()
    captioner = OnnxCaptioner(folder)
    assert captioner.merged == bool(merged) and (captioner.later is None) == (merged is None)
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (32, 32, 3), dtype=np.uint8) for _ in range(3)]
    pixels = captioner.preprocess(images)
    (hidden,) = captioner.encoder.run(["last_hidden_state"], {"pixel_values": pixels})
    ours = captioner.generate(hidden, max_tokens=10)
    with torch.no_grad():
        ref = model.generate(
            pixel_values=torch.from_numpy(pixels), max_new_tokens=10, do_sample=False, num_beams=1
        )
    for row, expected in zip(ours, ref.tolist(), strict=True):
        expected = expected[1:]  # the start token
        cut = next((i for i, t in enumerate(expected) if t == 2), len(expected))
        assert row == expected[:cut]
    assert sum(len(r) for r in ours) > 10  # the model does decode several tokens (not all EOS)
    texts = captioner.caption(images, max_tokens=10)
    assert all(isinstance(t, str) for t in texts) and any(t.startswith("w") for t in texts)


@pytest.mark.parametrize(
    ("merged", "beams", "length_penalty"),
    [(False, 3, 1.0), (True, 3, 1.0), (None, 3, 1.0), (False, 3, 0.0), (False, 3, 2.0), (False, 5, 1.0)],
    ids=["pair-3", "merged-3", "no-cache-3", "pair-3-no-penalty", "pair-3-long", "pair-5"],
)
def test_beam_search_decodes_as_transformers_beam_search(tmp_path, merged, beams, length_penalty):
    """Beam search over the export (with its cache; merged=None: decoder_model.onnx alone, every step
    fed the whole prefix) gives transformers' `generate(num_beams=...)` tokens for every segment of the
    batch, with and without a length penalty; the model's end token is made likely, so hypotheses end at
    different lengths and the ranking of finished beams is exercised."""
    pytest.importorskip("transformers")
    import torch
    from hf_captioner import export_tiny_captioner, tiny_model

    model = tiny_model(seed=1)
    with torch.no_grad():
        model.decoder.transformer.wte.weight[2] *= 3.0  # the end token (tied output row): often chosen
    folder = export_tiny_captioner(tmp_path / "tiny", model, merged=bool(merged))
    if merged is None:
        (folder / "decoder_with_past_model.onnx").unlink()
    captioner = OnnxCaptioner(folder)
    assert (captioner.later is None) == (merged is None)
    rng = np.random.default_rng(1)
    images = [rng.integers(0, 256, (32, 32, 3), dtype=np.uint8) for _ in range(6)]
    pixels = captioner.preprocess(images)
    (hidden,) = captioner.encoder.run(["last_hidden_state"], {"pixel_values": pixels})
    ours = captioner.beam_search(hidden, max_tokens=10, beams=beams, length_penalty=length_penalty)
    with torch.no_grad():
        ref = model.generate(
            pixel_values=torch.from_numpy(pixels),
            max_new_tokens=10,
            do_sample=False,
            num_beams=beams,
            length_penalty=length_penalty,
        )
    expected = [row[1:][: next((i for i, t in enumerate(row[1:]) if t == 2), 10)] for row in ref.tolist()]
    assert ours == expected
    assert any(len(r) < 10 for r in ours)  # some hypotheses end before the cap
    assert ours != captioner.generate(hidden, max_tokens=10)  # the search changes captions here
    assert captioner.decode(hidden, 10, beams=1) == captioner.decode(hidden, 10)


def test_beam_search_is_a_label_setting_named_in_the_provenance(stub_bundle, bundle_captions):
    """`--set caption.beams=3` reaches the decoder; the provenance says how captions were decoded; a width
    below 1 is refused with the setting's name."""
    from liftgs.labeler.config import load_label_config

    config = load_label_config(overrides=["caption.beams=3", "caption.length_penalty=0.5"]).caption
    assert (config.beams, config.length_penalty) == (3, 0.5)
    image, semantics, boxes, _ = frame_with_objects()
    captioner = Captioner(str(stub_bundle), config)
    assert captioner.caption_frame(image, semantics, boxes).captions == bundle_captions
    settings = captioner.identity()["settings"]
    assert (settings["decoding"], settings["beams"], settings["length_penalty"]) == ("beam search", 3, 0.5)
    assert Captioner(str(stub_bundle), CaptionConfig()).identity()["settings"]["decoding"] == "greedy"
    with pytest.raises(ValueError, match=r"caption\.beams must be >= 1"):
        load_label_config(overrides=["caption.beams=0"])


def test_bundle_missing_a_file_fails_before_any_frame(stub_bundle, tmp_path):
    for missing, needle in (
        ("tokenizer.json", "tokenizer.json"),
        ("preprocessor_config.json", "preprocessor_config.json"),
        ("decoder_model.onnx", "decoder_model_merged.onnx"),
    ):
        broken = tmp_path / missing
        shutil.copytree(stub_bundle, broken)
        (broken / missing).unlink()
        with pytest.raises(BundleError, match=needle):
            OnnxCaptioner(broken)


def test_bundle_with_the_wrong_signature_names_the_file(stub_bundle, tmp_path):
    broken = tmp_path / "swapped"
    shutil.copytree(stub_bundle, broken)
    shutil.copy(broken / "decoder_model.onnx", broken / "encoder_model.onnx")
    with pytest.raises(
        BundleError, match=r"encoder_model\.onnx: ONNX signature does not match.*pixel_values"
    ):
        OnnxCaptioner(broken)


def test_server_captions_with_bounded_concurrency_and_a_cache(stub_bundle, bundle_captions, tmp_path):
    image, semantics, boxes, _ = frame_with_objects()
    with StubVlmServer(stub_bundle, delay_s=0.05) as server:
        captioner = Captioner(server.url, CaptionConfig(side=64), ServerOptions(concurrency=2))
        assert captioner.identity()["model"] == MODEL_NAME
        cache = CaptionCache(tmp_path / "cache" / "scene.jsonl")
        first = captioner.caption_frame(image, semantics, boxes, cache)
        assert first.captions == bundle_captions and first.cached == 0
        assert server.chat_requests == 3 and server.max_in_flight <= 2
        again = Captioner(server.url, CaptionConfig(side=64), ServerOptions(concurrency=2)).caption_frame(
            image, semantics, boxes, CaptionCache(tmp_path / "cache" / "scene.jsonl")
        )  # a resumed run reads the cache from disk
        assert again.captions == first.captions and again.cached == 3 and server.chat_requests == 3


def test_server_faults_are_retried_then_reported(stub_bundle, bundle_captions):
    image, semantics, boxes, _ = frame_with_objects()
    options = ServerOptions(concurrency=1, retries=2, backoff_s=0.01, timeout_s=1.0)
    with StubVlmServer(stub_bundle, faults=["http-500", "garbage"]) as server:
        result = Captioner(server.url, CaptionConfig(side=64), options).caption_frame(
            image, semantics[:, :], boxes[:1]
        )
        assert result.captions == bundle_captions[:1] and server.chat_requests == 3
    with StubVlmServer(stub_bundle, faults=["garbage"] * 3) as server:
        captioner = Captioner(server.url, CaptionConfig(side=64), options)
        with pytest.raises(CaptionerError, match=r"not a chat-completions answer.*after 3 tries"):
            captioner.caption_frame(image, semantics, boxes[:1])
    with StubVlmServer(stub_bundle, faults=["slow"]) as server:  # a timeout is retried too
        slow = ServerOptions(concurrency=1, retries=1, backoff_s=0.01, timeout_s=0.5)
        result = Captioner(server.url, CaptionConfig(side=64), slow).caption_frame(
            image, semantics, boxes[:1]
        )
        assert result.captions == bundle_captions[:1] and server.chat_requests == 2
    with StubVlmServer(stub_bundle, faults=["empty"]) as server:
        result = Captioner(server.url, CaptionConfig(side=64), options).caption_frame(
            image, semantics, boxes[:1]
        )
        assert result.captions == [""] and result.counts.empty == 1


def test_a_failed_frame_keeps_its_answered_segments_in_the_cache(stub_bundle, bundle_captions, tmp_path):
    image, semantics, boxes, _ = frame_with_objects()
    options = ServerOptions(concurrency=1, retries=1, backoff_s=0.01)
    path = tmp_path / "scene.jsonl"
    with StubVlmServer(stub_bundle, faults=["garbage", "garbage"]) as server:  # the first segment's tries
        captioner = Captioner(server.url, CaptionConfig(side=64), options)
        with pytest.raises(CaptionerError, match="1 of 3 segments unanswered"):
            captioner.caption_frame(image, semantics, boxes, CaptionCache(path))
        asked = server.chat_requests
        result = captioner.caption_frame(image, semantics, boxes, CaptionCache(path))
        assert result.captions == bundle_captions
        assert result.cached == 2 and server.chat_requests == asked + 1


def test_unreachable_server_and_unknown_model_are_clear_errors(stub_bundle):
    with StubVlmServer(stub_bundle) as server:
        url = server.url
        with pytest.raises(CaptionerError, match="serves liftgs-stub-vlm, not 'llava'"):
            Captioner(url, CaptionConfig(), ServerOptions(model="llava"))
    with pytest.raises(CaptionerError, match=r"127\.0\.0\.1.*unreachable"):
        Captioner(url, CaptionConfig(), ServerOptions(retries=0, backoff_s=0.01, timeout_s=1.0))


def test_stub_server_stops_by_itself(stub_bundle):
    server = StubVlmServer(stub_bundle, idle_s=0.3)
    with server:
        thread = server._threads[0]
        thread.join(timeout=5)
        assert not thread.is_alive()


def _rename_tensors(path: Path, renames: dict[str, str]) -> None:
    """Rename graph inputs / outputs of the ONNX file at `path` (and every node reference), as an export
    that names its tensors its own way."""
    import onnx

    model = onnx.load(str(path))
    graph = model.graph
    for value in [*graph.input, *graph.output]:
        value.name = renames.get(value.name, value.name)
    for node in graph.node:
        node.input[:] = [renames.get(n, n) for n in node.input]
        node.output[:] = [renames.get(n, n) for n in node.output]
    onnx.save(model, str(path))


def test_an_export_with_its_own_tensor_names_is_mapped_by_the_bundle_json_its_refusal_prints(
    stub_bundle, bundle_captions, tmp_path
):
    """Encoder and decoder tensors renamed: each refusal ends with the bundle.json that maps the official
    names to the export's; written back (encoder first, then the decoders), the bundle captions as the
    original does."""
    renamed = tmp_path / "renamed"
    shutil.copytree(stub_bundle, renamed)
    _rename_tensors(renamed / "encoder_model.onnx", {"pixel_values": "images", "last_hidden_state": "feats"})
    for name in ("decoder_model.onnx", "decoder_with_past_model.onnx", "decoder_model_merged.onnx"):
        if (renamed / name).is_file():
            _rename_tensors(renamed / name, {"logits": "scores"})
    for expected in (
        '"encoder_inputs": {"pixel_values": "images"}',
        '"decoder_outputs": {"logits": "scores"}',
    ):
        with pytest.raises(BundleError) as refused:
            OnnxCaptioner(renamed)
        line = str(refused.value).splitlines()[-1].strip()
        assert expected in line and line.startswith("map the official names to this export's: write ")
        path, _, text = line.removeprefix("map the official names to this export's: write ").partition(": ")
        Path(path).write_text(text)  # the accepted bundle.json, merged with what the folder had
    assert json.loads((renamed / "bundle.json").read_text())["encoder_outputs"] == {
        "last_hidden_state": "feats"
    }
    image, semantics, boxes, _ = frame_with_objects()
    captions = Captioner(str(renamed), CaptionConfig()).caption_frame(image, semantics, boxes).captions
    assert captions == bundle_captions
