"""Captions of SAM segments as pseudo-language queries (paper Sec. 4.6, appendix "VLM Captions"): a prompt
image per segment (prompt.py), a captioner that answers it, an ONNX bundle in Hugging Face's layout
(hf_onnx.py) or an OpenAI-compatible VLM server (server.py), behind one `Captioner`."""

from __future__ import annotations

import json
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from liftgs.labeler.captioner.hf_onnx import OnnxCaptioner
from liftgs.labeler.captioner.prompt import prompt_images
from liftgs.labeler.captioner.server import CaptionerError, ServerCaptioner, ServerOptions, jpeg_data_url
from liftgs.schemas.captions import CaptionConfig, CaptionCounts, clean_caption
from liftgs.schemas.text_tower import ClipTextTower

__all__ = [
    "ENCODE_CHUNK",
    "CaptionCache",
    "Captioner",
    "CaptionerError",
    "SegmentCaptions",
    "ServerOptions",
    "is_server",
]


# segments whose prompt images are prepared (in a thread) and encoded together: small, so that the
# preparation not overlapped with a model call is one chunk's; the decoder still batches `batch` segments
ENCODE_CHUNK = 2


def is_server(spec: str) -> bool:
    """Whether --captioner names a server (http:// or https://) rather than a bundle folder."""
    return spec.startswith(("http://", "https://"))


class CaptionCache:
    """A server's answers for one scene, appended to a JSON-lines file as they arrive (flushed and synced
    per frame): a resumed or rerun labeling asks only what was never answered. A torn last line (a
    killed writer) is ignored."""

    def __init__(self, path: Path):
        self.path = path
        self.answers: dict[str, str] = {}
        if path.is_file():
            for line in path.read_text().splitlines():
                try:
                    row = json.loads(line)
                    self.answers[str(row["key"])] = str(row["caption"])
                except (ValueError, KeyError, TypeError):
                    continue

    def add(self, rows: dict[str, str]) -> None:
        if not rows:
            return
        self.answers.update(rows)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "a") as f:
            for key, caption in rows.items():
                f.write(json.dumps({"key": key, "caption": caption}) + "\n")
            f.flush()
            os.fsync(f.fileno())


@dataclass
class FrameCaptions:
    """captions [S] str (cleaned), what the clean-up changed, seconds in the captioner, cache hits."""

    captions: list[str]
    counts: CaptionCounts = field(default_factory=CaptionCounts)
    model_s: float = 0.0
    cached: int = 0


