"""Labeler benchmark: frames/s, share of wall time inside model calls, and the batched decoder against the
official batch-1 decoder, with models whose cost is realistic on a CPU (not the near-free stubs).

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

from labeler.amg import AmgConfig  # noqa: E402
from labeler.bundles import ClipImageTower, SamBundle  # noqa: E402
from labeler.config import LabelConfig  # noqa: E402
from labeler.label import label_scan  # noqa: E402
from labeler.scans import open_scan  # noqa: E402
from labeler.stubs import export_onnx  # noqa: E402
from labeler.stubs.build import build_stubs  # noqa: E402
from labeler.synth.scan import SynthOptions, write_synthetic_scan  # noqa: E402
from schemas.bundles import SAM_DECODER_INPUTS, SAM_DECODER_OUTPUTS, SamSpec  # noqa: E402
from schemas.store import Store  # noqa: E402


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


def run(scan: Path, sam_dir: Path, clip_dir: Path, frames: int, points: int) -> dict[str, float]:

    sam, clip = SamBundle(sam_dir), ClipImageTower(clip_dir)
    config = LabelConfig(amg=AmgConfig(points_per_side=points), max_side=640)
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
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=3)
    parser.add_argument("--points-per-side", type=int, default=32)
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="liftgs-bench-"))
    scan = write_synthetic_scan(work / "synth0000_00", 0, SynthOptions(frames=args.frames))
    clip_dir = build_stubs(work / "stubs")["clip"]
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


if __name__ == "__main__":
    main()
