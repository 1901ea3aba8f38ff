"""`liftgs-export sam --checkpoint` (#18): segment-anything checkpoints to a bundle in segment-anything's own
layout. The model is segment_anything's own classes (a tiny random ViT of the released architecture, 1024 px
input, the released prompt encoder and mask decoder); references: segment_anything's builders for the
released sizes, and its predictor path (image_encoder, prompt_encoder, mask_decoder) for the masks.

segment_anything imports torchvision when it is imported (its predictor's resize, its AMG's NMS). Where
torchvision does not import (this machine's CPU torch has no matching build), the `segment_anything` fixture
stands in for those four functions, which neither the export nor these tests call.

MobileSAM (mobile_sam.pt): its package's own classes (a tiny random TinyViT at 1024 px with SAM's prompt
encoder and mask decoder); reference: its predictor path, as for SAM. mobile_sam imports the same torchvision
functions and three helpers of timm (which imports torchvision too); the `mobile_sam` fixture stands in for
them while it imports: timm's DropPath (built only with a drop-path rate above 0, never here), to_2tuple
and trunc_normal_ (as timm defines them: a pair, torch's truncated normal init), register_model (a
decorator that registers nothing)."""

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

from liftgs.labeler.bundles import SamBundle
from liftgs.labeler.cli import main as label_main
from liftgs.labeler.export.cli import main as export_main
from liftgs.labeler.export.common import ExportError
from liftgs.labeler.export.sam_checkpoint import (
    export_sam_checkpoint,
    sam_architecture,
    tinyvit_architecture,
)
from liftgs.labeler.synth.scan import SynthOptions, write_synthetic_scan
from liftgs.schemas.store import Store


def _stand_in(*_args, **_kwargs):
    raise NotImplementedError("torchvision stand-in (tests/test_sam_checkpoint.py): not for use")


# the torchvision functions segment_anything and mobile_sam import (their predictor's resize, their AMG's NMS)
TORCHVISION_STAND_INS = {
    "torchvision": {},
    "torchvision.ops": {},
    "torchvision.ops.boxes": {"batched_nms": _stand_in, "box_area": _stand_in},
    "torchvision.transforms": {},
    "torchvision.transforms.functional": {"resize": _stand_in, "to_pil_image": _stand_in},
}


def stand_in_modules(patch: pytest.MonkeyPatch, modules: dict[str, dict]) -> None:
    """Put a module with these attributes in sys.modules under each name, for as long as `patch` lasts."""
    for name, attrs in modules.items():
        module = types.ModuleType(name)
        for attr, value in attrs.items():
            setattr(module, attr, value)
        patch.setitem(sys.modules, name, module)


@pytest.fixture(scope="module")
def segment_anything():
    """The segment_anything package, importable (see the module docstring)."""
    if importlib.util.find_spec("segment_anything") is None:  # not imported: it would import torchvision
        pytest.skip("segment-anything is not installed (it is in the dev extra)")
    with pytest.MonkeyPatch.context() as patch:
        try:
            importlib.import_module("torchvision")
        except ImportError:
            stand_in_modules(patch, TORCHVISION_STAND_INS)
            for name in [m for m in sys.modules if m.startswith("segment_anything")]:
                patch.delitem(sys.modules, name)  # imported half-way before: import again
        yield importlib.import_module("segment_anything")


class _DropPath(torch.nn.Module):
    def __init__(self, *_args, **_kwargs):
        raise NotImplementedError("timm stand-in (tests/test_sam_checkpoint.py): not for use")


@pytest.fixture(scope="module")
def mobile_sam():
    """The mobile_sam package, importable (see the module docstring)."""
    if importlib.util.find_spec("mobile_sam") is None:  # not imported: it would import timm and torchvision
        pytest.skip("mobile_sam is not installed (make setup installs it without its dependencies)")
    stand_in = False
    with pytest.MonkeyPatch.context() as patch:  # the stand-ins live only while mobile_sam imports
        try:
            importlib.import_module("timm")
            importlib.import_module("torchvision")
        except ImportError:
            stand_in = True
            stand_in_modules(patch, TORCHVISION_STAND_INS)
            stand_in_modules(
                patch,
                {
                    "timm": {},
                    "timm.models": {},
                    "timm.models.layers": {
                        "DropPath": _DropPath,
                        "to_2tuple": lambda x: tuple(x) if isinstance(x, tuple | list) else (x, x),
                        "trunc_normal_": torch.nn.init.trunc_normal_,
                    },
                    "timm.models.registry": {"register_model": lambda fn: fn},
                },
            )
        package = importlib.import_module("mobile_sam")
        importlib.import_module("mobile_sam.utils.onnx")  # the decoder export's, imported here too
    yield package
    if stand_in:  # imported through the stand-ins: not for other tests
        for name in [m for m in sys.modules if m == "mobile_sam" or m.startswith("mobile_sam.")]:
            del sys.modules[name]