class Captioner:
    """One interface over both kinds: `spec` is a bundle folder or a server URL."""

    def __init__(
        self,
        spec: str,
        config: CaptionConfig,
        server: ServerOptions | None = None,
        providers: str = "cpu",
        threads: int = 0,
        batch: int = 16,
        encode_chunk: int = ENCODE_CHUNK,
    ):
        self.config = config
        self.batch = batch
        self.encode_chunk = encode_chunk
        self.backend: OnnxCaptioner | ServerCaptioner
        if is_server(spec):
            self.backend = ServerCaptioner(spec, server or ServerOptions(), config.prompt)
        else:
            self.backend = OnnxCaptioner(spec, providers, threads)

    @property
    def side(self) -> int:
        """The prompt images' side: the bundle's input size, or config.side for a server."""
        return self.backend.input_side if isinstance(self.backend, OnnxCaptioner) else self.config.side

    def identity(self) -> dict[str, Any]:
        """Provenance: the captioner's identity, the prompt and the settings it ran with."""
        settings = self.config.to_dict()
        if isinstance(self.backend, OnnxCaptioner):
            settings.pop("prompt")  # an image-to-text export takes no instruction
            settings["decoding"] = "greedy" if self.config.beams == 1 else "beam search"
        else:  # a server decodes as it is configured
            del settings["beams"], settings["length_penalty"]
            settings["server"] = {k: v for k, v in vars(self.backend.options).items() if k != "model"}
        return {**self.backend.identity(), "settings": settings}

    def caption_frame(
        self, image: np.ndarray, semantics: np.ndarray, boxes: np.ndarray, cache: CaptionCache | None = None
    ) -> FrameCaptions:
        """Captions of a frame's segments: image [H,W,3] uint8, semantics [H,W] int32, boxes [S,4]. An
        ONNX captioner decodes `batch` segments per call; their prompt images and pixel values are
        prepared in a thread, `encode_chunk` segments at a time, each chunk encoded as it is ready, so
        only the first chunk's preparation is not overlapped with a model call. `model_s` counts the time
        inside onnxruntime (or waiting for the server)."""
        out = FrameCaptions([])
        raw: list[str] = []
        n = len(boxes)
        if isinstance(self.backend, OnnxCaptioner):
            backend = self.backend

            def prepare(chunk: range) -> np.ndarray:
                return backend.pixels(prompt_images(image, semantics, boxes, self.config, self.side, chunk))

            batches = [range(lo, min(n, lo + self.batch)) for lo in range(0, n, self.batch)]
            before = backend.model_s
            with ThreadPoolExecutor(max_workers=1) as pool:  # one worker: chunks are prepared in order
                pending = [
                    [
                        pool.submit(prepare, b[i : i + self.encode_chunk])
                        for i in range(0, len(b), self.encode_chunk)
                    ]
                    for b in batches
                ]
                for chunks in pending:
                    hidden = np.concatenate([backend.encode(chunk.result()) for chunk in chunks])
                    raw += backend.decode(
                        hidden, self.config.max_tokens, self.config.beams, self.config.length_penalty
                    )
            out.model_s = backend.model_s - before
        else:
            images = prompt_images(image, semantics, boxes, self.config, self.side)
            urls = [jpeg_data_url(im) for im in images]
            keys = [self.backend.cache_key(u, self.config.max_tokens) for u in urls]
            known = cache.answers if cache is not None else {}
            ask = [i for i, k in enumerate(keys) if k not in known]
            t = time.perf_counter()
            answers = self.backend.caption_urls([urls[i] for i in ask], self.config.max_tokens)
            out.model_s += time.perf_counter() - t
            fresh = {keys[i]: a for i, a in zip(ask, answers, strict=True) if isinstance(a, str)}
            if cache is not None:
                cache.add(fresh)  # what was answered is kept even when the frame fails
            failed = [a for a in answers if not isinstance(a, str)]
            if failed:
                raise CaptionerError(f"{len(failed)} of {len(ask)} segments unanswered: {failed[0]}")
            out.cached = len(keys) - len(ask)
            raw = [fresh.get(k, known.get(k, "")) for k in keys]
        out.captions = [clean_caption(r, self.config.max_chars, out.counts) for r in raw]
        return out


class SegmentCaptions:
    """What labeling needs to caption segments: the captioner, and the CLIP text tower (of the bundle
    whose image tower gives Index2Semantics) that turns each caption into a pseudo-language query."""

    def __init__(self, captioner: Captioner, text: ClipTextTower):
        self.captioner = captioner
        self.text = text

    @property
    def uses_cache(self) -> bool:
        """Whether answers are worth caching across runs (a server's are; an ONNX bundle recomputes)."""
        return isinstance(self.captioner.backend, ServerCaptioner)

    def identity(self) -> dict[str, Any]:
        return {**self.captioner.identity(), "text_tower": str(self.text.folder)}

    def frame(
        self, image: np.ndarray, semantics: np.ndarray, boxes: np.ndarray, cache: CaptionCache | None
    ) -> tuple[FrameCaptions, np.ndarray]:
        """Captions of a frame's segments and their CLIP text embeddings [S,F] float16 L2-normalised;
        image [H,W,3] uint8, semantics [H,W] int32, boxes [S,4] xyxy."""
        captions = self.captioner.caption_frame(image, semantics, boxes, cache)
        if not captions.captions:
            return captions, np.zeros((0, self.text.spec.embed_dim), np.float16)
        t = time.perf_counter()
        pooled, _ = self.text.encode_texts(captions.captions)
        captions.model_s += time.perf_counter() - t
        return captions, pooled.astype(np.float16)
