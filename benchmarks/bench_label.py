"""Labeler benchmark: frames/s, share of wall time inside model calls, and the batched decoder against the
official batch-1 decoder, with models whose cost is realistic on a CPU (not the near-free stubs); the
batched run beside busy processes (one per core, started and stopped here) against its time alone; then one
row per CLIP layout (open-clip, hf-clip, hf-joint, siglip) and one per downloaded SAM layout (hf-sam,
hf-sam2, sam2), with random-weight transformers models.

    .venv/bin/python benchmarks/bench_label.py [--frames 3] [--points-per-side 32]

Models (random weights, exported to ONNX with the bundle signatures):
- encoder: a convolutional network [1,3,1024,1024] -> [1,256,64,64] of about a second per frame here;
- decoder: SAM-shaped work - image-side features (a projection of the 64x64 embedding and a 4x transposed-
  convolution upscaling to 256x256) and, per prompt, attention of 4 mask tokens over the 4096 image tokens
  and a hypernetwork dot product with the upscaled features. The batched export computes the image side
  once per call, as exports with a dynamic prompt axis do; the batch-1 export repeats it for every prompt.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from neighbours import alone_and_loaded, loaded_line  # noqa: E402  (benchmarks/neighbours.py)

from liftgs.labeler.amg import AmgConfig  # noqa: E402
from liftgs.labeler.bundles import ClipImageTower, SamBundle  # noqa: E402
from liftgs.labeler.config import LabelConfig  # noqa: E402
from liftgs.labeler.label import label_scan  # noqa: E402
from liftgs.labeler.scans import open_scan  # noqa: E402
from liftgs.labeler.stubs import export_onnx  # noqa: E402
from liftgs.labeler.stubs.build import build_stubs  # noqa: E402
from liftgs.labeler.synth.scan import SynthOptions, write_synthetic_scan  # noqa: E402
from liftgs.schemas.bundles import SAM_DECODER_INPUTS, SAM_DECODER_OUTPUTS, SamSpec  # noqa: E402
from liftgs.schemas.cpu import keep_freed_memory  # noqa: E402
from liftgs.schemas.store import Store  # noqa: E402

CLIP_FRAMES = 8  # frames per CLIP-layout row (about 0.7 s each): the first frame's read is not amortised by 3


class Encoder(nn.Module):
    def __init__(self, width: int = 96, blocks: int = 44) -> None:
        super().__init__()
        layers: list[nn.Module] = [nn.Conv2d(3, width, 4, stride=4), nn.ReLU()]  # 256x256
        layers += [nn.Conv2d(width, width, 3, padding=1), nn.ReLU()]
        layers += [nn.Conv2d(width, 2 * width, 2, stride=2), nn.ReLU()]  # 128x128
        layers += [nn.Conv2d(2 * width, 2 * width, 3, padding=1), nn.ReLU()] * 2
        layers += [nn.Conv2d(2 * width, 256, 2, stride=2), nn.ReLU()]  # 64x64
        layers += [m for _ in range(blocks) for m in (nn.Conv2d(256, 256, 3, padding=1), nn.ReLU())]
        self.net = nn.Sequential(*layers)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.net(image)


class Decoder(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.project = nn.Conv2d(256, 256, 1)
        self.upscale = nn.Sequential(
            nn.ConvTranspose2d(256, 64, 2, stride=2),
            nn.GELU(),
            nn.ConvTranspose2d(64, 32, 2, stride=2),
            nn.GELU(),
        )
        self.prompt = nn.Linear(2, 256)
        self.tokens = nn.Parameter(torch.randn(4, 256) * 0.02)
        self.hyper = nn.Linear(256, 32)
        self.iou = nn.Linear(256, 1)
        self.register_buffer("token_index", torch.arange(4, dtype=torch.float32)[None] * 1.7)

    def forward(self, image_embeddings, point_coords, point_labels, mask_input, has_mask_input, orig_im_size):
        b = point_coords.shape[0]
        keys = self.project(image_embeddings).flatten(2).transpose(1, 2)  # [1,4096,256]
        up = self.upscale(image_embeddings).flatten(2)  # [1,32,65536]
        q = self.tokens[None] + self.prompt(point_coords[:, :1, :] / 1024.0) * point_labels[:, :1, None]
        attn = torch.softmax(q @ keys.transpose(1, 2) / 16.0, dim=-1)  # [B,4,4096]
        q = q + attn @ keys
        raw = self.hyper(q) @ up  # [B,4,65536]
        raw = (raw - raw.mean(-1, keepdim=True)) / (raw.std(-1, keepdim=True) + 1e-6)
        low = (20.0 * raw).reshape(b, 4, 256, 256)  # [B,4,256,256]: regions with sharp edges
        low = low + has_mask_input.view(-1, 1, 1, 1) * mask_input
        # pseudo-random scores in [0.82, 0.90] per prompt and token: about a quarter pass the 0.88 filter
        phase = point_coords[:, :1, 0] * 12.9898 + point_coords[:, :1, 1] * 78.233 + self.token_index
        iou = 0.86 + 0.04 * torch.sin(phase) + 0.0 * self.iou(q)[..., 0]
        masks = low[..., :1, :1] + 0.0 * orig_im_size.sum()
        return masks, iou, low


def export_realistic_sam(folder: Path, batched: bool) -> Path:
    torch.manual_seed(0)
    folder.mkdir(parents=True, exist_ok=True)
    export_onnx(
        Encoder().eval(),
        (torch.zeros(1, 3, 1024, 1024),),
        folder / "encoder.onnx",
        input_names=["image"],
        output_names=["image_embeddings"],
    )
    names = [sig.name for sig in SAM_DECODER_INPUTS]
    dummy = (
        torch.zeros(1, 256, 64, 64),
        torch.zeros(1, 2, 2),
        torch.ones(1, 2),
        torch.zeros(1, 1, 256, 256),
        torch.zeros(1),
        torch.tensor([480.0, 640.0]),
    )
    dynamic = (
        {
            n: {0: "prompts"}
            for n in (
                "point_coords",
                "point_labels",
                "mask_input",
                "has_mask_input",
                "iou_predictions",
                "low_res_masks",
                "masks",
            )
        }
        if batched
        else {}
    )
    export_onnx(
        Decoder().eval(),
        dummy,
        folder / "decoder.onnx",
        input_names=names,
        output_names=[sig.name for sig in SAM_DECODER_OUTPUTS],
        dynamic_axes=dynamic,
    )
    (folder / "bundle.json").write_text(json.dumps({**SamSpec().__dict__, "note": "benchmark model"}))
    return folder


def run(
    scan: Path, sam_dir: Path, clip_dir: Path, frames: int, points: int, open_filters: bool = False
) -> dict[str, float]:
    """Label `frames` frames; `open_filters` keeps every mask (random weights score low), so the
    post-processing of kept masks is timed too."""
    sam, clip = SamBundle(sam_dir), ClipImageTower(clip_dir)
    amg = AmgConfig(points_per_side=points)
    if open_filters:
        amg = AmgConfig(
            points_per_side=points, pred_iou_thresh=0, sam2_pred_iou_thresh=0, stability_score_thresh=0
        )
    config = LabelConfig(amg=amg, max_side=640)
    reader = open_scan(scan)
    reader.records = reader.records[:frames]
    with tempfile.TemporaryDirectory() as tmp:
        stats = label_scan(reader, Store.create(Path(tmp) / "s.zarr"), sam, clip, config)
    return {
        "per_frame": stats.total_s / stats.labeled,
        "model_share": stats.model_s / stats.total_s,
        "segments": stats.segments / stats.labeled,
    }


def main() -> None:
    keep_freed_memory()  # schemas.cpu: freed tensors' pages are reused, not faulted in again
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=3)
    parser.add_argument("--points-per-side", type=int, default=32)
    parser.add_argument(
        "--layouts", action=argparse.BooleanOptionalAction, default=True, help="Rows per SAM layout (#18)."
    )
    parser.add_argument(
        "--layout-frames",
        type=int,
        default=1,
        help="Frames per layout row (15-18x the batched row's time each: 3 took 8 of make bench's 20 min).",
    )
    parser.add_argument(
        "--clip-layouts", action=argparse.BooleanOptionalAction, default=True, help="Rows per CLIP layout."
    )
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="liftgs-bench-"))
    scan = write_synthetic_scan(work / "synth0000_00", 0, SynthOptions(frames=args.frames))
    stubs = build_stubs(work / "stubs")
    clip_dir = stubs["clip"]
    one = export_realistic_sam(work / "sam-1", batched=False)
    many = export_realistic_sam(work / "sam-n", batched=True)
    sam = SamBundle(many)
    sam.encode(np.zeros((480, 640, 3), np.uint8))  # warm-up
    t = time.perf_counter()
    sam.encode(np.zeros((480, 640, 3), np.uint8))
    print(
        f"labeler benchmark, {args.frames} frames of 640x480, {args.points_per_side}^2 prompts per frame; "
        f"encoder {time.perf_counter() - t:.2f} s per frame"
    )
    batched = run(scan, many, clip_dir, args.frames, args.points_per_side)
    single = run(scan, one, clip_dir, args.frames, args.points_per_side)
    for name, r in (("batched decoder", batched), ("batch-1 decoder", single)):
        print(
            f"  {name}: {1 / r['per_frame']:.3f} frames/s ({r['per_frame']:.2f} s/frame), "
            f"{100 * r['model_share']:.1f}% of wall time in model calls (target >= 90%), "
            f"{r['segments']:.1f} segments/frame"
        )
    print(
        f"  batched / batch-1 speed per frame: {single['per_frame'] / batched['per_frame']:.1f}x "
        "(target >= 5x)"
    )
    print(
        loaded_line(
            f"batched decoder, {args.frames} frames,",
            *alone_and_loaded(lambda: run(scan, many, clip_dir, args.frames, args.points_per_side)),
        )
    )
    if args.clip_layouts:
        clip_layout_rows(work, stubs["sam-batched"])
    if args.layouts:
        sam_layout_rows(work, scan, clip_dir, args, batched["per_frame"])


def clip_layout_rows(work: Path, sam_dir: Path) -> None:
    """A row per CLIP layout, on the stub SAM's segments."""
    print(
        "  per CLIP layout (random-weight CLIPModel / SiglipModel, ViT 256 wide, 4 layers, 224 px in 16 "
        "px patches, one crop per segment; the stub SAM, whose colour regions give real segments):"
    )
    clip_scan = write_synthetic_scan(work / "synth0001_00", 1, SynthOptions(frames=CLIP_FRAMES))
    for layout, folder in clip_layout_bundles(work / "clip-layouts").items():
        r = run(clip_scan, sam_dir, folder, CLIP_FRAMES, 16)
        print(
            f"    {layout:<9} {1 / r['per_frame']:.3f} frames/s ({r['per_frame']:.2f} s/frame), "
            f"{100 * r['model_share']:.1f}% of wall time in model calls (target >= 90%), "
            f"{r['segments']:.1f} segments/frame"
        )