def released_prompt_parts(modeling, decoder_mlp: int) -> dict:
    """SAM's prompt encoder and mask decoder as the released models build them (segment_anything's and
    mobile_sam's modeling modules have the same classes), with a mask-decoder MLP `decoder_mlp` wide."""
    return {
        "prompt_encoder": modeling.PromptEncoder(
            embed_dim=256, image_embedding_size=(64, 64), input_image_size=(1024, 1024), mask_in_chans=16
        ),
        "mask_decoder": modeling.MaskDecoder(
            num_multimask_outputs=3,
            transformer=modeling.TwoWayTransformer(
                depth=2, embedding_dim=256, mlp_dim=decoder_mlp, num_heads=8
            ),
            transformer_dim=256,
            iou_head_depth=3,
            iou_head_hidden_dim=256,
        ),
    }


def tiny_mobile_sam(mobile_sam, seed: int = 0) -> torch.nn.Module:
    """A random MobileSAM of mobile_sam's classes: TinyViT stages 8/16/24/320 wide (the last must be one of
    TinyViT's stride-1 widths to reach the 64 x 64 grid), 1-2 blocks each, 1024 px, a mask decoder with a
    64-wide MLP (released: 2048; read from the weights); position biases and batch norm statistics
    randomised (zero / identity at init)."""
    from mobile_sam import modeling

    torch.manual_seed(seed)
    sam = modeling.Sam(
        image_encoder=modeling.TinyViT(
            img_size=1024,
            num_classes=10,
            embed_dims=[8, 16, 24, 320],
            depths=[1, 1, 2, 1],
            num_heads=[1, 2, 3, 4],
            window_sizes=[7, 7, 14, 7],
            mlp_ratio=2.0,
            drop_path_rate=0.0,
            mbconv_expand_ratio=2.0,
            local_conv_size=3,
        ),
        **released_prompt_parts(modeling, decoder_mlp=64),
    )
    with torch.no_grad():
        for name, p in sam.named_parameters():
            if "attention_biases" in name:
                p.normal_(0, 0.5)
        for m in sam.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.normal_(0, 0.1)
                m.running_var.uniform_(0.5, 1.5)
    return sam


def tiny_mobile_sam_checkpoint(mobile_sam, path: Path, seed: int = 0) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(tiny_mobile_sam(mobile_sam, seed).state_dict(), path)
    return path


