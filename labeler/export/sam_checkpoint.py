"""`liftgs-export sam --checkpoint FILE.pth`: a segment-anything checkpoint (SAM ViT-B / L / H, or any ViT of
that architecture) to a bundle in segment-anything's own layout (labeler.sam_layouts.SAM_LAYOUTS
"segment-anything"): encoder.onnx is the image encoder on the normalised, zero-padded [B,3,S,S] batch
SamPredictor feeds it; decoder.onnx is segment_anything.utils.onnx.SamOnnxModel (what the package's
scripts/export_onnx_model.py exports, all four masks) with its prompt axis dynamic, so the labeler decodes a
frame's prompts in one call.

MobileSAM checkpoints (mobile_sam.pt: a TinyViT image encoder with SAM's prompt encoder and mask decoder)
are exported the same way through MobileSAM's own package (mobile_sam: its TinyViT, Sam and SamOnnxModel).

The checkpoint is read with torch.load(weights_only=True) (a file that needs code to load is refused;
the packages' own builders load without that guard, so they are not used to load it), and the
architecture is read from the weights' shapes, not from a model-type name.
"""

from __future__ import annotations

import importlib
import json
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from liftgs.labeler.export.common import (
    ExportError,
    Parity,
    load_weights_only,
    max_abs,
    need,
    probe_image,
    probe_prompts,
)
from liftgs.labeler.sam_layouts import SAM_LAYOUTS
from liftgs.labeler.stubs import export_onnx
from liftgs.schemas.bundles import SAM_DECODER_INPUTS, SAM_DECODER_OUTPUTS, SAM_PIXEL_MEAN, SAM_PIXEL_STD

PROMPT_DIM = 256  # segment-anything's prompt / mask-decoder width (every released model)


@dataclass(frozen=True)
class SamArchitecture:
    """What segment_anything's _build_sam is parameterised by, read from a checkpoint's weights."""

    embed_dim: int
    depth: int
    num_heads: int
    global_attn_indexes: tuple[int, ...]
    window_size: int
    image_size: int
    patch_size: int
    mlp_ratio: float
    decoder_mlp_dim: int


@dataclass(frozen=True)
class TinyVitArchitecture:
    """What MobileSAM's TinyViT image encoder is parameterised by, read from a checkpoint's weights. Stage 0
    is convolutional (MBConv): its entries of num_heads and window_sizes are not used."""

    embed_dims: tuple[int, ...]
    depths: tuple[int, ...]
    num_heads: tuple[int, ...]
    window_sizes: tuple[int, ...]
    mlp_ratio: float
    mbconv_expand_ratio: float
    local_conv_size: int
    num_classes: int
    decoder_mlp_dim: int
    image_size: int = 1024  # TinyViT's forward reshapes its output to a 64 x 64 grid: 1024 px only
    patch_size: int = 16  # the image-embedding grid is image_size / 16, as SAM's


def read_state(path: Path) -> dict[str, torch.Tensor]:
    """A checkpoint's state dict (a bare one, or under "model" / "state_dict"), loaded weights-only."""
    state = load_weights_only(path)
    for key in ("model", "state_dict"):
        if isinstance(state, dict) and isinstance(state.get(key), dict):
            state = state[key]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ExportError(f"{path}: expected a state dict of tensors (segment-anything's sam_vit_*.pth)")
    return state


def sam_architecture(state: dict[str, torch.Tensor], path: Path) -> SamArchitecture:
    """The ViT image encoder's size from its weights: width from the patch embedding, heads from the
    relative-position tables' head dim, global-attention blocks from their longer tables (2*64-1 rows at
    1024 px, against 2*14-1 for windowed blocks), window size and input size from those lengths."""
    patch = state.get("image_encoder.patch_embed.proj.weight")
    if patch is None:
        raise ExportError(
            f"{path}: no image_encoder.patch_embed.proj.weight (segment-anything's ViT) nor "
            "image_encoder.layers.* (MobileSAM's TinyViT); expected a SAM checkpoint"
        )
    depth = 1 + max(int(k.split(".")[2]) for k in state if k.startswith("image_encoder.blocks."))
    tables = [state[f"image_encoder.blocks.{b}.attn.rel_pos_h"] for b in range(depth)]
    lengths = [int(t.shape[0]) for t in tables]
    longest = max(lengths)
    windowed = [n for n in lengths if n < longest]
    grid = (longest + 1) // 2
    patch_size = int(patch.shape[-1])
    embed_dim = int(patch.shape[0])
    mlp = state["image_encoder.blocks.0.mlp.lin1.weight"].shape[0]
    return SamArchitecture(
        embed_dim=embed_dim,
        depth=depth,
        num_heads=embed_dim // int(tables[0].shape[1]),
        global_attn_indexes=tuple(b for b, n in enumerate(lengths) if n == longest) if windowed else tuple(),
        window_size=(windowed[0] + 1) // 2 if windowed else 0,
        image_size=grid * patch_size,
        patch_size=patch_size,
        mlp_ratio=mlp / embed_dim,
        decoder_mlp_dim=int(state["mask_decoder.transformer.layers.0.mlp.lin1.weight"].shape[0]),
    )


