"""Captioner benchmark (#16): captions/s and the share of time inside model calls for an ONNX captioner
in Hugging Face's layout, batched over a frame's segments against one segment per call (greedy, and
beam search with 3 beams); and a chat server's throughput against its concurrency.

    .venv/bin/python benchmarks/bench_captioner.py [--frames 4] [--latency 0.1]

Segments come from the stub SAM on synthetic frames (640x480, the labeling resolution). Captioners:
- the stub bundle (labeler.stubs.captioner: near-free, so it measures liftgs' own overhead);
- a random-weight ViT + GPT-2 VisionEncoderDecoder of CPU-realistic size (224 px, 16 px patches, width
  384, 4 layers, 8,000 tokens) exported in the same layout with its key/value cache (tests/hf_captioner;
  needs transformers, from the dev extra). Random weights decode until the token cap, the worst case.
Server: the loopback stub server with a fixed per-request latency (`--latency`, standing in for the
model on a GPU box; requests overlap as they do on vLLM-style servers).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from liftgs.labeler.amg import AmgConfig, MaskGenerator  # noqa: E402
from liftgs.labeler.bundles import ClipImageTower, SamBundle  # noqa: E402
from liftgs.labeler.captioner import ENCODE_CHUNK, Captioner, ServerOptions  # noqa: E402
from liftgs.labeler.scans import open_scan  # noqa: E402
from liftgs.labeler.segments import frame_segments  # noqa: E402
from liftgs.labeler.stubs.build import build_stubs  # noqa: E402
from liftgs.labeler.stubs.vlm_server import StubVlmServer  # noqa: E402
from liftgs.labeler.synth.scan import SynthOptions, write_synthetic_scan  # noqa: E402
from liftgs.schemas.captions import CaptionConfig  # noqa: E402


def frames_with_segments(work: Path, bundles: dict[str, Path], frames: int) -> list[tuple]:
    """(image [480,640,3], semantics, boxes) of `frames` synthetic frames segmented by the stub SAM."""
    scan = write_synthetic_scan(work / "scans" / "synth0000_00", 0, SynthOptions(frames=frames, objects=8))
    reader = open_scan(scan)
    sam, clip = SamBundle(bundles["sam-batched"]), ClipImageTower(bundles["clip"])
    generator = MaskGenerator(sam, AmgConfig(points_per_side=16))
    out = []
    for record in reader.records:
        image = reader.load(record).color
        segs, _ = frame_segments(image, generator.generate(image), clip, min_pixels=100)
        out.append((image, segs.semantics, segs.box))
    return out


def run(captioner: Captioner, frames: list[tuple]) -> dict[str, float]:
    start = time.perf_counter()
    captions = model_s = 0.0
    for image, semantics, boxes in frames:
        result = captioner.caption_frame(image, semantics, boxes)
        captions += len(result.captions)
        model_s += result.model_s
    wall = time.perf_counter() - start
    return {"captions": captions, "per_s": captions / wall, "model_share": model_s / wall, "wall": wall}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=4)
    parser.add_argument("--latency", type=float, default=0.1, help="The stub server's seconds per request.")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        bundles = build_stubs(work / "bundles")
        frames = frames_with_segments(work, bundles, args.frames)
        segments = sum(len(b) for *_, b in frames)
        print(f"{len(frames)} frames, {segments} segments ({segments / len(frames):.1f} per frame)\n")
        bundles_to_time = {"stub": bundles["captioner"]}
        try:
            from hf_captioner import export_tiny_captioner, tiny_model

            model = tiny_model(image=224, patch=16, hidden=384, layers=4, vocab=8000)
            bundles_to_time["ViT+GPT-2 (random, 224 px, width 384, 4+4 layers)"] = export_tiny_captioner(
                work / "vit-gpt2", model
            )
        except ImportError:
            print("(transformers is not installed: the ViT+GPT-2 rows are left out)\n")
        print(
            "| captioner | segments per decoder call | encoded (and prepared) per chunk | beams | "
            "captions/s | vs 1 per call | time in model calls |"
        )
        print("|---|---|---|---|---|---|---|")
        config = CaptionConfig(max_tokens=12)
        for name, folder in bundles_to_time.items():
            base = None
            # one chunk per batch: a frame's prompt images are all prepared before its first model call;
            # the last row is beam search (caption.beams 3) at the default batching
            for batch, chunk, beams in ((1, 1, 1), (16, 16, 1), (16, ENCODE_CHUNK, 1), (16, ENCODE_CHUNK, 3)):
                settings = replace(config, beams=beams)
                captioner = Captioner(str(folder), settings, batch=batch, encode_chunk=chunk)
                run(captioner, frames[:1])  # warm-up
                row = run(captioner, frames)
                base = base or row["per_s"]
                print(
                    f"| {name} | {batch} | {chunk} | {beams} | {row['per_s']:.1f} | "
                    f"{row['per_s'] / base:.2f}x | {100 * row['model_share']:.0f}% |"
                )
        print(f"\nserver with {args.latency * 1000:.0f} ms per request (stub answers):")
        print("| concurrency | captions/s | vs concurrency 1 |\n|---|---|---|")
        with StubVlmServer(bundles["captioner"], delay_s=args.latency) as server:
            base = None
            for concurrency in (1, 2, 4, 8, 16):
                captioner = Captioner(server.url, config, ServerOptions(concurrency=concurrency))
                row = run(captioner, frames)
                base = base or row["per_s"]
                print(f"| {concurrency} | {row['per_s']:.1f} | {row['per_s'] / base:.2f}x |")


if __name__ == "__main__":
    main()
