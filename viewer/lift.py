"""2D pseudo-labels lifted onto 3D points: every labeled frame that sees a point (its depth agrees)
votes with the segment covering the point's pixel. Segment indices are per frame (segment 3 of one frame
and segment 3 of the next are unrelated), so what is voted is what the segments mean: their CLIP
features (Index2Semantics), shown as the features' first three principal components, and, given a
vocabulary, each segment's nearest word, the point taking the word most frames gave it."""

from __future__ import annotations

import functools
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from liftgs.schemas.frame import points_agreeing_with_depth
from liftgs.schemas.reader import SceneReader

DEPTH_TOLERANCE = 0.05  # metres: a point a frame's depth puts further off is hidden in that frame


def frame_hits(
    reader: SceneReader, xyz: np.ndarray, tolerance: float = DEPTH_TOLERANCE
) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    """Per labeled frame row t: (t, points [k] int64 the frame sees, segment [k] int32 at their pixels,
    -1 = no segment). xyz [P,3] float32 world metres. Visibility from the stored depth (K_depth), the
    segment from the Semantics map (K_color, nearest pixel)."""
    labels = functools.partial(reader.array, "labels")  # only what visibility needs: no colour images
    depths, semantics = labels("frames/depth"), labels("semantics")
    poses = np.asarray(labels("frames/cam_to_world")[:], np.float64)
    K_depth = np.asarray(labels("frames/K_depth")[:], np.float64)
    K_color = np.asarray(labels("frames/K_color")[:], np.float64)
    xyz64 = np.asarray(xyz, np.float64)
    for t in range(reader.num_frames):
        world_to_cam = np.linalg.inv(poses[t])
        depth, seg_map = np.asarray(depths[t]), np.asarray(semantics[t])
        seen = np.flatnonzero(points_agreeing_with_depth(xyz64, depth, K_depth[t], world_to_cam, tolerance))
        cam = xyz64[seen] @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
        h, w = seg_map.shape
        uv = cam @ K_color[t].T
        u = np.clip(np.rint(uv[:, 0] / uv[:, 2]).astype(np.int64), 0, w - 1)
        v = np.clip(np.rint(uv[:, 1] / uv[:, 2]).astype(np.int64), 0, h - 1)
        yield t, seen, seg_map[v, u].astype(np.int32)


def feature_basis(reader: SceneReader, max_rows: int = 20000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The scene's segment features' mean [F] and first three principal directions [F,3] (float64),
    from at most `max_rows` segments."""
    feats = reader.array("labels", "segments/features")
    n = feats.shape[0]
    rows = np.sort(np.random.default_rng(seed).choice(n, min(n, max_rows), replace=False))
    data = np.asarray(feats[:], np.float64)[rows] if n else np.zeros((0, feats.shape[1]))
    mean = data.mean(0) if len(data) else np.zeros(feats.shape[1])
    if len(data) < 2:
        return mean, np.eye(feats.shape[1], 3)
    _, _, vt = np.linalg.svd(data - mean, full_matrices=False)
    basis = vt[:3].T
    return mean, np.pad(basis, ((0, 0), (0, 3 - basis.shape[1])))


def nearest_words(features: np.ndarray, word_embeddings: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """features [S,F], word_embeddings [W,F] (L2-normalised) -> (word [S] int64, cosine [S] float32) of
    each row's nearest word by cosine similarity."""
    f = np.asarray(features, np.float32)
    f = f / np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-12)
    sims = f @ np.asarray(word_embeddings, np.float32).T
    best = sims.argmax(1) if sims.shape[1] else np.zeros(len(f), np.int64)
    return best, sims[np.arange(len(f)), best] if sims.shape[1] else np.zeros(len(f), np.float32)


@dataclass(frozen=True)
class LiftedLabels:
    """Per point: votes [P] int32 (labeled frames that see it inside a segment), components [P,3]
    float32 (mean of the covering segments' features projected on the scene's principal directions),
    word [P] int64 (the vocabulary word most of those segments are nearest to; -1 without votes or
    vocabulary)."""

    votes: np.ndarray
    components: np.ndarray
    word: np.ndarray


def lift_labels(
    reader: SceneReader,
    xyz: np.ndarray,
    word_embeddings: np.ndarray | None = None,
    tolerance: float = DEPTH_TOLERANCE,
) -> LiftedLabels:
    """Lift the scene's pseudo-labels onto xyz [P,3] (see the module docstring). word_embeddings [W,F]
    L2-normalised text embeddings of a vocabulary, or None."""
    mean, basis = feature_basis(reader)
    P = len(xyz)
    votes = np.zeros(P, np.int32)
    comp_sum = np.zeros((P, 3), np.float64)
    W = 0 if word_embeddings is None else len(word_embeddings)
    word_votes = np.zeros((P, max(W, 1)), np.int32)
    for t, seen, seg in frame_hits(reader, xyz, tolerance):
        inside = seg >= 0
        points, seg = seen[inside], seg[inside]
        feats = reader.segments(t).features.astype(np.float64)
        if not len(points) or not len(feats):
            continue
        votes[points] += 1
        comp_sum[points] += ((feats - mean) @ basis)[seg]
        if W:
            word, _ = nearest_words(feats, word_embeddings)
            np.add.at(word_votes, (points, word[seg]), 1)
    components = (comp_sum / np.maximum(votes, 1)[:, None]).astype(np.float32)
    word = np.where((votes > 0) & (W > 0), word_votes.argmax(1), -1)
    return LiftedLabels(votes, components, word.astype(np.int64))
