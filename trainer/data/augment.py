"""Training augmentations applied consistently to a sample's points and its cameras.

A similarity transform x' = s R x (R about the world's vertical axis, s a scale) moves the points and every
camera together: cam_to_world' = [[R Rc, s R tc], [0, 1]], intrinsics unchanged, so each point projects to
the same pixel as before and the target images, Semantics and masks stay valid. Colour jitter (brightness,
contrast, and a hue turn: a rotation of RGB about the grey axis) is applied to the point colours and the
target images alike, so the RGB loss still compares like with like; the pseudo-label features stay as the
labeler made them, so a shade drifting a little still means its colour.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from liftgs.trainer.data.batch import View


@dataclass(frozen=True)
class AugmentConfig:
    rotate: bool = True  # uniform rotation about the vertical axis
    up_axis: int = 2  # world vertical axis: 2 = z up (ScanNet, the synthetic rooms), 1 = y (camera-aligned)
    scale: tuple[float, float] = (0.9, 1.1)  # uniform scale range; (1, 1) = off
    brightness: float = 0.1  # colour offset drawn from [-b, b] (0-1 units)
    contrast: float = 0.1  # colour gain drawn from [1 - c, 1 + c] about the mean grey
    hue: float = (
        0.02  # hue turn drawn from [-h, h] turns (0.02: about 7 degrees; the palette's hues are 30 apart)
    )


def vertical_rotation(angle: float, up_axis: int) -> np.ndarray:
    """[3,3] float64 rotation by `angle` radians about world axis `up_axis` (0, 1 or 2)."""
    a, b = [i for i in range(3) if i != up_axis]
    R = np.eye(3)
    c, s = np.cos(angle), np.sin(angle)
    R[a, a], R[a, b], R[b, a], R[b, b] = c, -s, s, c
    return R


def similarity(config: AugmentConfig, rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """(R [3,3] float64, s): a random rotation about the vertical axis and a scale from the config."""
    angle = rng.uniform(0, 2 * np.pi) if config.rotate else 0.0
    return vertical_rotation(angle, config.up_axis), float(rng.uniform(*config.scale))


def transform_camera(cam_to_world: torch.Tensor, R: np.ndarray, s: float) -> torch.Tensor:
    """[4,4] camera-to-world after x' = s R x; still a rigid pose (OpenCV convention)."""
    pose = cam_to_world.double().numpy().copy()
    pose[:3, :3] = R @ pose[:3, :3]
    pose[:3, 3] = s * (R @ pose[:3, 3])
    return torch.from_numpy(pose).to(cam_to_world.dtype)


def hue_rotation(turns: float) -> np.ndarray:
    """[3,3] float64 rotation of RGB vectors by `turns` (1 = 360 degrees) about the grey axis (1,1,1):
    greys stay, hues turn."""
    return Rotation.from_rotvec(2 * np.pi * turns * np.ones(3) / np.sqrt(3.0)).as_matrix()


def jitter_colours(
    rgb: np.ndarray, images: list[torch.Tensor], config: AugmentConfig, rng: np.random.Generator
) -> tuple[np.ndarray, list[torch.Tensor]]:
    """One brightness / contrast / hue draw applied to the points' rgb [P,3] uint8 and the views' images
    [H,W,3] float 0-1; both clipped to their ranges."""
    offset = rng.uniform(-config.brightness, config.brightness)
    gain = rng.uniform(1 - config.contrast, 1 + config.contrast)
    turn = hue_rotation(rng.uniform(-config.hue, config.hue)).T if config.hue > 0 else None

    def apply(x: np.ndarray) -> np.ndarray:  # 0-1 floats
        if turn is not None:
            x = x @ turn
        return np.clip((x - 0.5) * gain + 0.5 + offset, 0.0, 1.0)

    points = np.round(apply(rgb.astype(np.float32) / 255.0) * 255.0).astype(np.uint8)
    return points, [torch.from_numpy(apply(im.numpy()).astype(np.float32)) for im in images]


def augment(
    xyz: np.ndarray, rgb: np.ndarray, views: list[View], config: AugmentConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, list[View]]:
    """xyz [P,3] float32 world metres, rgb [P,3] uint8, views -> the same, transformed consistently."""
    R, s = similarity(config, rng)
    xyz = (s * (xyz.astype(np.float64) @ R.T)).astype(np.float32)
    rgb, images = jitter_colours(rgb, [v.image for v in views], config, rng)
    views = [
        replace(v, image=im, cam_to_world=transform_camera(v.cam_to_world, R, s))
        for v, im in zip(views, images, strict=True)
    ]
    return xyz, rgb, views
