"""Tiny randomly initialised Hugging Face models of the real architectures (transformers' SamModel,
Sam2Model, CLIPModel, SiglipModel), saved with save_pretrained as a user's checkpoint folder would be:
what `liftgs-export` turns into bundles in the tests. Real signatures (SAM: 1024 input, 256-channel 64x64
embeddings), few and narrow layers."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch


def hub_layout(bundle: Path, folder: Path) -> Path:
    """A bundle laid out as a Transformers.js hub folder: the ONNX files in onnx/, the configs at the top,
    no bundle.json (what a user downloads)."""
    (folder / "onnx").mkdir(parents=True)
    for f in bundle.iterdir():
        if f.suffix == ".onnx":
            shutil.copy(f, folder / "onnx" / f.name)
        elif f.name != "bundle.json":
            shutil.copy(f, folder / f.name)
    return folder


def tiny_sam(out: Path, seed: int = 0, width: int = 32, layers: int = 2) -> Path:
    """A SamModel with a `layers`-layer, `width`-wide ViT (windowed blocks, the last one global) at
    1024x1024 input (benchmarks/bench_label.py makes a wider one of CPU-realistic cost)."""
    from transformers import SamConfig, SamModel

    torch.manual_seed(seed)
    config = SamConfig(
        vision_config={
            "hidden_size": width,
            "num_hidden_layers": layers,
            "num_attention_heads": 2,
            "window_size": 8,
            "global_attn_indexes": [layers - 1],
            "mlp_dim": 2 * width,
            "num_pos_feats": 128,
            "initializer_range": 0.02,
        },
        mask_decoder_config={"mlp_dim": 256, "iou_head_hidden_dim": 64},
    )
    model = SamModel(config).eval()
    model.save_pretrained(str(out))
    return out


def tiny_sam2(out: Path, seed: int = 0, width: int = 16) -> Path:
    """A Sam2Model with a 5-block Hiera (16..128 wide, one global-attention block) at 1024x1024 input: the
    real feature pyramid [1,32,256,256], [1,64,128,128], [1,256,64,64]."""
    from transformers import Sam2Config, Sam2Model

    torch.manual_seed(seed)
    config = Sam2Config(
        vision_config={
            "backbone_config": {
                "model_type": "sam2_hiera_det_model",
                "blocks_per_stage": [1, 1, 2, 1],
                "embed_dim_per_stage": [width, 2 * width, 4 * width, 8 * width],
                "num_attention_heads_per_stage": [1, 1, 1, 1],
                "global_attention_blocks": [3],
                "hidden_size": width,
            },
            "backbone_channel_list": [8 * width, 4 * width, 2 * width, width],
        },
        mask_decoder_config={"mlp_dim": 256, "iou_head_hidden_dim": 64},
    )
    model = Sam2Model(config).eval()
    model.save_pretrained(str(out))
    return out


class _Sam2ExporterEncoder(torch.nn.Module):
    """samexporter's SAM2ImageEncoder signature over a transformers Sam2Model: image [1,3,S,S] ->
    high_res_feats_0, high_res_feats_1, image_embed."""

    def __init__(self, model: torch.nn.Module):
        super().__init__()
        self.model = model

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return tuple(self.model.get_image_embeddings(image))


class _Sam2ExporterDecoder(torch.nn.Module):
    """samexporter's SAM2ImageDecoder signature (multimask_output=True): the graph adds the padding point;
    masks [P,3,S/4,S/4] clamped to +-32 and iou_predictions [P,3]. A mask prompt (has_mask_input 1) is
    honoured for the first prompt's mask only: the labeler never sends one, the inputs must exist."""

    def __init__(self, model: torch.nn.Module):
        super().__init__()
        self.model = model

    def forward(
        self,
        image_embed,
        high_res_feats_0,
        high_res_feats_1,
        point_coords,
        point_labels,
        mask_input,
        has_mask_input,
    ):
        m = self.model
        sparse, dense = m.prompt_encoder(
            input_points=point_coords[None],
            input_labels=point_labels[None].long(),
            input_boxes=None,
            input_masks=None,
        )
        has = has_mask_input[:1].view(1, 1, 1, 1)
        dense = dense * (1 - has) + has * m.prompt_encoder.mask_embed(mask_input[:1])
        positional = m.get_image_wide_positional_embeddings()
        masks, iou = m.mask_decoder(
            image_embeddings=image_embed,
            image_positional_embeddings=positional,
            sparse_prompt_embeddings=sparse,
            dense_prompt_embeddings=dense,
            multimask_output=True,
            high_resolution_features=[high_res_feats_0, high_res_feats_1],
        )[:2]
        return torch.clamp(masks[0], -32.0, 32.0), iou[0]


