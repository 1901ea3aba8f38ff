"""What the viewer shows of one scene, read lazily from the store: the displayed points and their
colourings, and the labeled frames' cameras. Nothing here writes; nothing loads before it is asked for."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from liftgs.schemas.reader import SceneReader
from liftgs.viewer.colours import component_colours, id_colours
from liftgs.viewer.lift import LiftedLabels, lift_labels

MAX_POINTS = 200_000  # displayed points per scene (a uniform sample of the fused cloud beyond that)
MAX_FRUSTUMS = 200  # labeled frames drawn as cameras (evenly spaced beyond that)
THUMB_WIDTH = 160  # pixels of the image shown on the selected frame's camera
CHUNK_MATCH = 0.05  # metres: a window chunk's point colours the displayed point within this distance

COLOURINGS = ("rgb", "chunk", "gt instance", "gt category", "pseudo-label features", "pseudo-label words")


def display_sample(n: int, max_points: int, seed: int = 0) -> np.ndarray:
    """[k] int64 sorted indices of the points to display: all n when n <= max_points, else a seeded
    uniform sample of max_points."""
    if n <= max_points:
        return np.arange(n, dtype=np.int64)
    return np.sort(np.random.default_rng(seed).choice(n, max_points, replace=False)).astype(np.int64)


def rotation_to_wxyz(R: np.ndarray) -> np.ndarray:
    """R [3,3] rotation -> [4] float64 unit quaternion (w, x, y, z), w >= 0."""
    R = np.asarray(R, np.float64)
    w = np.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2.0
    x = np.sqrt(max(0.0, 1.0 + R[0, 0] - R[1, 1] - R[2, 2])) / 2.0
    y = np.sqrt(max(0.0, 1.0 - R[0, 0] + R[1, 1] - R[2, 2])) / 2.0
    z = np.sqrt(max(0.0, 1.0 - R[0, 0] - R[1, 1] + R[2, 2])) / 2.0
    x = np.copysign(x, R[2, 1] - R[1, 2])
    y = np.copysign(y, R[0, 2] - R[2, 0])
    z = np.copysign(z, R[1, 0] - R[0, 1])
    q = np.array([w, x, y, z])
    return q / np.linalg.norm(q)


def thumbnail(image: np.ndarray, width: int = THUMB_WIDTH) -> np.ndarray:
    """image [H,W,3] uint8 -> [round(width*H/W), width, 3] uint8 (area-averaged)."""
    h, w = image.shape[:2]
    return cv2.resize(image, (width, max(1, round(width * h / w))), interpolation=cv2.INTER_AREA)


def vertical_fov(K: np.ndarray, height: int) -> float:
    """K [3,3] of an image `height` pixels tall -> its vertical field of view in radians."""
    return float(2.0 * np.arctan2(height / 2.0, K[1, 1]))


@dataclass(frozen=True)
class FrameCamera:
    """A labeled frame drawn as a camera: row t of the labels part, cam_to_world [4,4] (OpenCV axes,
    as viser's frustums), vertical fov (radians), aspect (width / height)."""

    row: int
    frame_id: str
    cam_to_world: np.ndarray
    fov: float
    aspect: float


class SceneData:
    """One scene as the viewer shows it. xyz/rgb: the whole-scene cloud (chunk 0) [N,3]; shown [n]: the
    displayed points' indices into it. Colourings and cameras are computed on first use."""

    def __init__(self, reader: SceneReader, max_points: int = MAX_POINTS, word_embeddings=None):
        self.reader = reader
        self.name = reader.name
        self.word_embeddings = word_embeddings
        if not reader.has("points"):
            self.xyz = np.zeros((0, 3), np.float32)
            self.rgb = np.zeros((0, 3), np.uint8)
            self.gt_instance = self.gt_label = None
        else:
            cloud = reader.chunk(0)
            self.xyz, self.rgb = cloud.xyz, cloud.rgb
            self.gt_instance, self.gt_label = cloud.gt_instance, cloud.gt_label
        self.shown = display_sample(len(self.xyz), max_points)

    def available(self) -> list[str]:
        """The colourings this scene has data for."""
        have = {"rgb": True, "chunk": self.reader.num_chunks > 1, "gt instance": self.gt_instance is not None}
        have["gt category"] = self.gt_label is not None
        labeled = self.reader.has("labels") and self.reader.num_frames > 0
        have["pseudo-label features"] = labeled
        have["pseudo-label words"] = labeled and self.word_embeddings is not None
        return [c for c in COLOURINGS if have[c] and len(self.xyz)]

    @functools.cached_property
    def lifted(self) -> LiftedLabels:
        """The pseudo-labels lifted onto the displayed points (viewer.lift)."""
        return lift_labels(self.reader, self.xyz[self.shown], self.word_embeddings)

    @functools.cached_property
    def chunk_of_point(self) -> np.ndarray:
        """[n] int32 per displayed point: the first window chunk with a point within CHUNK_MATCH, -1 none."""
        xyz = self.xyz[self.shown]
        out = np.full(len(xyz), -1, np.int32)
        tree = cKDTree(xyz)
        for c in range(1, self.reader.num_chunks):
            pts = self.reader.chunk(c).xyz
            if not len(pts):
                continue
            dist, near = tree.query(pts, distance_upper_bound=CHUNK_MATCH)
            near = near[np.isfinite(dist)]
            near = near[out[near] < 0]
            out[near] = c
        return out

    def colours(self, colouring: str) -> np.ndarray:
        """[n,3] uint8 colours of the displayed points under one of COLOURINGS."""
        s = self.shown
        if colouring == "rgb":
            return self.rgb[s]
        if colouring == "chunk":
            return id_colours(self.chunk_of_point)
        if colouring == "gt instance" and self.gt_instance is not None:
            return id_colours(np.where(self.gt_instance[s] > 0, self.gt_instance[s], -1))
        if colouring == "gt category" and self.gt_label is not None:
            return id_colours(np.where(self.gt_label[s] >= 0, self.gt_label[s], -1))
        if colouring == "pseudo-label features":
            lifted = self.lifted
            return component_colours(lifted.components, lifted.votes > 0)
        if colouring == "pseudo-label words":
            return id_colours(self.lifted.word)
        raise ValueError(f"scene {self.name!r} has no {colouring!r} colouring (has: {self.available()})")

    @functools.cached_property
    def cameras(self) -> list[FrameCamera]:
        """The labeled frames as cameras (at most MAX_FRUSTUMS, evenly spaced)."""
        r = self.reader
        if not r.has("labels") or not r.num_frames:
            return []
        rows = np.unique(
            np.linspace(0, r.num_frames - 1, min(r.num_frames, MAX_FRUSTUMS)).round().astype(int)
        )
        poses = np.asarray(r.array("labels", "frames/cam_to_world")[:], np.float64)
        Ks = np.asarray(r.array("labels", "frames/K_color")[:], np.float64)
        h, w = r.array("labels", "frames/color").shape[1:3]
        return [FrameCamera(int(t), r.frame_ids[t], poses[t], vertical_fov(Ks[t], h), w / h) for t in rows]

    def scale(self) -> float:
        """A size for cameras and points: the cloud's bounding-box diagonal in metres (1 when empty)."""
        if not len(self.xyz):
            return 1.0
        return float(np.linalg.norm(self.xyz.max(0) - self.xyz.min(0))) or 1.0


@dataclass(frozen=True)
class InitialView:
    """The browser's first camera: position, look_at, up [3] world metres, vertical fov (radians)."""

    position: np.ndarray
    look_at: np.ndarray
    up: np.ndarray
    fov: float


def initial_view(data: SceneData) -> InitialView | None:
    """From a little behind and above the first labeled frame's camera, looking where it looks (as far
    as the displayed cloud's centre), so the page opens on that frame's view with its camera and image in
    front; None without labeled frames or points."""
    if not data.cameras or not len(data.xyz):
        return None
    pose = data.cameras[0].cam_to_world
    eye, forward, up = pose[:3, 3], pose[:3, 2], -pose[:3, 1]
    depth = max(float(np.dot(data.xyz[data.shown].mean(0) - eye, forward)), 0.5)
    position = eye - 0.35 * depth * forward + 0.3 * depth * up
    return InitialView(position, eye + depth * forward, up, data.cameras[0].fov)