def is_tinyvit(state: dict[str, torch.Tensor]) -> bool:
    """MobileSAM's layout: TinyViT stages under image_encoder.layers (SAM's ViT has image_encoder.blocks)."""
    return any(k.startswith("image_encoder.layers.") for k in state)


def tinyvit_architecture(state: dict[str, torch.Tensor], path: Path) -> TinyVitArchitecture:
    """TinyViT's stages from its weights: widths from stage 0's first MBConv and the later stages' attention
    norms, blocks per stage, heads from the attention-bias tables [heads, offsets] (a w x w window has w*w
    distinct offsets), the MLP ratio, the local convolution's kernel and MBConv's expansion."""
    enc = "image_encoder.layers."

    def index(key: str, part: int) -> int:
        return int(key.split(".")[part])

    try:
        stages = 1 + max(index(k, 2) for k in state if k.startswith(enc))
        depths = tuple(
            1 + max(index(k, 4) for k in state if k.startswith(f"{enc}{i}.blocks.")) for i in range(stages)
        )
        expand = state[f"{enc}0.blocks.0.conv1.c.weight"]  # [dim * ratio, dim, 1, 1]
        later = [int(state[f"{enc}{i}.blocks.0.attn.norm.weight"].shape[0]) for i in range(1, stages)]
        dims = (int(expand.shape[1]), *later)
        biases = [state[f"{enc}{i}.blocks.0.attn.attention_biases"] for i in range(1, stages)]
        windows = [round(float(b.shape[1]) ** 0.5) for b in biases]
        if any(w * w != b.shape[1] for w, b in zip(windows, biases, strict=True)):
            raise KeyError("attention_biases of a square window")
        hidden = state[f"{enc}1.blocks.0.mlp.fc1.weight"].shape[0]
        head = state.get("image_encoder.head.weight")
        arch = TinyVitArchitecture(
            embed_dims=dims,
            depths=depths,
            num_heads=(1, *(int(b.shape[0]) for b in biases)),
            window_sizes=(7, *windows),
            mlp_ratio=hidden / dims[1],
            mbconv_expand_ratio=expand.shape[0] / dims[0],
            local_conv_size=int(state[f"{enc}1.blocks.0.local_conv.c.weight"].shape[-1]),
            num_classes=int(head.shape[0]) if head is not None else 0,
            decoder_mlp_dim=int(state["mask_decoder.transformer.layers.0.mlp.lin1.weight"].shape[0]),
        )
    except (KeyError, ValueError, IndexError) as exc:
        raise ExportError(
            f"{path}: image_encoder.layers.* but not MobileSAM's TinyViT weights ({exc}); expected "
            "mobile_sam.pt's layout"
        ) from None
    return arch


def assemble_sam(modeling: Any, image_encoder: nn.Module, arch: SamArchitecture | TinyVitArchitecture) -> Any:
    """`modeling`'s Sam (segment_anything.modeling or mobile_sam.modeling, the same classes) with this image
    encoder and the released prompt encoder / mask decoder, in eval mode."""
    grid = arch.image_size // arch.patch_size
    return modeling.Sam(
        image_encoder=image_encoder,
        prompt_encoder=modeling.PromptEncoder(
            embed_dim=PROMPT_DIM,
            image_embedding_size=(grid, grid),
            input_image_size=(arch.image_size, arch.image_size),
            mask_in_chans=16,
        ),
        mask_decoder=modeling.MaskDecoder(
            num_multimask_outputs=3,
            transformer=modeling.TwoWayTransformer(
                depth=2, embedding_dim=PROMPT_DIM, mlp_dim=arch.decoder_mlp_dim, num_heads=8
            ),
            transformer_dim=PROMPT_DIM,
            iou_head_depth=3,
            iou_head_hidden_dim=256,
        ),
        pixel_mean=list(SAM_PIXEL_MEAN),
        pixel_std=list(SAM_PIXEL_STD),
    ).eval()


