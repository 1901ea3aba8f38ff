"""The stub SAM and CLIP bundles for tests, benchmarks and the demo (what `liftgs-stubs` writes).

DIR/sam (official batch-1 decoder), DIR/sam-batched (decoder with a dynamic prompt axis) and DIR/clip
(image + text towers, per-token text output, tokenizer.json), each with its bundle.json, and
DIR/captioner (an image-to-text export in Hugging Face's layout, labeler.stubs.captioner).
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

from liftgs.labeler.bundles import ClipImageTower, SamBundle
from liftgs.labeler.captioner.hf_onnx import OnnxCaptioner
from liftgs.labeler.stubs.captioner import export_captioner_stub
from liftgs.labeler.stubs.clip import CONTEXT, EMBED_DIM, export_clip_stub
from liftgs.labeler.stubs.sam import export_sam_stub
from liftgs.schemas.bundles import ClipSpec, SamSpec


def _write_spec(folder: Path, spec: object) -> None:
    data = asdict(spec)  # type: ignore[call-overload]
    data["note"] = "liftgs stub bundle: stands in for a real export, meaningful only on liftgs-synth scenes"
    (folder / "bundle.json").write_text(json.dumps(data, indent=2) + "\n")


def build_stubs(out: Path) -> dict[str, Path]:
    """Export all stub bundles under `out`, check each opens and validates, return {name: folder}."""
    out = Path(out)
    folders = {
        "sam": out / "sam",
        "sam-batched": out / "sam-batched",
        "clip": out / "clip",
        "captioner": out / "captioner",
    }
    for name in ("sam", "sam-batched"):
        export_sam_stub(folders[name], batched_decoder=name == "sam-batched")
        _write_spec(
            folders[name], SamSpec(layout="segment-anything", encoder="encoder.onnx", decoder="decoder.onnx")
        )
    export_clip_stub(folders["clip"])
    _write_spec(
        folders["clip"],
        ClipSpec(
            layout="open-clip",
            image="image.onnx",
            text="text.onnx",
            embed_dim=EMBED_DIM,
            context_length=CONTEXT,
            token_output="token_embeds",
            similarity="softmax",
        ),
    )
    export_captioner_stub(folders["captioner"])
    SamBundle(folders["sam"])
    SamBundle(folders["sam-batched"])
    ClipImageTower(folders["clip"])  # the text tower is the trainer side's (its tests open it)
    OnnxCaptioner(folders["captioner"])
    return folders
