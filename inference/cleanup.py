"""Clean answers: a predicted 3D mask keeps its largest connected piece. Points that no labeled frame saw
get no supervision and scatter into masks (on walls, across the room); one stray point far away ruins an
axis-aligned box. Points are linked when closer than `radius` metres (about three 5 cm voxels), and the
largest linked piece is kept; radius 0 keeps every fragment. "Largest" counts points, or, given the
mask's per-point probabilities, sums them: a mask that spills onto a second object keeps the piece the
model is surer of, not merely the one with more points."""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

COMPONENT_RADIUS = 0.16  # metres
COMPONENT_RADIUS_HELP = (
    "Keep each mask's largest piece of points linked within this many metres (0: keep every fragment)."
)


def largest_component(
    xyz: np.ndarray, mask: np.ndarray, radius: float = COMPONENT_RADIUS, weights: np.ndarray | None = None
) -> np.ndarray:
    """xyz [P,3] float32 metres, mask [P] bool -> [P] bool: the mask's largest piece of points linked
    within `radius` (ties: the piece with the lowest point index). weights [P] float (the mask's point
    probabilities): the piece with the largest sum of weights instead of the most points. radius <= 0
    returns the mask."""
    mask = np.asarray(mask, bool)
    members = np.flatnonzero(mask)
    if radius <= 0 or len(members) < 2:
        return mask.copy()
    pairs = cKDTree(xyz[members]).query_pairs(radius, output_type="ndarray")
    n = len(members)
    graph = coo_matrix((np.ones(len(pairs), np.int8), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    size = np.bincount(labels, weights=None if weights is None else np.asarray(weights, np.float64)[members])
    out = np.zeros_like(mask)
    out[members[labels == size.argmax()]] = True
    return out