def export_sam2_like_samexporter(source: Path, out: Path) -> Path:
    """The Sam2Model saved in `source` exported with samexporter's export_sam2.py names, axes and file
    naming (<model>.encoder.onnx, <model>.decoder.onnx, no bundle.json, no preprocessor_config.json)."""
    from transformers import Sam2Model

    from liftgs.labeler.stubs import export_onnx

    model = Sam2Model.from_pretrained(str(source), local_files_only=True).eval()
    out.mkdir(parents=True, exist_ok=True)
    image = torch.zeros(1, 3, 1024, 1024)
    encoder, decoder = _Sam2ExporterEncoder(model).eval(), _Sam2ExporterDecoder(model).eval()
    with torch.no_grad():
        feats = encoder(image)
        export_onnx(
            encoder,
            (image,),
            out / "sam2.1_hiera_tiny.encoder.onnx",
            input_names=["image"],
            output_names=["high_res_feats_0", "high_res_feats_1", "image_embed"],
        )
        prompt = (torch.full((1, 5, 2), 300.0), torch.ones(1, 5), torch.zeros(1, 1, 256, 256), torch.zeros(1))
        axes = {0: "num_labels", 1: "num_points"}
        export_onnx(
            decoder,
            (feats[2], feats[0], feats[1], *prompt),
            out / "sam2.1_hiera_tiny.decoder.onnx",
            input_names=[
                "image_embed",
                "high_res_feats_0",
                "high_res_feats_1",
                "point_coords",
                "point_labels",
                "mask_input",
                "has_mask_input",
            ],
            output_names=["masks", "iou_predictions"],
            dynamic_axes={
                "point_coords": axes,
                "point_labels": axes,
                "mask_input": {0: "num_labels"},
                "has_mask_input": {0: "num_labels"},
            },
        )
    return out


def clip_bpe_tokenizer(out: Path) -> None:
    """OpenAI CLIP's real BPE tokenizer (49,408 ids, from open_clip's packaged vocabulary) saved by
    transformers' CLIPTokenizer: tokenizer.json, tokenizer_config.json, special_tokens_map.json."""
    import importlib.util

    from liftgs.labeler.export.open_clip_checkpoint import BPE_FILE, bpe_tokenizer

    spec = importlib.util.find_spec("open_clip")
    if spec is None or not spec.submodule_search_locations:
        pytest.skip("open_clip is not installed (make setup installs it): its BPE vocabulary is the vocab")
    bpe_tokenizer(Path(spec.submodule_search_locations[0]) / BPE_FILE, out)


