"""SAM 2's own torch model, run in the interop virtualenv (which has the `sam2` package) for
tests/test_interop.py: `checkpoint OUT.pt` writes a random-weight SAM 2 Hiera-T checkpoint in the
released checkpoints' form ({"model": state_dict}, built from samexporter's bundled config, seeded);
`predict CKPT PIXELS.npy POINTS.npy OUT.npz` runs SAM2ImagePredictor's image and point-prompt path
(forward_image, the backbone features with no_mem_embed, prompt encoder, mask decoder with the high-res
features, three masks) on preprocessed pixels [1,3,1024,1024] and points [P,2] in that frame, one point
per prompt. (SAM2ImagePredictor itself imports torchvision for its transforms, which has no build for
this torch; its steps after the transforms are these.)"""

from __future__ import annotations

import os
import sys

import numpy as np
import torch

CONFIG = "sam2_hiera_t.yaml"  # samexporter's name for it: sam2_hiera_tiny


def build(checkpoint: str | None):
    import samexporter
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from sam2.build_sam import build_sam2

    GlobalHydra.instance().clear()
    with initialize_config_dir(
        config_dir=os.path.join(os.path.dirname(samexporter.__file__), "sam2_configs")
    ):
        return build_sam2(CONFIG, checkpoint, device="cpu")


def predict(model, pixels: torch.Tensor, points: torch.Tensor) -> dict[str, np.ndarray]:
    backbone = model.forward_image(pixels)
    _, feats, _, _ = model._prepare_backbone_features(backbone)
    if model.directly_add_no_mem_embed:
        feats[-1] = feats[-1] + model.no_mem_embed
    sizes = [(256, 256), (128, 128), (64, 64)]
    maps = [f.permute(1, 2, 0).view(1, -1, *s) for f, s in zip(feats[::-1], sizes[::-1], strict=True)][::-1]
    embed, high_res = maps[-1], maps[:-1]
    labels = torch.ones(len(points), 1, dtype=torch.int32)
    sparse, dense = model.sam_prompt_encoder(points=(points[:, None, :], labels), boxes=None, masks=None)
    low, iou, _, _ = model.sam_mask_decoder(
        image_embeddings=embed,
        image_pe=model.sam_prompt_encoder.get_dense_pe(),
        sparse_prompt_embeddings=sparse,
        dense_prompt_embeddings=dense,
        multimask_output=True,
        repeat_image=True,
        high_res_features=high_res,
    )
    return {"image_embed": embed.numpy(), "low_res_masks": low.numpy(), "iou": iou.numpy()}


if __name__ == "__main__":
    torch.manual_seed(0)
    if sys.argv[1] == "checkpoint":
        torch.save({"model": build(None).state_dict()}, sys.argv[2])
    else:
        model = build(sys.argv[2]).eval()
        pixels, points = (torch.from_numpy(np.load(p)).float() for p in sys.argv[3:5])
        with torch.no_grad():
            np.savez(sys.argv[5], **predict(model, pixels, points))
