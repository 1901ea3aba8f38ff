"""EWA projection of 3D Gaussians into pinhole cameras (shared by the torch backend and the dense reference).

Conventions: OpenCV camera (+x right, +y down, +z forward), `cam_to_world` [V,4,4], intrinsics K [V,3,3]
with pixel centres at integer coordinates, quaternions (w, x, y, z), scales in metres (not log).
The Jacobian clamps x/z and y/z slightly beyond the image as gsplat does, and eps2d px^2 is added to the
2D covariance (the low-pass filter of 3DGS; `render` passes gsplat's 0.3).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

SIGMA_BOUND = 3.0


@dataclass
class Projected:
    """Per view and Gaussian ([V,N] unless noted): mean2d [V,N,2] px, conic [V,N,3] (a, b, c of the inverse
    2D covariance), depth z, radius (px, 0 = culled), valid mask."""

    mean2d: torch.Tensor
    conic: torch.Tensor
    depth: torch.Tensor
    radius: torch.Tensor
    valid: torch.Tensor


def quat_to_rotmat(quats: torch.Tensor) -> torch.Tensor:
    """[N,4] (w,x,y,z), any norm -> [N,3,3] rotation matrices."""
    q = quats / quats.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(-1, 3, 3)


def small_matmul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """[..., i, j] x [..., j, k] -> [..., i, k] (broadcast) as a sum of products, not BLAS: the products
    of these tiny matrices are then the same bits whatever the thread count (a batched BLAS call picks
    its kernels by thread count on some CPUs, and renders differed in the 6th digit)."""
    out = a[..., :, :1] * b[..., :1, :]
    for j in range(1, a.shape[-1]):
        out = out + a[..., :, j : j + 1] * b[..., j : j + 1, :]
    return out


def covariance3d(quats: torch.Tensor, scales: torch.Tensor) -> torch.Tensor:
    """[N,4], [N,3] -> [N,3,3] R diag(s^2) R^T."""
    R = quat_to_rotmat(quats)
    M = R * scales[:, None, :]
    return small_matmul(M, M.transpose(1, 2))


def project(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    cam_to_world: torch.Tensor,
    K: torch.Tensor,
    width: int,
    height: int,
    *,
    near_plane: float,
    eps2d: float,
) -> Projected:
    """means [N,3] world, quats [N,4], scales [N,3], cam_to_world [V,4,4], K [V,3,3] -> Projected.
    Gaussians with camera z <= near_plane (metres) are culled; eps2d px^2 is added to the 2D covariance."""
    world_to_cam = torch.linalg.inv(cam_to_world)
    R, t = world_to_cam[:, :3, :3], world_to_cam[:, :3, 3]
    cam = (R[:, None] * means[None, :, None, :]).sum(-1) + t[:, None, :]  # [V,N,3]
    x, y, z = cam.unbind(-1)
    valid = z > near_plane
    zs = torch.where(valid, z, torch.ones_like(z))
    fx, fy = K[:, 0, 0][:, None], K[:, 1, 1][:, None]
    cx, cy = K[:, 0, 2][:, None], K[:, 1, 2][:, None]
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    # gsplat's limits, written for pixel centres at integers: the image spans [-0.5, W - 0.5]
    lim_x_pos, lim_x_neg = (width - 0.5 - cx) / fx + 0.3 * tan_x, (cx + 0.5) / fx + 0.3 * tan_x
    lim_y_pos, lim_y_neg = (height - 0.5 - cy) / fy + 0.3 * tan_y, (cy + 0.5) / fy + 0.3 * tan_y
    tx = zs * torch.minimum(torch.maximum(x / zs, -lim_x_neg), lim_x_pos)
    ty = zs * torch.minimum(torch.maximum(y / zs, -lim_y_neg), lim_y_pos)
    zeros = torch.zeros_like(zs)
    J = torch.stack([fx / zs, zeros, -fx * tx / zs**2, zeros, fy / zs, -fy * ty / zs**2], dim=-1).reshape(
        *zs.shape, 2, 3
    )
    cov3d = covariance3d(quats, scales)[None]
    cov_cam = small_matmul(small_matmul(R[:, None], cov3d), R[:, None].transpose(-1, -2))  # [V,N,3,3]
    cov2d = small_matmul(small_matmul(J, cov_cam), J.transpose(-1, -2))  # [V,N,2,2]
    a = cov2d[..., 0, 0] + eps2d
    b = cov2d[..., 0, 1]
    c = cov2d[..., 1, 1] + eps2d
    det = a * c - b * b
    valid = valid & (det > 0)
    det_safe = torch.where(valid, det, torch.ones_like(det))
    conic = torch.stack([c / det_safe, -b / det_safe, a / det_safe], dim=-1)
    mid = 0.5 * (a + c)
    lam = mid + torch.sqrt(torch.clamp(mid * mid - det_safe, min=0.1))
    radius = torch.ceil(SIGMA_BOUND * torch.sqrt(lam)).detach()
    mean2d = torch.stack([fx * x / zs + cx, fy * y / zs + cy], dim=-1)
    # off screen: the footprint square misses the image
    off = (mean2d[..., 0] + radius < -0.5) | (mean2d[..., 0] - radius > width - 0.5)
    off |= (mean2d[..., 1] + radius < -0.5) | (mean2d[..., 1] - radius > height - 0.5)
    valid = valid & ~off.detach()
    radius = torch.where(valid, radius, torch.zeros_like(radius))
    return Projected(mean2d, conic, z, radius, valid)