def _tower_size(width: int, layers: int) -> dict[str, int]:
    """The size settings both towers of a tiny CLIPModel / SiglipModel share."""
    return {
        "hidden_size": width,
        "intermediate_size": 2 * width,
        "num_hidden_layers": layers,
        "num_attention_heads": max(2, width // 64),
    }


def tiny_clip(
    out: Path, seed: int = 0, width: int = 32, layers: int = 2, image_size: int = 32, patch: int = 8
) -> Path:
    """A CLIPModel (2-layer 32-wide towers, 32x32 images in 8x8 patches, projection 24, 16 positions) with
    CLIP's own BPE tokenizer: padded with the end token, pooled at the first end token."""
    from transformers import CLIPConfig, CLIPModel

    torch.manual_seed(seed)
    out.mkdir(parents=True, exist_ok=True)
    clip_bpe_tokenizer(out)
    common = _tower_size(width, layers)
    config = CLIPConfig(
        text_config={
            **common,
            "vocab_size": 49408,
            "max_position_embeddings": 16,
            "eos_token_id": 49407,  # <|endoftext|>
            "bos_token_id": 49406,  # <|startoftext|>
            "pad_token_id": 1,  # what CLIP's config.json says; its tokenizer pads with <|endoftext|>
        },
        vision_config={**common, "image_size": image_size, "patch_size": patch},
        projection_dim=24,
    )
    model = CLIPModel(config).eval()
    model.save_pretrained(str(out))
    return out


SENTENCEPIECE_CORPUS = [
    "a photo of a red chair",
    "the blue sofa near the window",
    "a wooden table by the wall",
    "the lamp on the desk",
    "a green ball under the bed",
]


def sentencepiece_siglip_tokenizer(out: Path, vocab_size: int = 32) -> None:
    """SigLIP's real tokenizer kind, trained here: a SentencePiece Unigram model (spiece.model; pad 0,
    </s> 1, <unk> 2) saved by transformers' SiglipTokenizer (tokenizer_config.json names the class), and
    the tokenizer.json a conversion of it gives (transformers' SpmConverter: a Unigram model whose vocab is
    a list, no post-processor, no lower-casing), as hub folders and ONNX exports carry it."""
    import sentencepiece as spm
    from transformers import SiglipTokenizer
    from transformers.convert_slow_tokenizer import SpmConverter

    out.mkdir(parents=True, exist_ok=True)
    corpus = out / "corpus.txt"
    corpus.write_text("\n".join(SENTENCEPIECE_CORPUS * 40))
    spm.SentencePieceTrainer.train(
        input=str(corpus),
        model_prefix=str(out / "spiece"),
        vocab_size=vocab_size,
        model_type="unigram",
        pad_id=0,
        eos_id=1,
        unk_id=2,
        bos_id=-1,
        pad_piece="<pad>",
        eos_piece="</s>",
        unk_piece="<unk>",
        minloglevel=2,
    )
    corpus.unlink()
    (out / "spiece.vocab").unlink()
    tokenizer = SiglipTokenizer(vocab_file=str(out / "spiece.model"), model_max_length=16)
    tokenizer.save_pretrained(str(out))
    SpmConverter(tokenizer).converted().save(str(out / "tokenizer.json"))


def tiny_siglip(
    out: Path, seed: int = 0, width: int = 32, layers: int = 2, image_size: int = 32, patch: int = 8
) -> Path:
    """A SiglipModel (2-layer 32-wide towers, 32x32 images in 8x8 patches, 16 positions) with SigLIP's own
    tokenizer kind (sentencepiece_siglip_tokenizer): the end token only, every text padded to the full
    length with </s>."""
    from transformers import SiglipConfig, SiglipModel

    torch.manual_seed(seed)
    out.mkdir(parents=True, exist_ok=True)
    sentencepiece_siglip_tokenizer(out)
    common = _tower_size(width, layers)
    config = SiglipConfig(
        text_config={**common, "vocab_size": 32, "max_position_embeddings": 16, "projection_size": width},
        vision_config={**common, "image_size": image_size, "patch_size": patch},
    )
    model = SiglipModel(config).eval()
    model.save_pretrained(str(out))
    return out


def rename_tensors(path: Path, renames: dict[str, str]) -> None:
    """Rename graph inputs / outputs (and every node's use of them) of the ONNX file at `path` in place:
    an export whose tensors are named its own way."""
    import onnx

    model = onnx.load(str(path))
    for tensor in [*model.graph.input, *model.graph.output]:
        tensor.name = renames.get(tensor.name, tensor.name)
    for node in model.graph.node:
        node.input[:] = [renames.get(n, n) for n in node.input]
        node.output[:] = [renames.get(n, n) for n in node.output]
    onnx.save(model, str(path))


def accepted_line(message: str, bundle_json: Path) -> str:
    """The bundle.json a refusal says would be accepted ("write <bundle_json>: {...}")."""
    marker = f"write {bundle_json}: "
    assert marker in message, message
    return message.split(marker, 1)[1].splitlines()[0]


class JointClip(torch.nn.Module):
    """optimum's one-file CLIP export: input_ids, pixel_values, attention_mask -> logits_per_image,
    logits_per_text, text_embeds, image_embeds (normalised, as CLIPModel.forward returns them)."""

    def __init__(self, model: torch.nn.Module):
        super().__init__()
        self.model = model

    def forward(self, input_ids, pixel_values, attention_mask):
        out = self.model(input_ids=input_ids, pixel_values=pixel_values, attention_mask=attention_mask)
        return out.logits_per_image, out.logits_per_text, out.text_embeds, out.image_embeds


def export_joint_clip(model: torch.nn.Module, path: Path, context: int, image_size: int) -> None:
    """The CLIPModel as optimum writes it: one model.onnx with both towers (dynamic text and image
    batches)."""
    from liftgs.labeler.stubs import export_onnx

    ids = torch.ones(2, context, dtype=torch.int64)
    export_onnx(
        JointClip(model).eval(),
        (ids, torch.zeros(1, 3, image_size, image_size), torch.ones_like(ids)),
        path,
        input_names=["input_ids", "pixel_values", "attention_mask"],
        output_names=["logits_per_image", "logits_per_text", "text_embeds", "image_embeds"],
        dynamic_axes={"input_ids": {0: "t"}, "attention_mask": {0: "t"}, "pixel_values": {0: "b"}},
    )
