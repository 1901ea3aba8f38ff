"""The store's array layout (docs/DESIGN.md, "Data contracts") as data: every array a part holds, its
dtype and shape.

A shape is a tuple of ints and symbols. A symbol ("T", "S", ...) must take the same value everywhere in a
part; "X+1" means one more than X (offset arrays). `liftgs-inspect` validates against these tables.

Part `labels` (written by the labeler), one row per labeled frame (T), one per segment (S):
    frames/frame_index [T] int64 (position in the scan), frames/frame_id [T] str,
    frames/cam_to_world [T,4,4] float64, frames/K_color [T,3,3] float64 (of `color` as stored),
    frames/K_depth [T,3,3] float64, frames/color [T,H,W,3] uint8 RGB, frames/depth [T,h,w] float32 metres,
    semantics [T,H,W] int32 (segment index within the frame, -1 = none),
    segments/features [S,F] float16 (L2-normalised CLIP), segments/frame_offset [T+1] int64,
    segments/area [S] int64 pixels, segments/box [S,4] float32 (x0, y0, x1, y1) pixels,
    segments/pred_iou [S] float32, segments/stability [S] float32,
    optional (written with --captioner) segments/caption [S] str (the segment's caption, "" when the
    captioner said nothing) and segments/caption_features [S,F] float16 (its CLIP text embedding,
    L2-normalised).
Part `points` (written by fusion), C chunks (chunk 0 is the whole scene, then training windows):
    xyz [P,3] float32 world metres, rgb [P,3] uint8, chunk_offset [C+1] int64 into P,
    chunk_kind [C] int8 (0 = scene, 1 = window), chunk_frames_offset [C+1] int64 into L,
    chunk_frames [L] int64 frame indices (scan positions) that see each chunk,
    optional gt_instance [P] int32 (0 = none), gt_label [P] int32 (0 = none).
"""

from __future__ import annotations

from dataclasses import dataclass

Shape = tuple[int | str, ...]


@dataclass(frozen=True)
class ArraySpec:
    dtype: str
    shape: Shape
    required: bool = True


ATTR_KEY = "liftgs"  # the attributes key of every liftgs group (store, scene, part)
PARTS = ("labels", "points")

LABELS: dict[str, ArraySpec] = {
    "frames/frame_index": ArraySpec("int64", ("T",)),
    "frames/frame_id": ArraySpec("str", ("T",)),
    "frames/cam_to_world": ArraySpec("float64", ("T", 4, 4)),
    "frames/K_color": ArraySpec("float64", ("T", 3, 3)),
    "frames/K_depth": ArraySpec("float64", ("T", 3, 3)),
    "frames/color": ArraySpec("uint8", ("T", "H", "W", 3)),
    "frames/depth": ArraySpec("float32", ("T", "h", "w")),
    "semantics": ArraySpec("int32", ("T", "H", "W")),
    "segments/features": ArraySpec("float16", ("S", "F")),
    "segments/frame_offset": ArraySpec("int64", ("T+1",)),
    "segments/area": ArraySpec("int64", ("S",)),
    "segments/box": ArraySpec("float32", ("S", 4)),
    "segments/pred_iou": ArraySpec("float32", ("S",)),
    "segments/stability": ArraySpec("float32", ("S",)),
    "segments/caption": ArraySpec("str", ("S",), required=False),
    "segments/caption_features": ArraySpec("float16", ("S", "F"), required=False),
}

POINTS: dict[str, ArraySpec] = {
    "xyz": ArraySpec("float32", ("P", 3)),
    "rgb": ArraySpec("uint8", ("P", 3)),
    "chunk_offset": ArraySpec("int64", ("C+1",)),
    "chunk_kind": ArraySpec("int8", ("C",)),
    "chunk_frames_offset": ArraySpec("int64", ("C+1",)),
    "chunk_frames": ArraySpec("int64", ("L",)),
    "gt_instance": ArraySpec("int32", ("P",), required=False),
    "gt_label": ArraySpec("int32", ("P",), required=False),
}

# labels arrays with one row per frame, written frame by frame (one chunk per frame)
PER_FRAME_ARRAYS = (
    "frames/cam_to_world",
    "frames/K_color",
    "frames/K_depth",
    "frames/color",
    "frames/depth",
    "semantics",
)

PART_LAYOUTS: dict[str, dict[str, ArraySpec]] = {"labels": LABELS, "points": POINTS}

# offset array -> (symbol of the ragged dimension it indexes, arrays whose rows it slices)
OFFSETS: dict[str, dict[str, str]] = {
    "labels": {"segments/frame_offset": "S"},
    "points": {"chunk_offset": "P", "chunk_frames_offset": "L"},
}


def empty_row_shape(spec: ArraySpec) -> tuple[int, ...]:
    """The row shape (all axes but the first) with every symbol set to 1: the rows of an empty array."""
    return tuple(d if isinstance(d, int) else 1 for d in spec.shape[1:])


CHUNK_SCENE = 0
CHUNK_WINDOW = 1