def sam_layout_rows(
    work: Path, scan: Path, clip_dir: Path, args: argparse.Namespace, batched_per_frame: float
) -> None:
    """A row per SAM layout, timed against the batched row (batched_per_frame seconds a frame)."""
    print(
        "  per layout (random-weight transformers models of CPU-realistic width, batched decoders; "
        "IoU and stability thresholds 0, as random weights score low, so every mask is post-processed):"
    )
    for layout, folder in layout_bundles(work / "layouts").items():
        frames = min(args.layout_frames, args.frames)
        r = run(scan, folder, clip_dir, frames, args.points_per_side, open_filters=True)
        print(
            f"    {layout:<8} {1 / r['per_frame']:.3f} frames/s ({r['per_frame']:.2f} s/frame, "
            f"{r['per_frame'] / batched_per_frame:.2f}x the batched row's time), "
            f"{100 * r['model_share']:.1f}% of wall time in model calls (target >= 90%), "
            f"{r['segments']:.1f} segments/frame"
        )


def layout_bundles(work: Path) -> dict[str, Path]:
    """The #18 layouts from random-weight transformers models: SamModel (256-wide 4-layer ViT) through
    liftgs-export (hf-sam), Sam2Model (a 64..512-wide Hiera) through liftgs-export (hf-sam2) and through
    samexporter's names (sam2)."""
    import warnings

    from hf_models import export_sam2_like_samexporter, tiny_sam, tiny_sam2

    from liftgs.labeler.export.hf_sam import export_hf_sam

    warnings.simplefilter("ignore")
    sam = tiny_sam(work / "sam-checkpoint", width=256, layers=4)
    sam2 = tiny_sam2(work / "sam2-checkpoint", width=64)
    export_hf_sam(sam, work / "hf-sam")
    export_hf_sam(sam2, work / "hf-sam2")
    export_sam2_like_samexporter(sam2, work / "sam2")
    return {name: work / name for name in ("hf-sam", "hf-sam2", "sam2")}


