"""The captioner contract (paper Sec. 4.6 and appendix "VLM Captions"; docs/DESIGN.md, "Captions"): what a
captioner bundle or server must offer, the paper's instruction, the prompt-image settings, and the one
clean-up every caption goes through before it is stored. Pure: opening sessions and servers is the
labeler's job (`labeler.captioner`)."""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass
from typing import Any

# The instruction of the paper's appendix "VLM Captions", the default prompt of both captioner kinds.
PAPER_PROMPT = (
    "You are a helpful assistant for image captioning. You are given an image with a red bounding box "
    "specifying the object of interest. Caption that object in a few words, keeping it precise and "
    'concise. The object is also slightly highlighted. Examples output: "a red traffic light," "the box '
    'near the wall." Just output the caption; no other text is needed.'
)

# Hugging Face's ONNX layout of image-to-text models (optimum's `--task image-to-text-with-past`; the
# Transformers.js repositories keep the ONNX files in onnx/): the encoder, then the decoder as a pair
# (first step without a cache, later steps with it) or as one merged graph with a `use_cache_branch` flag.
HF_ENCODER = "encoder_model.onnx"
HF_DECODER = "decoder_model.onnx"
HF_DECODER_WITH_PAST = "decoder_with_past_model.onnx"
HF_DECODER_MERGED = "decoder_model_merged.onnx"
HF_JSON_FILES = (
    "config.json",
    "preprocessor_config.json",
    "tokenizer.json",
)  # generation_config.json optional
PAST_PREFIX = "past_key_values."  # decoder inputs: past_key_values.{layer}.{decoder|encoder}.{key|value}
PRESENT_PREFIX = "present."  # decoder outputs with the same suffixes


@dataclass(frozen=True)
class CaptionConfig:
    """How segments are shown to a captioner and how its answers are bounded.

    context: the crop around a segment's box grows by this share of the box's longer side on every side;
    side: the prompt image's side in pixels for a server (an ONNX bundle uses its preprocessor's size);
    highlight_alpha / highlight_rgb: the segment's pixels are blended toward this colour by this much;
    box_rgb / box_px: the box drawn around the segment (line width at the prompt image's size);
    max_tokens: the decoding cap (ONNX) or `max_tokens` of the request (server); beams: an ONNX
    captioner's beam width (1: greedy decoding; a server decodes as it is configured), length_penalty:
    finished beams are ranked by sum of log-probabilities / generated tokens ** length_penalty, as
    transformers' `generate` does; max_chars: longer captions are cut at a word boundary and counted;
    prompt: the instruction sent to a server."""

    context: float = 0.5
    side: int = 448
    highlight_alpha: float = 0.35
    highlight_rgb: tuple[int, int, int] = (255, 255, 255)
    box_rgb: tuple[int, int, int] = (255, 0, 0)
    box_px: int = 3
    max_tokens: int = 20
    beams: int = 1
    length_penalty: float = 1.0
    max_chars: int = 120
    prompt: str = PAPER_PROMPT

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class CaptionCounts:
    """What the clean-up changed over a run: empty answers kept as "", overlong ones cut."""

    captions: int = 0
    empty: int = 0
    truncated: int = 0

    def add(self, other: CaptionCounts) -> None:
        self.captions += other.captions
        self.empty += other.empty
        self.truncated += other.truncated


def clean_caption(text: str, max_chars: int, counts: CaptionCounts) -> str:
    """One line of at most `max_chars` characters: whitespace collapsed, one pair of surrounding quotes
    and a trailing period or comma removed (the paper's examples are quoted), cut at the last word
    boundary that fits. Counts empty and cut captions."""
    line = re.sub(r"\s+", " ", text).strip()
    if len(line) >= 2 and line[0] == line[-1] and line[0] in "\"'":
        line = line[1:-1].strip()
    line = line.strip("\"'").rstrip(".,;").strip()
    counts.captions += 1
    if len(line) > max_chars:
        cut = line[: max_chars + 1].rsplit(" ", 1)[0] if " " in line[:max_chars] else line[:max_chars]
        line = cut[:max_chars].rstrip()
        counts.truncated += 1
    if not line:
        counts.empty += 1
    return line
