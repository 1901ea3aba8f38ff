"""Lazy, read-only access to one scene of a store: a frame, a frame's segments, a chunk's points.

Nothing here loads a whole scene: arrays are opened on first use and indexed row by row, so the trainer can
stream from stores far larger than memory. Offset arrays (a few KB) are cached.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from liftgs.schemas.errors import StoreError
from liftgs.schemas.layout import ATTR_KEY
from liftgs.schemas.provenance import LabelsProvenance, PointsProvenance


@dataclass(frozen=True)
class StoredFrame:
    """One labeled frame as stored.

    color [H,W,3] uint8, depth [h,w] float32 metres, K_color [3,3], K_depth [3,3], cam_to_world [4,4],
    semantics [H,W] int32 (-1 = none).
    """

    frame_index: int
    frame_id: str
    color: np.ndarray
    depth: np.ndarray
    K_color: np.ndarray
    K_depth: np.ndarray
    cam_to_world: np.ndarray
    semantics: np.ndarray


@dataclass(frozen=True)
class Segments:
    """Segments of one frame: features [S,F] float16, area [S] int64, box [S,4] float32, pred_iou [S],
    stability [S]; captions [S] str and caption_features [S,F] float16 when the labels were captioned
    (else None). Row s is segment index s of the frame's semantics map."""

    features: np.ndarray
    area: np.ndarray
    box: np.ndarray
    pred_iou: np.ndarray
    stability: np.ndarray
    captions: list[str] | None = None
    caption_features: np.ndarray | None = None


@dataclass(frozen=True)
class Chunk:
    """One point chunk: xyz [P,3] float32, rgb [P,3] uint8, frames [k] int64 frame indices that see it,
    kind (0 = whole scene, 1 = window), gt_instance / gt_label [P] int32 when known."""

    xyz: np.ndarray
    rgb: np.ndarray
    frames: np.ndarray
    kind: int
    gt_instance: np.ndarray | None
    gt_label: np.ndarray | None


