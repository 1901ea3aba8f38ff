"""`liftgs-export sam --checkpoint` (#18): segment-anything checkpoints to a bundle in segment-anything's own
layout. The model is segment_anything's own classes (a tiny random ViT of the released architecture, 1024 px
input, the released prompt encoder and mask decoder); references: segment_anything's builders for the
released sizes, and its predictor path (image_encoder, prompt_encoder, mask_decoder) for the masks.

segment_anything imports torchvision when it is imported (its predictor's resize, its AMG's NMS). Where
torchvision does not import (this machine's CPU torch has no matching build), the `segment_anything` fixture
stands in for those four functions, which neither the export nor these tests call."""

from __future__ import annotations

import importlib
import importlib.util
import json
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from labeler.bundles import SamBundle
from labeler.cli import main as label_main
from labeler.export.cli import main as export_main
from labeler.export.common import ExportError
from labeler.export.sam_checkpoint import export_sam_checkpoint, sam_architecture
from labeler.synth.scan import SynthOptions, write_synthetic_scan
from schemas.store import Store


def _stand_in(*_args, **_kwargs):
    raise NotImplementedError("torchvision stand-in (tests/test_sam_checkpoint.py): not for use")


@pytest.fixture(scope="module")
def segment_anything():
    """The segment_anything package, importable (see the module docstring)."""
    if importlib.util.find_spec("segment_anything") is None:  # not imported: it would import torchvision
        pytest.skip("segment-anything is not installed (it is in the dev extra)")
    with pytest.MonkeyPatch.context() as patch:
        try:
            importlib.import_module("torchvision")
        except ImportError:
            for name, attrs in {
                "torchvision": {},
                "torchvision.ops": {},
                "torchvision.ops.boxes": {"batched_nms": _stand_in, "box_area": _stand_in},
                "torchvision.transforms": {},
                "torchvision.transforms.functional": {"resize": _stand_in, "to_pil_image": _stand_in},
            }.items():
                module = types.ModuleType(name)
                for attr, value in attrs.items():
                    setattr(module, attr, value)
                patch.setitem(sys.modules, name, module)
            for name in [m for m in sys.modules if m.startswith("segment_anything")]:
                patch.delitem(sys.modules, name)  # imported half-way before: import again
        yield importlib.import_module("segment_anything")


def tiny_sam_checkpoint(segment_anything, path: Path, seed: int = 0) -> Path:
    """A random ViT SAM of segment_anything's classes: width 32, 2 blocks (block 1 global), 1024 px."""
    from functools import partial

    from segment_anything.modeling import ImageEncoderViT, MaskDecoder, PromptEncoder, Sam, TwoWayTransformer

    torch.manual_seed(seed)
    sam = Sam(
        image_encoder=ImageEncoderViT(
            img_size=1024,
            patch_size=16,
            embed_dim=32,
            depth=2,
            num_heads=2,
            mlp_ratio=4,
            out_chans=256,
            qkv_bias=True,
            norm_layer=partial(torch.nn.LayerNorm, eps=1e-6),
            use_rel_pos=True,
            window_size=14,
            global_attn_indexes=(1,),
        ),
        prompt_encoder=PromptEncoder(
            embed_dim=256, image_embedding_size=(64, 64), input_image_size=(1024, 1024), mask_in_chans=16
        ),
        mask_decoder=MaskDecoder(
            num_multimask_outputs=3,
            transformer=TwoWayTransformer(depth=2, embedding_dim=256, mlp_dim=2048, num_heads=8),
            transformer_dim=256,
            iou_head_depth=3,
            iou_head_hidden_dim=256,
        ),
    )
    with torch.no_grad():
        for name, p in sam.named_parameters():
            if "rel_pos" in name:
                p.normal_(0, 0.5)  # zero at init: make the relative positions matter
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(sam.state_dict(), path)
    return path


@pytest.fixture(scope="module")
def exported(segment_anything, tmp_path_factory) -> tuple[Path, str]:
    root = tmp_path_factory.mktemp("sam-checkpoint")
    checkpoint = tiny_sam_checkpoint(segment_anything, root / "sam_vit_tiny.pth")
    result = CliRunner().invoke(
        export_main, ["sam", "--checkpoint", str(checkpoint), "--out", str(root / "b")]
    )
    assert result.exit_code == 0, result.output
    return root / "b", result.output


