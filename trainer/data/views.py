"""Target views and pseudo-queries from stored frames (paper appendix A.1): the frame's image and
Semantics resized to the render resolution, up to `max_segments` random segments of at least
`min_pixels` pixels (at that resolution) as the pseudo-language queries and their target 2D masks. A
query is the segment's CLIP image feature, the CLIP text embedding of its caption (paper Sec. 4.6), or
either at random per segment (`query_source`); the feature loss's target stays the image feature
(Index2Semantics). Sampling a random subset matters: with every segment as a query, the model could just
reconstruct the image."""

from __future__ import annotations

import cv2
import numpy as np
import torch

from liftgs.schemas.frame import scale_intrinsics
from liftgs.schemas.reader import Segments, StoredFrame
from liftgs.trainer.data.batch import View


def make_view(
    frame: StoredFrame,
    segments: Segments,
    width: int,
    height: int,
    *,
    max_segments: int = 8,
    min_pixels: int = 1024,
    first_token: int = 0,
    rng: np.random.Generator,
    points: np.ndarray | None = None,
    query_source: str = "clip_image",
) -> tuple[View, torch.Tensor, torch.Tensor]:
    """-> (View at width x height, CLIP image features [S,F] float32 of its sampled segments, their
    queries [S,F] float32 from `query_source`). The segments become query tokens first_token ..
    first_token + S - 1 (several views share one query list).
    points [P,3] world metres: the sample's cloud; pixels none of them reaches are marked invalid (a
    window chunk does not cover every pixel of a frame that sees it); None: every pixel is valid."""
    h0, w0 = frame.color.shape[:2]
    image = cv2.resize(frame.color, (width, height), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    semantics = cv2.resize(frame.semantics, (width, height), interpolation=cv2.INTER_NEAREST)
    K = scale_intrinsics(frame.K_color, (w0, h0), (width, height))
    counts = np.bincount(semantics[semantics >= 0].ravel(), minlength=len(segments.features))
    eligible = np.flatnonzero(counts >= min_pixels)
    chosen = rng.permutation(eligible)[:max_segments] if len(eligible) else eligible
    lookup = np.full(len(segments.features) + 1, -1, np.int64)  # index -1 (no segment) maps to -1
    lookup[chosen] = first_token + np.arange(len(chosen))
    pixel_segment = lookup[semantics]
    masks = np.stack([semantics == s for s in chosen]) if len(chosen) else np.zeros((0, height, width), bool)
    view = View(
        image=torch.from_numpy(image),
        cam_to_world=torch.from_numpy(frame.cam_to_world),
        K=torch.from_numpy(K),
        masks=torch.from_numpy(masks),
        tokens=first_token + torch.arange(len(chosen)),
        pixel_segment=torch.from_numpy(pixel_segment),
        valid=torch.from_numpy(
            np.ones((height, width), bool)
            if points is None
            else coverage(points, frame.cam_to_world, K, width, height)
        ),
    )
    features = segments.features[chosen].astype(np.float32)
    return (
        view,
        torch.from_numpy(features),
        torch.from_numpy(pick_queries(segments.caption_features, chosen, features, query_source, rng)),
    )


QUERY_SOURCES = ("clip_image", "caption", "both")


def pick_queries(
    caption_features: np.ndarray | None,
    chosen: np.ndarray,
    features: np.ndarray,
    source: str,
    rng: np.random.Generator,
) -> np.ndarray:
    """[S,F] float32 queries of the `chosen` rows of a frame's segments: their image features `features`
    [S,F] ("clip_image"), their captions' text embeddings (rows of the frame's caption_features [S',F]:
    "caption"), or one of the two at random per segment ("both")."""
    if source == "clip_image":
        return features
    if caption_features is None:
        raise ValueError(f"query_source {source!r}: these labels have no captions (label with --captioner)")
    captions = caption_features[chosen].astype(np.float32)
    if source == "caption":
        return captions
    take = rng.random(len(chosen)) < 0.5
    return np.where(take[:, None], captions, features)


def coverage(
    xyz: np.ndarray, cam_to_world: np.ndarray, K: np.ndarray, width: int, height: int, grow: int = 1
) -> np.ndarray:
    """[H,W] bool: pixels some point of xyz [P,3] projects to (in front of the camera), grown by `grow`
    pixels (a point's Gaussian covers about its voxel). K [3,3] at (width, height), integer pixel centres."""
    world_to_cam = np.linalg.inv(cam_to_world)
    cam = xyz @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
    front = cam[:, 2] > 0.05
    z = cam[front, 2]
    u = np.rint(K[0, 0] * cam[front, 0] / z + K[0, 2]).astype(np.int64)
    v = np.rint(K[1, 1] * cam[front, 1] / z + K[1, 2]).astype(np.int64)
    inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    hit = np.zeros((height, width), np.uint8)
    hit[v[inside], u[inside]] = 1
    if grow > 0:
        hit = cv2.dilate(hit, np.ones((2 * grow + 1, 2 * grow + 1), np.uint8))
    return hit.astype(bool)


def points_in_view(xyz: np.ndarray, view: View, margin: float = 0.1) -> np.ndarray:
    """Indices of the points [P,3] that project inside the view (grown by `margin` of its size), in front."""
    world_to_cam = np.linalg.inv(view.cam_to_world.numpy())
    cam = xyz @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
    K = view.K.numpy()
    z = np.maximum(cam[:, 2], 1e-6)
    u, v = K[0, 0] * cam[:, 0] / z + K[0, 2], K[1, 1] * cam[:, 1] / z + K[1, 2]
    h, w = view.image.shape[:2]
    mu, mv = margin * w, margin * h
    return np.flatnonzero((cam[:, 2] > 0.05) & (u > -mu) & (u < w + mu) & (v > -mv) & (v < h + mv))
