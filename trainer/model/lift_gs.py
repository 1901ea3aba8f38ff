"""LIFT-GS: (P, Q) -> (G, M, C). Point clouds in, one Gaussian per point, masks over those Gaussians and
their correspondence to the query tokens out (paper eq. 2)."""

from __future__ import annotations

from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field

import torch
from torch import nn

from liftgs.trainer.model.decoder import SMALL_DECODER, DecoderConfig, GroundingDecoder, Prediction
from liftgs.trainer.model.encoder import SMALL_ENCODER, EncoderConfig, SpUNet, voxelize_points
from liftgs.trainer.model.gaussians import GaussianHead, Gaussians


@dataclass(frozen=True)
class ModelConfig:
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    feature_dim: int = 768  # rendered feature channels for the feature loss (the CLIP dimension)


def small_config(text_dim: int = 64) -> ModelConfig:
    """A configuration that trains on a CPU in tests and the demo."""
    decoder = DecoderConfig(**{**SMALL_DECODER.__dict__, "text_dim": text_dim})
    return ModelConfig(encoder=SMALL_ENCODER, decoder=decoder, feature_dim=text_dim)


@dataclass
class SampleOutput:
    """Per point cloud: gaussians (one per input point) and the decoder's predictions, layer by layer."""

    gaussians: Gaussians
    predictions: list[Prediction]

    def float(self) -> SampleOutput:
        """Every tensor in float32 (outputs of a mixed-precision forward, before the losses)."""
        g = self.gaussians
        gaussians = Gaussians(
            *(t.float() for t in (g.means, g.quats, g.scales, g.opacities, g.rgb, g.features))
        )
        return SampleOutput(
            gaussians,
            [Prediction(p.masks.float(), p.correspondence.float(), p.text_slots) for p in self.predictions],
        )


class LiftGS(nn.Module):
    def __init__(self, config: ModelConfig = ModelConfig()):
        super().__init__()
        self.config = config
        self.encoder = SpUNet(config.encoder)
        self.gaussian_head = GaussianHead(config.encoder.out_channels, config.feature_dim)
        self.decoder = GroundingDecoder(config.encoder.out_channels, config.decoder)

    def encode(
        self, xyz: torch.Tensor, rgb: torch.Tensor, offsets: torch.Tensor
    ) -> list[tuple[Gaussians, torch.Tensor]]:
        """xyz [P,3], rgb [P,3] (uint8 or 0-1), offsets [B+1] cumulative point counts of the B clouds ->
        per cloud its Gaussians (one per point) and per-point features [P_b, C] for the decoder. Queries
        do not enter: a scene is encoded once and any number of queries decoded against it."""
        counts = offsets[1:] - offsets[:-1]
        batch = torch.repeat_interleave(torch.arange(len(counts), device=xyz.device), counts.to(xyz.device))
        sites, point_to_site = voxelize_points(xyz, rgb, batch, self.config.encoder.voxel)
        features = self.encoder(sites).features[point_to_site]  # [P, C]: every point gets its voxel's
        out = []
        for b in range(len(counts)):
            lo, hi = int(offsets[b]), int(offsets[b + 1])
            out.append((self.gaussian_head(xyz[lo:hi].float(), features[lo:hi]), features[lo:hi]))
        return out

    def forward(
        self, xyz: torch.Tensor, rgb: torch.Tensor, offsets: torch.Tensor, texts: list[torch.Tensor]
    ) -> list[SampleOutput]:
        """xyz [P,3], rgb [P,3] (uint8 or 0-1), offsets [B+1] cumulative point counts of the B clouds,
        texts: B tensors [T_b, text_dim] of query token embeddings -> B SampleOutputs."""
        encoded = self.encode(xyz, rgb, offsets)
        return [
            SampleOutput(gaussians, self.decoder(features, text))
            for (gaussians, features), text in zip(encoded, texts, strict=True)
        ]


def mixed_precision(device: torch.device, enabled: bool) -> AbstractContextManager:
    """bf16 autocast for the model's forward pass on CUDA when enabled; nothing otherwise (CPU runs stay
    float32 and deterministic)."""
    return (
        torch.autocast("cuda", dtype=torch.bfloat16) if enabled and device.type == "cuda" else nullcontext()
    )