def test_liftgs_export_sam_checkpoint_matches_segment_anythings_predictor_path(exported):
    bundle_dir, output = exported
    assert "ViT width 32, 2 blocks, 2 heads, global attention in blocks [1], 1024 px input" in output
    diffs = [float(line.rsplit("= ", 1)[1]) for line in output.splitlines() if "max |onnx - torch|" in line]
    assert len(diffs) == 3 and max(diffs) < 1e-3
    assert "low_res_masks" in output and "over tolerance" not in output
    bundle = SamBundle(bundle_dir)
    assert bundle.spec.layout == "segment-anything" and bundle.spec.encoder_convention == "nchw"
    assert bundle.batched  # the prompt axis is dynamic: a frame's prompts in one call
    assert json.loads((bundle_dir / "bundle.json").read_text())["note"].startswith("liftgs-export sam")


def test_one_call_for_many_prompts_equals_one_call_per_prompt(exported):
    bundle = SamBundle(exported[0])
    rgb = np.random.default_rng(1).integers(0, 255, (60, 80, 3), dtype=np.uint8)
    image = bundle.encode(rgb)
    points = np.array([[10.0, 12.0], [40.0, 30.0], [70.0, 50.0]], np.float32)
    low, iou = bundle.decode_points(image, points)
    assert low.shape == (3, 4, 256, 256)
    bundle.batched = False
    low_1, iou_1 = bundle.decode_points(image, points)
    np.testing.assert_allclose(low, low_1, atol=1e-4)
    np.testing.assert_allclose(iou, iou_1, atol=1e-5)


@pytest.mark.parametrize(
    "size, width, depth, heads, global_blocks",
    [
        ("vit_b", 768, 12, 12, (2, 5, 8, 11)),
        ("vit_l", 1024, 24, 16, (5, 11, 17, 23)),
        ("vit_h", 1280, 32, 16, (7, 15, 23, 31)),
    ],
)
def test_the_released_sizes_are_read_from_their_weights(
    segment_anything, size, width, depth, heads, global_blocks
):
    with torch.device("meta"):  # shapes only: no memory for the weights
        state = segment_anything.sam_model_registry[size]().state_dict()
    arch = sam_architecture(state, Path(f"sam_{size}.pth"))
    assert (arch.embed_dim, arch.depth, arch.num_heads, arch.global_attn_indexes) == (
        width,
        depth,
        heads,
        global_blocks,
    )
    assert (arch.window_size, arch.image_size, arch.patch_size, arch.mlp_ratio) == (14, 1024, 16, 4.0)
    assert arch.decoder_mlp_dim == 2048


def test_the_exported_bundle_labels_a_scan(exported, tmp_path, stub_bundles):
    scan = write_synthetic_scan(
        tmp_path / "scans" / "room",
        4,
        SynthOptions(frames=2, width=96, height=72, depth_width=96, depth_height=72, objects=3),
    )
    out = tmp_path / "s.zarr"
    settings = ["amg.points_per_side=6", "amg.pred_iou_thresh=0", "amg.stability_score_thresh=0"]
    settings += ["min_segment_pixels=1"]  # random weights: every filter open, so that segments exist
    args = [str(scan), "--sam", str(exported[0]), "--clip", str(stub_bundles["clip"]), "--out", str(out)]
    result = CliRunner().invoke(label_main, [*args, *[f for s in settings for f in ("--set", s)]])
    assert result.exit_code == 0, result.output
    scene = Store.open(out).scene("room")
    assert scene.num_frames == 2 and scene.array("labels", "segments/features").shape[0] > 0


class Payload:
    """Unpickling this needs code: what weights-only loading refuses."""


def test_checkpoints_that_are_not_plain_sam_weights_are_refused_by_name(segment_anything, tmp_path):
    pickled = tmp_path / "code.pth"
    torch.save({"model": Payload()}, pickled)
    with pytest.raises(ExportError, match=r"code\.pth: not loadable as weights .*weights_only=True"):
        export_sam_checkpoint(pickled, tmp_path / "a")
    tinyvit = tmp_path / "mobile_sam.pt"
    torch.save({"image_encoder.layers.0.blocks.0.attn.qkv.weight": torch.zeros(3, 3)}, tinyvit)
    with pytest.raises(ExportError, match=r"mobile_sam\.pt: a TinyViT image encoder \(MobileSAM\)"):
        export_sam_checkpoint(tinyvit, tmp_path / "b")
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_without_segment_anything_the_error_names_the_package(exported, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "segment_anything", None)  # import fails as if not installed
    checkpoint = next(exported[0].parent.glob("*.pth"))
    result = CliRunner().invoke(
        export_main, ["sam", "--checkpoint", str(checkpoint), "--out", str(tmp_path / "o")]
    )
    assert result.exit_code != 0 and "needs the Python package 'segment_anything'" in result.output
    both = CliRunner().invoke(export_main, ["sam", "--out", str(tmp_path / "o")])
    assert both.exit_code != 0 and "give one of --hf DIR or --checkpoint FILE" in both.output