class SceneReader:
    """Read-only view of one scene. Arrays open lazily; each accessor reads only the rows it needs."""

    def __init__(self, path: Path, scene: str):
        """path: the scene's folder in the store (`Store.scene` makes readers)."""
        self.name = scene
        self.path = Path(path)

    @functools.cached_property
    def attrs(self) -> dict[str, Any]:
        return dict(zarr.open_group(str(self.path), mode="r").attrs.get(ATTR_KEY, {}))

    def has(self, part: str) -> bool:
        return (self.path / part / "zarr.json").exists()

    @functools.cache  # noqa: B019 - one reader per scene, cache lives as long as the reader
    def _group(self, part: str) -> zarr.Group:
        if not self.has(part):
            raise StoreError(f"{self.path}: scene has no committed {part!r} part")
        return zarr.open_group(str(self.path / part), mode="r")

    def array(self, part: str, name: str) -> zarr.Array:
        try:
            node = self._group(part)[name]
        except KeyError as exc:
            raise StoreError(f"{self.path / part}: missing array {name!r}") from exc
        if not isinstance(node, zarr.Array):
            raise StoreError(f"{self.path / part}/{name}: expected an array, found a group")
        return node

    def part_attrs(self, part: str) -> dict[str, Any]:
        return dict(self._group(part).attrs.get(ATTR_KEY, {}))

    def points_provenance(self) -> PointsProvenance:
        """What the points part was fused with (schemas.provenance); StoreError when it records no voxel
        size (the encoder must voxelise at the size the cloud was fused at)."""
        return PointsProvenance.from_json(
            self.part_attrs("points").get("provenance", {}), str(self.path / "points")
        )

    def labels_provenance(self) -> LabelsProvenance:
        """What labeled the labels part: config, frame stride, models, bundles, captioner."""
        return LabelsProvenance.from_json(self.part_attrs("labels").get("provenance", {}))

    # ---- labels ----------------------------------------------------------------------------------
    @property
    def num_frames(self) -> int:
        return int(self.array("labels", "frames/frame_index").shape[0]) if self.has("labels") else 0

    @functools.cached_property
    def frame_indices(self) -> np.ndarray:
        """[T] int64 scan positions of the labeled frames (sorted ascending)."""
        return np.asarray(self.array("labels", "frames/frame_index")[:])

    @functools.cached_property
    def frame_ids(self) -> list[str]:
        return [str(v) for v in self.array("labels", "frames/frame_id")[:]]

    @functools.cached_property
    def segment_offsets(self) -> np.ndarray:
        """[T+1] int64 start of each frame's segments in the segments arrays."""
        return np.asarray(self.array("labels", "segments/frame_offset")[:])

    def row_of_frame_index(self, frame_index: int) -> int:
        """Row t of the labels arrays holding scan position `frame_index`."""
        t = int(np.searchsorted(self.frame_indices, frame_index))
        if t >= len(self.frame_indices) or self.frame_indices[t] != frame_index:
            raise StoreError(f"{self.path}: frame index {frame_index} was not labeled")
        return t

    def frame(self, t: int) -> StoredFrame:
        """Row t of the labels part (0 <= t < num_frames)."""
        if not 0 <= t < self.num_frames:
            raise IndexError(f"{self.path}: frame row {t} out of range [0, {self.num_frames})")
        a = functools.partial(self.array, "labels")
        return StoredFrame(
            frame_index=int(self.frame_indices[t]),
            frame_id=self.frame_ids[t],
            color=np.asarray(a("frames/color")[t]),
            depth=np.asarray(a("frames/depth")[t]),
            K_color=np.asarray(a("frames/K_color")[t]),
            K_depth=np.asarray(a("frames/K_depth")[t]),
            cam_to_world=np.asarray(a("frames/cam_to_world")[t]),
            semantics=np.asarray(a("semantics")[t]),
        )

    @functools.cached_property
    def has_captions(self) -> bool:
        """Whether the labels part carries segment captions and their CLIP text embeddings."""
        return self.has("labels") and "caption_features" in self._group("labels")["segments"]

    def segments(self, t: int) -> Segments:
        """The segments of frame row t (row s = segment index s in that frame's semantics)."""
        lo, hi = int(self.segment_offsets[t]), int(self.segment_offsets[t + 1])
        a = functools.partial(self.array, "labels")
        captioned = self.has_captions
        return Segments(
            captions=[str(c) for c in a("segments/caption")[lo:hi]] if captioned else None,
            caption_features=np.asarray(a("segments/caption_features")[lo:hi]) if captioned else None,
            features=np.asarray(a("segments/features")[lo:hi]),
            area=np.asarray(a("segments/area")[lo:hi]),
            box=np.asarray(a("segments/box")[lo:hi]),
            pred_iou=np.asarray(a("segments/pred_iou")[lo:hi]),
            stability=np.asarray(a("segments/stability")[lo:hi]),
        )

    # ---- points ----------------------------------------------------------------------------------
    @functools.cached_property
    def chunk_offsets(self) -> np.ndarray:
        """[C+1] int64 start of each chunk's points."""
        return np.asarray(self.array("points", "chunk_offset")[:])

    @functools.cached_property
    def chunk_frame_offsets(self) -> np.ndarray:
        return np.asarray(self.array("points", "chunk_frames_offset")[:])

    @functools.cached_property
    def chunk_kinds(self) -> np.ndarray:
        return np.asarray(self.array("points", "chunk_kind")[:])

    @property
    def num_chunks(self) -> int:
        return len(self.chunk_offsets) - 1 if self.has("points") else 0

    @property
    def has_ground_truth(self) -> bool:
        """Whether the points part carries per-point gt_instance / gt_label."""
        return self.has("points") and "gt_instance" in self._group("points")

    def chunk(self, c: int) -> Chunk:
        """Chunk c (0 = the whole-scene cloud when fusion wrote one)."""
        if not 0 <= c < self.num_chunks:
            raise IndexError(f"{self.path}: chunk {c} out of range [0, {self.num_chunks})")
        lo, hi = int(self.chunk_offsets[c]), int(self.chunk_offsets[c + 1])
        flo, fhi = int(self.chunk_frame_offsets[c]), int(self.chunk_frame_offsets[c + 1])
        group = self._group("points")
        return Chunk(
            xyz=np.asarray(self.array("points", "xyz")[lo:hi]),
            rgb=np.asarray(self.array("points", "rgb")[lo:hi]),
            frames=np.asarray(self.array("points", "chunk_frames")[flo:fhi]),
            kind=int(self.chunk_kinds[c]),
            gt_instance=np.asarray(group["gt_instance"][lo:hi]) if "gt_instance" in group else None,
            gt_label=np.asarray(group["gt_label"][lo:hi]) if "gt_label" in group else None,
        )

    # ---- summary ---------------------------------------------------------------------------------
    def summary(self) -> dict[str, Any]:
        """One scene-table row: counts from array shapes only (no data read)."""
        has_labels, has_points = self.has("labels"), self.has("points")
        return {
            "scene": self.name,
            "source_layout": str(self.attrs.get("source_layout", "")),
            "source_path": str(self.attrs.get("source_path", "")),
            "has_labels": has_labels,
            "has_points": has_points,
            "frames": self.num_frames,
            "segments": int(self.array("labels", "segments/features").shape[0]) if has_labels else 0,
            "points": int(self.array("points", "xyz").shape[0]) if has_points else 0,
            "chunks": self.num_chunks,
        }