def clip_layout_bundles(work: Path) -> dict[str, Path]:
    """One bundle per CLIP layout from random-weight transformers models of CPU-realistic size: hf-clip
    (CLIPModel through liftgs-export: vision_model.onnx + text_model.onnx), hf-joint (the same model as
    optimum's one model.onnx with both towers, in onnx/ as on the hubs), open-clip (the two towers as
    image.onnx + text.onnx named in bundle.json) and siglip (SiglipModel through liftgs-export)."""
    import shutil
    import warnings

    from hf_models import export_joint_clip, tiny_clip, tiny_siglip
    from transformers import AutoModel

    from liftgs.labeler.export.hf_clip import export_hf_clip

    warnings.simplefilter("ignore")
    size = {"width": 256, "layers": 4, "image_size": 224, "patch": 16}
    clip = tiny_clip(work / "clip-checkpoint", **size)
    export_hf_clip(clip, work / "hf-clip")
    export_hf_clip(tiny_siglip(work / "siglip-checkpoint", **size), work / "siglip")
    joint = work / "hf-joint"
    shutil.copytree(work / "hf-clip", joint, ignore=shutil.ignore_patterns("*.onnx", "bundle.json"))
    (joint / "onnx").mkdir()
    export_joint_clip(AutoModel.from_pretrained(str(clip)).eval(), joint / "onnx" / "model.onnx", 16, 224)
    towers = work / "open-clip"
    shutil.copytree(work / "hf-clip", towers)
    (towers / "vision_model.onnx").rename(towers / "image.onnx")
    (towers / "text_model.onnx").rename(towers / "text.onnx")
    spec = json.loads((towers / "bundle.json").read_text())
    names = {"image_input": "pixel_values", "text_input": "input_ids", "text_mask_input": "attention_mask"}
    spec |= {"layout": "open-clip", "image": "image.onnx", "text": "text.onnx", **names}
    (towers / "bundle.json").write_text(json.dumps(spec))
    return {name: work / name for name in ("open-clip", "hf-clip", "hf-joint", "siglip")}


if __name__ == "__main__":
    main()
