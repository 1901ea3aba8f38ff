"""Independent twins of two numerical steps that had none: the EWA projection shared by the fast renderer
and its dense reference (against a float64 numpy derivation: finite-difference Jacobian, scipy rotations),
and SAM mask upsampling (against segment-anything's own interpolate -> crop -> interpolate)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from scipy.ndimage import gaussian_filter
from scipy.spatial.transform import Rotation

from liftgs.labeler.bundles import SamBundle, SamImage
from liftgs.trainer.render.projection import project


def _pinhole(p_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    return np.array([K[0, 0] * p_cam[0] / p_cam[2] + K[0, 2], K[1, 1] * p_cam[1] / p_cam[2] + K[1, 2]])


def _reference_projection(mean, quat_wxyz, scale, cam_to_world, K, eps2d):
    """(mean2d [2], conic [3], depth, radius) in float64: the 2D covariance is J Sigma J^T with J the
    central-difference Jacobian of the pinhole map at the camera-space mean."""
    world_to_cam = np.linalg.inv(cam_to_world)
    R_wc, t_wc = world_to_cam[:3, :3], world_to_cam[:3, 3]
    p = R_wc @ mean + t_wc
    R = Rotation.from_quat([quat_wxyz[1], quat_wxyz[2], quat_wxyz[3], quat_wxyz[0]]).as_matrix()
    sigma_cam = R_wc @ (R @ np.diag(scale**2) @ R.T) @ R_wc.T
    h = 1e-6
    J = np.stack([(_pinhole(p + h * e, K) - _pinhole(p - h * e, K)) / (2 * h) for e in np.eye(3)], axis=1)
    cov = J @ sigma_cam @ J.T + eps2d * np.eye(2)
    conic = np.linalg.inv(cov)
    # the larger eigenvalue, with the discriminant floored at 0.1 as gsplat does (a >= 0.32 px radius)
    eig = np.linalg.eigvalsh(cov)
    mid = eig.mean()
    radius = np.ceil(3.0 * np.sqrt(mid + np.sqrt(max((eig[1] - mid) ** 2, 0.1))))
    return _pinhole(p, K), np.array([conic[0, 0], conic[0, 1], conic[1, 1]]), p[2], radius


def test_projection_matches_an_independent_float64_derivation():
    rng = np.random.default_rng(0)
    n, width, height = 64, 64, 48
    K = np.array([[50.0, 0, 31.5], [0, 52.0, 23.5], [0, 0, 1]])
    c2w = np.eye(4)
    c2w[:3, :3] = Rotation.from_euler("xyz", [0.2, -0.3, 0.1]).as_matrix()
    c2w[:3, 3] = [0.3, -0.2, -0.5]
    # Gaussians in front of the camera, projecting well inside the image (no Jacobian clamping)
    p_cam = np.stack([rng.uniform(-0.3, 0.3, n), rng.uniform(-0.2, 0.2, n), rng.uniform(1.0, 3.0, n)], 1)
    means = (c2w[:3, :3] @ p_cam.T).T + c2w[:3, 3]
    quats = rng.normal(size=(n, 4))
    scales = rng.uniform(0.01, 0.1, (n, 3))
    eps2d = 0.3
    out = project(
        *(torch.from_numpy(a) for a in (means, quats, scales, c2w[None], K[None])),
        width,
        height,
        near_plane=0.01,
        eps2d=eps2d,
    )
    assert out.valid.all()
    for i in range(n):
        q = quats[i] / np.linalg.norm(quats[i])
        mean2d, conic, depth, radius = _reference_projection(means[i], q, scales[i], c2w, K, eps2d)
        np.testing.assert_allclose(out.mean2d[0, i].numpy(), mean2d, rtol=1e-10, atol=1e-9)
        np.testing.assert_allclose(out.conic[0, i].numpy(), conic, rtol=1e-6)
        assert float(out.depth[0, i]) == pytest.approx(depth, rel=1e-12)
        assert float(out.radius[0, i]) == radius


def test_projection_culls_behind_the_near_plane():
    means = torch.tensor([[0.0, 0.0, 0.005], [0.0, 0.0, 2.0]], dtype=torch.float64)
    out = project(
        means,
        torch.tensor([[1.0, 0, 0, 0]] * 2, dtype=torch.float64),
        torch.full((2, 3), 0.05, dtype=torch.float64),
        torch.eye(4, dtype=torch.float64)[None],
        torch.tensor([[[50.0, 0, 32], [0, 50, 24], [0, 0, 1]]], dtype=torch.float64),
        64,
        48,
        near_plane=0.01,
        eps2d=0.3,
    )
    assert out.valid.tolist() == [[False, True]]


def _segment_anything_postprocess(low_res: np.ndarray, input_size, original_size, image_size=1024):
    """segment-anything's Sam.postprocess_masks: upsample to image_size, crop the padding, resize to the
    original size (bilinear, align_corners=False both times)."""
    masks = torch.from_numpy(low_res)[None, None].double()
    masks = F.interpolate(masks, (image_size, image_size), mode="bilinear", align_corners=False)
    masks = masks[..., : input_size[0], : input_size[1]]
    masks = F.interpolate(masks, original_size, mode="bilinear", align_corners=False)
    return masks[0, 0].numpy()


@pytest.mark.parametrize("original_size", [(480, 640), (240, 320), (968, 1296), (600, 450)])
def test_sam_upsampling_matches_segment_anything(stub_bundles, original_size):
    sam = SamBundle(stub_bundles["sam"])
    rng = np.random.default_rng(1)
    # smooth logits, as SAM's are: blurred noise crossing zero in blobs
    low = gaussian_filter(rng.normal(size=(256, 256)), 6) * 40
    h, w = original_size
    image = SamImage(np.zeros((1, 256, 64, 64), np.float32), (h, w), sam.input_size(h, w))
    ours = sam.upsample_one(image, low.astype(np.float32))
    theirs = _segment_anything_postprocess(low, image.input_size, (h, w))
    assert ours.shape == theirs.shape == (h, w)
    # one affine resample instead of two bilinear ones: equal up to the second resample's smoothing
    assert np.abs(ours - theirs).max() < 0.02 * np.abs(theirs).max()
    assert ((ours > 0) == (theirs > 0)).mean() > 0.999