def build_mobile_sam(arch: TinyVitArchitecture) -> nn.Module:
    """MobileSAM's Sam (mobile_sam's own classes): this TinyViT, SAM's prompt encoder and mask decoder."""
    need(
        "mobile_sam",
        "MobileSAM's package: pip install git+https://github.com/ChaoningZhang/MobileSAM; it imports timm "
        "and torchvision, the build matching your torch",
    )
    modeling = importlib.import_module("mobile_sam.modeling")
    encoder = modeling.TinyViT(
        img_size=arch.image_size,
        in_chans=3,
        num_classes=arch.num_classes,
        embed_dims=list(arch.embed_dims),
        depths=list(arch.depths),
        num_heads=list(arch.num_heads),
        window_sizes=list(arch.window_sizes),
        mlp_ratio=arch.mlp_ratio,
        drop_rate=0.0,
        drop_path_rate=0.0,
        use_checkpoint=False,
        mbconv_expand_ratio=arch.mbconv_expand_ratio,
        local_conv_size=arch.local_conv_size,
    )
    return assemble_sam(modeling, encoder, arch)


def build_sam(arch: SamArchitecture) -> nn.Module:
    """segment_anything's Sam with this image encoder and the released prompt encoder / mask decoder."""
    need("segment_anything")
    modeling = importlib.import_module("segment_anything.modeling")
    encoder = modeling.ImageEncoderViT(
        img_size=arch.image_size,
        patch_size=arch.patch_size,
        embed_dim=arch.embed_dim,
        depth=arch.depth,
        num_heads=arch.num_heads,
        mlp_ratio=arch.mlp_ratio,
        out_chans=PROMPT_DIM,
        qkv_bias=True,
        norm_layer=partial(nn.LayerNorm, eps=1e-6),
        use_rel_pos=True,
        window_size=arch.window_size,
        global_attn_indexes=arch.global_attn_indexes,
    )
    return assemble_sam(modeling, encoder, arch)


def batched_decoder(sam: nn.Module, package: str = "segment_anything") -> nn.Module:
    """`package`'s SamOnnxModel(return_single_mask=False) whose has_mask_input [P] multiplies prompt p's mask
    embedding (the package's version broadcasts it over the last axis, so it takes one prompt per call)."""
    SamOnnxModel = importlib.import_module(f"{package}.utils.onnx").SamOnnxModel

    class BatchedSamOnnxModel(SamOnnxModel):
        def _embed_masks(self, input_mask: torch.Tensor, has_mask_input: torch.Tensor) -> torch.Tensor:
            return super()._embed_masks(input_mask, has_mask_input.reshape(-1, 1, 1, 1))

    return BatchedSamOnnxModel(sam, return_single_mask=False).eval()


