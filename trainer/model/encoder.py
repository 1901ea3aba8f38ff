"""Sparse-conv UNet encoder over 5 cm voxels (Pointcept SpUNet-v1m1 layout: stem, strided down stages,
inverse-conv up stages with skip concatenation), input xyz + rgb, one feature vector per input point."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from liftgs.schemas.voxel import FUSION_VOXEL
from liftgs.trainer.sparse import BatchNormReLU, SparseConv3d, SparseInverseConv3d, SparseTensor, SubMConv3d
from liftgs.trainer.sparse.tensor import unique_coords


@dataclass(frozen=True)
class EncoderConfig:
    in_channels: int = 6  # rgb in [-0.5, 0.5] and xyz relative to the chunk centre
    stem: int = 32
    down: tuple[int, ...] = (64, 128, 256, 256)
    up: tuple[int, ...] = (256, 128, 96, 96)
    out_channels: int = 96
    voxel: float = FUSION_VOXEL  # the store's fusion voxel size; build_model sets it from the store


SMALL_ENCODER = EncoderConfig(stem=16, down=(32, 48, 64), up=(64, 48, 32), out_channels=32)


class _Block(nn.Module):
    """Residual pair of submanifold convs."""

    def __init__(self, c: int):
        super().__init__()
        self.conv1, self.norm1 = SubMConv3d(c, c, 3), BatchNormReLU(c)
        self.conv2, self.norm2 = SubMConv3d(c, c, 3), nn.BatchNorm1d(c)

    def forward(self, x: SparseTensor) -> SparseTensor:
        h = self.norm1(self.conv1(x))
        h = self.conv2(h)
        return x.replace(torch.relu(self.norm2(h.features) + x.features) if len(x.features) else h.features)


class SpUNet(nn.Module):
    def __init__(self, config: EncoderConfig = EncoderConfig()):
        super().__init__()
        if len(config.down) != len(config.up):
            raise ValueError("down and up stages must pair")
        self.config = config
        self.stem = nn.ModuleList(
            [SubMConv3d(config.in_channels, config.stem, 5), BatchNormReLU(config.stem)]
        )
        chans = [config.stem, *config.down]
        self.downs = nn.ModuleList(
            nn.ModuleList(
                [SparseConv3d(chans[i], chans[i + 1]), BatchNormReLU(chans[i + 1]), _Block(chans[i + 1])]
            )
            for i in range(len(config.down))
        )
        self.ups = nn.ModuleList()
        prev = chans[-1]
        for i, c in enumerate(config.up):
            skip = chans[len(config.down) - 1 - i]
            self.ups.append(
                nn.ModuleList(
                    [
                        SparseInverseConv3d(prev, c),
                        BatchNormReLU(c),
                        SubMConv3d(c + skip, c, 3),
                        BatchNormReLU(c),
                    ]
                )
            )
            prev = c
        self.head = nn.Linear(prev, config.out_channels)

    def forward(self, x: SparseTensor) -> SparseTensor:
        """x: features [N, in_channels] on stride-1 sites -> features [N, out_channels] on the same sites."""
        h = self.stem[1](self.stem[0](x))
        skips = [h]
        for conv, norm, block in self.downs:
            h = block(norm(conv(h)))
            skips.append(h)
        skips.pop()
        for inverse, norm, fuse, norm2 in self.ups:
            h = norm(inverse(h))
            skip = skips.pop()
            h = norm2(fuse(skip.replace(torch.cat([h.features, skip.features], dim=1))))
        return h.replace(self.head(h.features))


def voxelize_points(
    xyz: torch.Tensor, rgb: torch.Tensor, batch: torch.Tensor, voxel: float
) -> tuple[SparseTensor, torch.Tensor]:
    """Points -> one site per occupied voxel (features averaged), and the site of every point.

    xyz [P,3] metres, rgb [P,3] uint8 or 0-1 float, batch [P] int64 -> (SparseTensor with features
    [rgb - 0.5, xyz - per-cloud centre], point_to_site [P] int64)."""
    rgb = rgb.float() / 255.0 if rgb.dtype == torch.uint8 else rgb.float()
    centres = torch.zeros(int(batch.max()) + 1 if len(batch) else 1, 3, dtype=xyz.dtype, device=xyz.device)
    counts = torch.bincount(batch, minlength=len(centres)).clamp(min=1)[:, None].to(xyz.dtype)
    centres.index_add_(0, batch, xyz)
    centres = centres / counts
    feats = torch.cat([rgb - 0.5, (xyz - centres[batch]).float()], dim=1)
    cells = torch.cat([batch[:, None], torch.floor(xyz / voxel).long()], dim=1).cpu()
    sites, point_to_site = unique_coords(cells)
    pooled = torch.zeros(len(sites), feats.shape[1], dtype=feats.dtype, device=feats.device)
    pooled.index_add_(0, point_to_site.to(feats.device), feats)
    per_site = torch.bincount(point_to_site, minlength=len(sites)).clamp(min=1)[:, None].to(feats.device)
    return SparseTensor.from_coords(sites, pooled / per_site), point_to_site.to(feats.device)
