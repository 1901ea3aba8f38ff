"""Stub SAM: an ONNX encoder/decoder pair with segment-anything's exact signatures and colour-region masks.

Encoder: un-normalises the [B,3,1024,1024] input, samples one pixel in every 4x4 block and packs the
256x256 RGB image into 48 of the 256 embedding channels (space-to-depth), so the decoder sees the image
at its mask resolution.
Decoder: reads the colour under the first prompt point and scores every low-res pixel by chromaticity and
brightness distance to it. Its three multimask outputs are the colour region within a small radius, a
medium radius and the whole image (mask_input is added when has_mask_input is 1; a first point
labelled -1 selects nothing); output 0 (the single-mask token) is the medium one. The IoU prediction
falls with the share of undecided pixels (|logit| < 4) in the mask and with the share of the prompt's colour
region that a radius cut away, so incomplete masks score low and the whole object wins NMS.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from liftgs.labeler.stubs import export_onnx
from liftgs.schemas.bundles import SAM_DECODER_INPUTS, SAM_DECODER_OUTPUTS, SAM_PIXEL_MEAN, SAM_PIXEL_STD

LOW = 256  # low-res mask size
RADII = (0.0, 24.0, 64.0, 1.0e4)  # per output token; index 0 reuses the medium radius below
TOLERANCE = (0.0, 0.2, 0.22, 0.25)  # chromaticity distance at which a pixel leaves the mask
SHARPNESS = 60.0
SPATIAL_SHARPNESS = 20.0
LOGIT_CLAMP = 10.0  # symmetric, so bilinear upsampling puts the edge midway between in and out samples


class StubSamEncoder(nn.Module):
    """[B,3,1024,1024] normalised -> image_embeddings [B,256,64,64]."""

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("mean", torch.tensor(SAM_PIXEL_MEAN).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(SAM_PIXEL_STD).view(1, 3, 1, 1))

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        rgb = image * self.std + self.mean  # 0-255
        low = rgb[:, :, 2::4, 2::4]  # [B,3,256,256] point samples: no colour mixing across edges
        packed = F.pixel_unshuffle(low / 255.0, 4)  # [B,48,64,64]
        pad = torch.zeros(image.shape[0], 256 - 48, 64, 64, dtype=image.dtype)
        return torch.cat([packed, pad], dim=1)


class LayerNorm2d(nn.Module):
    """segment-anything's LayerNorm2d: layer norm over the channels of [B,C,H,W]."""

    def __init__(self, channels: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        mean = x.mean(1, keepdim=True)
        var = (x - mean).pow(2).mean(1, keepdim=True)
        x = (x - mean) / torch.sqrt(var + self.eps)
        return self.weight[:, None, None] * x + self.bias[:, None, None]


class WindowBlock(nn.Module):
    """A ViT block with attention inside non-overlapping windows of the [B,64,64,D] token grid (as
    segment-anything's ImageEncoderViT blocks, without the padding its 14-token windows need)."""

    def __init__(self, dim: int, heads: int, window: int) -> None:
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.qkv, self.proj = nn.Linear(dim, 3 * dim), nn.Linear(dim, dim)
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim))
        self.heads, self.window = heads, window

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, h, w, d = x.shape
        s, n = self.window, self.heads
        tokens = (
            self.norm1(x).view(b, h // s, s, w // s, s, d).permute(0, 1, 3, 2, 4, 5).reshape(-1, s * s, d)
        )
        q, k, v = self.qkv(tokens).view(-1, s * s, 3, n, d // n).permute(2, 0, 3, 1, 4).unbind(0)
        attn = torch.softmax(q @ k.transpose(-1, -2) / (d // n) ** 0.5, dim=-1) @ v  # [W,heads,s*s,d/heads]
        out = self.proj(attn.transpose(1, 2).reshape(-1, s * s, d))
        out = out.view(b, h // s, w // s, s, s, d).permute(0, 1, 3, 2, 4, 5).reshape(b, h, w, d)
        x = x + out
        return x + self.mlp(self.norm2(x))


class TinySamImageEncoder(nn.Module):
    """segment-anything's ImageEncoderViT in miniature, with small random weights: 16x16 patch embedding
    of the normalised [B,3,1024,1024] input, an absolute position embedding over the 64x64 grid, windowed
    transformer blocks, and the neck (1x1 conv, LayerNorm2d, 3x3 conv, LayerNorm2d) to image_embeddings
    [B,256,64,64]. Its exports have the shapes and conventions of real ones, not their masks."""

    def __init__(self, dim: int = 32, depth: int = 2, heads: int = 2, window: int = 8, seed: int = 0):
        super().__init__()
        generator = torch.Generator().manual_seed(seed)
        self.register_buffer("mean", torch.tensor(SAM_PIXEL_MEAN).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(SAM_PIXEL_STD).view(1, 3, 1, 1))
        self.patch_embed = nn.Conv2d(3, dim, 16, 16)
        self.pos_embed = nn.Parameter(torch.zeros(1, 64, 64, dim))
        self.blocks = nn.ModuleList(WindowBlock(dim, heads, window) for _ in range(depth))
        self.neck = nn.Sequential(
            nn.Conv2d(dim, 256, 1, bias=False),
            LayerNorm2d(256),
            nn.Conv2d(256, 256, 3, padding=1, bias=False),
            LayerNorm2d(256),
        )
        with torch.no_grad():
            for param in self.parameters():
                param.copy_(torch.randn(param.shape, generator=generator) * 0.05 + (param == 1).float())

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        x = self.patch_embed(image).permute(0, 2, 3, 1) + self.pos_embed  # [B,64,64,D]
        for block in self.blocks:
            x = block(x)
        return self.neck(x.permute(0, 3, 1, 2))


class WithPreprocess(nn.Module):
    """samexporter's --use-preprocess convention around an NCHW encoder: [H,W,3] float32 RGB 0-255 with the
    long side already 1024; the graph normalises and zero-pads to 1024x1024 itself -> [1,256,64,64]."""

    def __init__(self, inner: nn.Module) -> None:
        super().__init__()
        self.inner = inner

    def forward(self, input_image: torch.Tensor) -> torch.Tensor:
        x = (input_image.permute(2, 0, 1)[None] - self.inner.mean) / self.inner.std
        h, w = input_image.shape[0], input_image.shape[1]
        x = F.pad(x, (0, 1024 - w, 0, 1024 - h))
        return self.inner(x)


def export_sam_encoder(
    path: Path,
    *,
    architecture: str = "stub",
    convention: str = "nchw",
    input_name: str | None = None,
    output_name: str = "image_embeddings",
) -> None:
    """Write a SAM image encoder (to swap into a SAM bundle): the colour-packing stub ("stub") or the
    miniature ImageEncoderViT ("tiny-vit"), as segment-anything's export ("nchw": [B,3,1024,1024]
    normalised) or samexporter's --use-preprocess export ("hwc": [H,W,3] 0-255), its input named
    `input_name` (default: "image" / "input_image")."""
    inner = StubSamEncoder() if architecture == "stub" else TinySamImageEncoder()
    if convention == "nchw":
        name = input_name or "image"
        module, example = inner, torch.zeros(1, 3, 1024, 1024)
        dynamic = {name: {0: "batch"}, output_name: {0: "batch"}}
    else:
        name = input_name or "input_image"
        module, example = WithPreprocess(inner), torch.zeros(768, 1024, 3)
        dynamic = {name: {0: "height", 1: "width"}}
    export_onnx(
        module, (example,), path, input_names=[name], output_names=[output_name], dynamic_axes=dynamic
    )


class StubSamDecoder(nn.Module):
    """segment-anything ONNX decoder signature -> (masks [B,4,H,W], iou_predictions [B,4],
    low_res_masks [B,4,256,256]). Prompt axis B is 1 for the official export, dynamic for the batched one."""

    def __init__(self) -> None:
        super().__init__()
        ys, xs = torch.meshgrid(
            torch.arange(LOW, dtype=torch.float32), torch.arange(LOW, dtype=torch.float32), indexing="ij"
        )
        self.register_buffer("grid", torch.stack([xs, ys], dim=-1).view(1, LOW * LOW, 2))
        radii = torch.tensor(RADII)
        radii[0] = RADII[2]
        tol = torch.tensor(TOLERANCE)
        tol[0] = TOLERANCE[2]
        self.register_buffer("radii", radii.view(1, 4, 1))
        self.register_buffer("tolerance", tol.view(1, 4, 1))

    def forward(
        self,
        image_embeddings: torch.Tensor,
        point_coords: torch.Tensor,
        point_labels: torch.Tensor,
        mask_input: torch.Tensor,
        has_mask_input: torch.Tensor,
        orig_im_size: torch.Tensor,
    ):
        rgb = F.pixel_shuffle(image_embeddings[:, :48], 4)  # [1,3,256,256] in 0-1
        pix = rgb.flatten(2).transpose(1, 2)  # [1,P,3]
        total = pix.sum(-1, keepdim=True)
        chroma = 3.0 * pix / (total + 0.01)  # [1,P,3], sums to ~3
        bright = total / 3.0
        p = point_coords[:, :1, :] / 4.0  # [B,1,2] first point, low-res pixels
        cell = torch.clamp(torch.floor(p[:, 0, :]), 0, LOW - 1).to(torch.int64)  # [B,2] low-res pixel
        index = cell[:, 1] * LOW + cell[:, 0]
        c0 = chroma[0][index]  # [B,3] colour under the prompt
        b0 = bright[0][index]  # [B,1]
        # squared distances as |a|^2 - 2ab + |b|^2: matrix products instead of [B,P,3] temporaries
        grid = self.grid[0]  # [P,2]
        d2 = (grid**2).sum(-1)[None] - 2.0 * p[:, 0, :] @ grid.T + (p[:, 0, :] ** 2).sum(-1, keepdim=True)
        c2 = (chroma[0] ** 2).sum(-1)[None] - 2.0 * c0 @ chroma[0].T + (c0**2).sum(-1, keepdim=True)
        bright_d2 = (bright[0].T - b0) ** 2  # [B,P]
        dist = torch.sqrt(torch.relu(c2 + 0.02 * bright_d2) + 1e-8)  # [B,P]
        spatial = torch.sqrt(torch.relu(d2) + 1e-8)[:, None, :] / self.radii  # [B,4,P]
        colour = torch.clamp(SHARPNESS * (self.tolerance - dist[:, None, :]), -LOGIT_CLAMP, LOGIT_CLAMP)
        logits = colour - SPATIAL_SHARPNESS * F.relu(spatial - 1.0)
        # a prompt whose first point is padding (label -1) selects nothing; a previous mask adds its logits
        valid = (point_labels[:, :1] >= 0).float()[:, :, None]  # [B,1,1]
        logits = logits * valid - 100.0 * (1.0 - valid)
        prior = (has_mask_input.view(-1, 1, 1) * mask_input.flatten(2)).expand(-1, 4, -1)
        logits = logits + prior
        low_res = logits.reshape(logits.shape[0], 4, LOW, LOW)
        area = (logits > 0).float().sum(-1)
        undecided = (logits.abs() < 4.0).float().sum(-1)
        # pixels of the prompt's colour that a radius cut away: an incomplete mask predicts a lower IoU
        cut = ((colour > 0) & (spatial > 1.0)).float().sum(-1)
        iou = torch.clamp(1.0 - (undecided + cut) / (area + cut + 1.0), 0.0, 1.0)
        # full-resolution masks as segment-anything's export computes them
        up = F.interpolate(low_res, size=(1024, 1024), mode="bilinear", align_corners=False)
        scale = 1024.0 / torch.max(orig_im_size)
        prepadded = torch.floor(orig_im_size * scale + 0.5).to(torch.int64)
        up = up[..., : prepadded[0], : prepadded[1]]
        size = orig_im_size.to(torch.int64)
        masks = F.interpolate(up, size=(size[0], size[1]), mode="bilinear", align_corners=False)
        return masks, iou, low_res


def export_sam_stub(out_dir: Path, *, batched_decoder: bool) -> None:
    """Write encoder.onnx and decoder.onnx (batch-1 official signature, or a dynamic prompt axis)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    export_sam_encoder(out_dir / "encoder.onnx")
    dummy = (
        torch.zeros(1, 256, 64, 64),
        torch.full((1, 2, 2), 100.0),
        torch.tensor([[1.0, -1.0]]),
        torch.zeros(1, 1, 256, 256),
        torch.zeros(1),
        torch.tensor([480.0, 640.0]),
    )
    dynamic = {
        "point_coords": {1: "num_points"},
        "point_labels": {1: "num_points"},
        "masks": {2: "height", 3: "width"},
    }
    if batched_decoder:
        for name in (
            "point_coords",
            "point_labels",
            "mask_input",
            "has_mask_input",
            "masks",
            "iou_predictions",
            "low_res_masks",
        ):
            dynamic.setdefault(name, {})[0] = "prompts"
    export_onnx(
        StubSamDecoder(),
        dummy,
        out_dir / "decoder.onnx",
        input_names=[sig.name for sig in SAM_DECODER_INPUTS],
        output_names=[sig.name for sig in SAM_DECODER_OUTPUTS],
        dynamic_axes=dynamic,
    )