def tiny_sam_checkpoint(segment_anything, path: Path, seed: int = 0) -> Path:
    """A random ViT SAM of segment_anything's classes: width 32, 2 blocks (block 1 global), 1024 px."""
    from functools import partial

    from segment_anything import modeling

    torch.manual_seed(seed)
    sam = modeling.Sam(
        image_encoder=modeling.ImageEncoderViT(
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
        **released_prompt_parts(modeling, decoder_mlp=2048),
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
    with pytest.raises(ExportError, match=r"mobile_sam\.pt: image_encoder.layers.\* but not MobileSAM's"):
        export_sam_checkpoint(tinyvit, tmp_path / "b")
    neither = tmp_path / "other.pt"
    torch.save({"encoder.weight": torch.zeros(3, 3)}, neither)
    with pytest.raises(ExportError, match=r"other\.pt: no image_encoder.patch_embed.proj.weight"):
        export_sam_checkpoint(neither, tmp_path / "c")
    assert not any((tmp_path / n).exists() for n in "abc")


def test_liftgs_export_mobile_sam_matches_its_predictor_path(mobile_sam, tmp_path):
    """MobileSAM's checkpoint layout through the same command: its TinyViT read from the weights, the
    labeler's bundle against mobile_sam's own modules (the printed parity), and independently of that
    report, the bundle's low-res masks against mobile_sam's SamPredictor-equivalent path on another image."""
    reference = tiny_mobile_sam(mobile_sam)
    checkpoint = tmp_path / "mobile_sam.pt"
    torch.save(reference.state_dict(), checkpoint)
    reference.eval()  # after its weights are final: TinyViT caches its position biases in eval mode
    result = CliRunner().invoke(
        export_main, ["sam", "--checkpoint", str(checkpoint), "--out", str(tmp_path / "b")]
    )
    assert result.exit_code == 0, result.output
    assert (
        "mobile_sam.pt: MobileSAM's TinyViT, stage widths [8, 16, 24, 320], blocks [1, 1, 2, 1], heads "
        "[2, 3, 4], windows [7, 14, 7], 1024 px input" in result.output
    )
    diffs = [
        float(line.rsplit("= ", 1)[1]) for line in result.output.splitlines() if "max |onnx - torch|" in line
    ]
    assert len(diffs) == 3 and max(diffs) < 1e-3
    bundle = SamBundle(tmp_path / "b")
    assert bundle.spec.layout == "segment-anything" and bundle.batched
    assert "MobileSAM" in json.loads((tmp_path / "b" / "bundle.json").read_text())["note"]

    rgb = np.random.default_rng(3).integers(0, 255, (90, 120, 3), dtype=np.uint8)
    encoded = bundle.encode(rgb)
    pixels, (nh, nw) = bundle.pixels(rgb)
    points = np.array([[20.0, 30.0], [100.0, 70.0]], np.float32)
    with torch.no_grad():
        embeddings = reference.image_encoder(torch.from_numpy(pixels))
        coords = torch.from_numpy(points * np.array([nw / 120, nh / 90], np.float32))[:, None, :]
        sparse, dense = reference.prompt_encoder(points=(coords, torch.ones(2, 1)), boxes=None, masks=None)
        masks, _ = reference.mask_decoder(
            image_embeddings=embeddings,
            image_pe=reference.prompt_encoder.get_dense_pe(),
            sparse_prompt_embeddings=sparse,
            dense_prompt_embeddings=dense,
            multimask_output=True,
        )
    low, _ = bundle.decode_points(encoded, points)
    np.testing.assert_allclose(encoded.embeddings, embeddings.numpy(), atol=1e-3)
    np.testing.assert_allclose(low[:, 1:], masks.numpy(), atol=1e-3)


def test_the_released_mobile_sam_is_read_from_its_weights(mobile_sam):
    state = mobile_sam.sam_model_registry["vit_t"]().state_dict()
    arch = tinyvit_architecture(state, Path("mobile_sam.pt"))
    assert arch.embed_dims == (64, 128, 160, 320) and arch.depths == (2, 2, 6, 2)
    assert arch.num_heads[1:] == (4, 5, 10) and arch.window_sizes[1:] == (7, 14, 7)
    assert (arch.mlp_ratio, arch.mbconv_expand_ratio, arch.local_conv_size) == (4.0, 4.0, 3)
    assert (arch.num_classes, arch.decoder_mlp_dim, arch.image_size) == (1000, 2048, 1024)


def test_without_mobile_sam_the_error_names_the_package(mobile_sam, tmp_path, monkeypatch):
    checkpoint = tiny_mobile_sam_checkpoint(mobile_sam, tmp_path / "mobile_sam.pt")
    monkeypatch.setitem(sys.modules, "mobile_sam", None)  # import fails as if not installed
    result = CliRunner().invoke(
        export_main, ["sam", "--checkpoint", str(checkpoint), "--out", str(tmp_path / "o")]
    )
    assert result.exit_code != 0 and "needs the Python package 'mobile_sam'" in result.output
    assert "github.com/ChaoningZhang/MobileSAM" in result.output and not (tmp_path / "o").exists()


def test_without_segment_anything_the_error_names_the_package(exported, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "segment_anything", None)  # import fails as if not installed
    checkpoint = next(exported[0].parent.glob("*.pth"))
    result = CliRunner().invoke(
        export_main, ["sam", "--checkpoint", str(checkpoint), "--out", str(tmp_path / "o")]
    )
    assert result.exit_code != 0 and "needs the Python package 'segment_anything'" in result.output
    both = CliRunner().invoke(export_main, ["sam", "--out", str(tmp_path / "o")])
    assert both.exit_code != 0 and "give one of --hf DIR or --checkpoint FILE" in both.output