def export_sam_checkpoint(checkpoint: Path, out: Path) -> tuple[Parity, list[str]]:
    """Export the segment-anything checkpoint to `out`; returns (the parity check, notes)."""
    from liftgs.labeler.bundles import SamBundle

    sam, arch, package, model, note = _load_sam(checkpoint)
    out.mkdir(parents=True, exist_ok=True)
    encoder_name, decoder_name = SAM_LAYOUTS["segment-anything"]
    _export_sam(sam, package, arch.image_size, arch.image_size // arch.patch_size, out)
    bundle: dict[str, Any] = {
        "kind": "sam",
        "layout": "segment-anything",
        "encoder": encoder_name,
        "decoder": decoder_name,
        "image_size": arch.image_size,
        "pixel_mean": list(SAM_PIXEL_MEAN),
        "pixel_std": list(SAM_PIXEL_STD),
        "note": f"liftgs-export sam --checkpoint {checkpoint} ({model})",
    }
    (out / "bundle.json").write_text(json.dumps(bundle, indent=2) + "\n")
    return _parity(SamBundle(out), sam, encoder_name, decoder_name), [note]


def _load_sam(
    checkpoint: Path,
) -> tuple[nn.Module, SamArchitecture | TinyVitArchitecture, str, str, str]:
    """The checkpoint's model (segment-anything's ViT or MobileSAM's TinyViT, told apart by its weights)
    with its weights loaded, in eval mode: (model, architecture, package, model name, a note)."""
    state = read_state(checkpoint)
    arch: SamArchitecture | TinyVitArchitecture
    if is_tinyvit(state):
        arch, package, model = tinyvit_architecture(state, checkpoint), "mobile_sam", "MobileSAM"
        sam = build_mobile_sam(arch)
        note = (
            f"{checkpoint.name}: MobileSAM's TinyViT, stage widths {list(arch.embed_dims)}, blocks "
            f"{list(arch.depths)}, heads {list(arch.num_heads[1:])}, windows {list(arch.window_sizes[1:])}, "
            f"{arch.image_size} px input"
        )
    else:
        arch, package, model = (
            sam_architecture(state, checkpoint),
            "segment_anything",
            "segment-anything's SAM",
        )
        sam = build_sam(arch)
        note = (
            f"{checkpoint.name}: ViT width {arch.embed_dim}, {arch.depth} blocks, {arch.num_heads} heads, "
            f"global attention in blocks {list(arch.global_attn_indexes)}, {arch.image_size} px input"
        )
    try:
        sam.load_state_dict(state)
    except RuntimeError as exc:
        raise ExportError(f"{checkpoint}: does not match {model} ({arch}): {exc}") from None
    sam.eval()  # after loading: TinyViT's attention caches its position biases when put in eval mode
    return sam, arch, package, model, note


def _export_sam(sam: nn.Module, package: str, size: int, grid: int, out: Path) -> None:
    """The image encoder ([B,3,size,size] -> [B,256,grid,grid]) and the batched prompt decoder (every
    input's first axis the prompts) as the segment-anything layout's two files."""
    encoder_name, decoder_name = SAM_LAYOUTS["segment-anything"]
    encoder, decoder = sam.image_encoder, batched_decoder(sam, package)
    with torch.no_grad():
        export_onnx(
            encoder,
            (torch.zeros(1, 3, size, size),),
            out / encoder_name,
            input_names=["image"],
            output_names=["image_embeddings"],
            dynamic_axes={"image": {0: "batch"}, "image_embeddings": {0: "batch"}},
        )
        example = (
            torch.zeros(1, PROMPT_DIM, grid, grid),
            torch.full((2, 2, 2), size / 2.0),
            torch.tensor([[1.0, -1.0], [1.0, -1.0]]),
            torch.zeros(2, 1, 4 * grid, 4 * grid),
            torch.zeros(2),
            torch.tensor([size * 0.75, float(size)]),
        )
        prompt = {0: "prompts"}
        export_onnx(
            decoder,
            example,
            out / decoder_name,
            input_names=[s.name for s in SAM_DECODER_INPUTS],
            output_names=[s.name for s in SAM_DECODER_OUTPUTS],
            dynamic_axes={
                "point_coords": {0: "prompts", 1: "num_points"},
                "point_labels": {0: "prompts", 1: "num_points"},
                "mask_input": prompt,
                "has_mask_input": prompt,
                "masks": {0: "prompts", 2: "height", 3: "width"},
                "iou_predictions": prompt,
                "low_res_masks": prompt,
            },
        )


def _parity(bundle: Any, sam: nn.Module, encoder_name: str, decoder_name: str) -> Parity:
    """The labeler's own path (preprocessing, both sessions, batched prompts) against segment_anything's
    predictor path: image_encoder on the same pixels, prompt_encoder (a padding point, as SamPredictor adds
    without a box) and mask_decoder's three multimask outputs (ours: masks 1..3 of 4)."""
    rgb = probe_image(96)
    encoded = bundle.encode(rgb)
    h, w = rgb.shape[:2]
    pixels, (nh, nw) = bundle.pixels(rgb)
    prompts = probe_prompts(h, w)
    with torch.no_grad():
        embeddings = sam.image_encoder(torch.from_numpy(pixels))
        coords = torch.from_numpy(prompts * np.array([nw / w, nh / h], np.float32))[:, None, :]
        sparse, dense = sam.prompt_encoder(
            points=(coords, torch.ones(len(prompts), 1)), boxes=None, masks=None
        )
        masks, iou = sam.mask_decoder(
            image_embeddings=embeddings,
            image_pe=sam.prompt_encoder.get_dense_pe(),
            sparse_prompt_embeddings=sparse,
            dense_prompt_embeddings=dense,
            multimask_output=True,
        )
    low, scores = bundle.decode_points(encoded, prompts)
    diffs = {
        f"{encoder_name}: image_embeddings": max_abs(encoded.embeddings, embeddings),
        f"{decoder_name}: low_res_masks": max_abs(low[:, 1:], masks),
        f"{decoder_name}: iou_predictions": max_abs(scores[:, 1:], iou),
    }
    return Parity(diffs, tolerance=1e-3)


__all__ = [
    "ExportError",
    "SamArchitecture",
    "TinyVitArchitecture",
    "export_sam_checkpoint",
    "sam_architecture",
    "tinyvit_architecture",
]
