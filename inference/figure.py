"""Query figures in the style of the paper's zero-shot figure, from one camera pose: input points, the 3D
mask on the points, the rendered RGB of the predicted Gaussians and the rendered mask."""

from __future__ import annotations

import numpy as np
import torch

from liftgs.trainer.model.gaussians import Gaussians
from liftgs.trainer.render import render

HIGHLIGHT = np.array([1.0, 0.25, 0.1], np.float32)


def splat_points(
    xyz: np.ndarray, colours: np.ndarray, cam_to_world: np.ndarray, K: np.ndarray, width: int, height: int
) -> np.ndarray:
    """Points [P,3] with colours [P,3] float 0-1 drawn as 2x2-pixel dots, nearest in front ->
    [H,W,3] float (white background). OpenCV camera, pixel centres at integers."""
    world_to_cam = np.linalg.inv(cam_to_world)
    cam = xyz @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
    front = cam[:, 2] > 0.05
    cam, colours = cam[front], colours[front]
    u = np.round(K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2]).astype(int)
    v = np.round(K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2]).astype(int)
    image = np.ones((height, width, 3), np.float32)
    depth = np.full((height, width), np.inf)
    far_first = np.argsort(-cam[:, 2])
    for du in (0, 1):
        for dv in (0, 1):
            uu, vv = u[far_first] + du, v[far_first] + dv
            ok = (uu >= 0) & (uu < width) & (vv >= 0) & (vv < height)
            idx = far_first[ok]
            uu, vv = uu[ok], vv[ok]
            nearer = cam[idx, 2] < depth[vv, uu]  # later (nearer) writes win within one assignment
            image[vv[nearer], uu[nearer]] = colours[idx[nearer]]
            depth[vv[nearer], uu[nearer]] = np.minimum(depth[vv[nearer], uu[nearer]], cam[idx[nearer], 2])
    return image


def query_panels(
    xyz: np.ndarray,
    rgb: np.ndarray,
    gaussians: Gaussians,
    probabilities: np.ndarray,
    cam_to_world: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
) -> np.ndarray:
    """[H, 4W, 3] uint8: input points | 3D mask | rendered RGB | rendered mask (probabilities [N] of the
    chosen mask, one per Gaussian = per point)."""
    colours = rgb.astype(np.float32) / 255.0
    mask = probabilities > 0.5
    masked = np.where(mask[:, None], HIGHLIGHT, 0.35 + 0.3 * colours.mean(1, keepdims=True))
    g = gaussians
    values = torch.cat([g.rgb, torch.from_numpy(probabilities).to(g.rgb)[:, None]], 1)
    out = render(
        g.means,
        g.quats,
        g.scales,
        g.opacities,
        values,
        torch.from_numpy(cam_to_world).to(g.means)[None],
        torch.from_numpy(K).to(g.means)[None],
        width,
        height,
    ).values[0]
    rendered = out[..., :3].clamp(0, 1).cpu().numpy()
    prob = out[..., 3:4].clamp(0, 1).cpu().numpy()
    tiles = [
        splat_points(xyz, colours, cam_to_world, K, width, height),
        splat_points(xyz, masked, cam_to_world, K, width, height),
        rendered,
        rendered * (1 - prob) * 0.5 + prob * HIGHLIGHT,
    ]
    return (np.concatenate(tiles, axis=1) * 255).round().astype(np.uint8)
