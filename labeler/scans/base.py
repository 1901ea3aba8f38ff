"""What every scan reader shares: frame records, the error policy and the per-scan report.

A reader lists its frames up front (`records`, sorted, with poses already checked: invalid ones are
skipped and counted in `invalid_poses`) and decodes one frame at a time with `load`. `iter_frames` applies
the `--on-error` policy: "fail" raises the first FrameError, "skip" records it and goes on; it decodes in
turn, or ahead of its consumer in a thread (`prefetch_frames`, which labeling runs with two).
"""

from __future__ import annotations

import re
import threading
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

import numpy as np

from liftgs.labeler.scans.images import FrameError
from liftgs.schemas.frame import Frame, pose_problem
from liftgs.schemas.scannet_labels import LabelMap

OnError = Literal["fail", "skip"]


class ScanError(Exception):
    """A scan folder that cannot be read at all (unknown layout, missing intrinsics, no frames)."""


@dataclass(frozen=True)
class FrameRecord:
    """A frame found in a scan, before decoding. pose: [4,4] float64 camera-to-world (already valid)."""

    index: int
    frame_id: str
    pose: np.ndarray
    files: dict[str, Path]


@dataclass
class ScanReport:
    """What happened while reading a scan: frames read, and every skipped frame with its reason."""

    frames_read: int = 0
    invalid_poses: list[tuple[str, str]] = field(default_factory=list)  # (frame_id, reason)
    failed: list[tuple[str, str]] = field(default_factory=list)  # (frame_id, error message)

    def summary(self) -> str:
        return (
            f"{self.frames_read} frames read, {len(self.invalid_poses)} skipped for invalid poses, "
            f"{len(self.failed)} skipped for read errors"
        )


def natural_key(name: str) -> tuple[object, ...]:
    """Sort key treating digit runs as numbers, so '10' sorts after '9'."""
    return tuple(int(p) if p.isdigit() else p for p in re.split(r"(\d+)", name))


class ScanReader:
    """Base of the layout readers. Subclasses set `layout`, fill `records` and implement `_decode`."""

    layout: str = ""

    def __init__(self, root: Path):
        self.root = Path(root)
        self.name = self.root.name
        self.records: list[FrameRecord] = []
        self.invalid_poses: list[tuple[str, str]] = []
        self._sizes: tuple[tuple[int, int], tuple[int, int]] | None = None
        self._sizes_lock = threading.Lock()
        self._reference_id = ""
        self.label_map: LabelMap | None = None  # applied to every frame's label map when set

    def _add(
        self, frame_id: str, pose: np.ndarray | None, files: dict[str, Path], pose_file: Path | str
    ) -> None:
        """Register a frame found in the listing, or count it as skipped when its pose is unusable."""
        problem = "no pose" if pose is None else pose_problem(pose)
        if problem:
            self.invalid_poses.append((frame_id, f"{pose_file}: {problem}"))
            return
        self.records.append(FrameRecord(len(self.records) + len(self.invalid_poses), frame_id, pose, files))

    def _decode(self, record: FrameRecord) -> Frame:
        raise NotImplementedError

    def load(self, record: FrameRecord) -> Frame:
        """Decode one frame; raises FrameError naming the file when it is corrupt or inconsistent."""
        frame = self._decode(record)
        if self.label_map is not None and frame.label is not None:
            frame = replace(frame, label=self.label_map.apply(frame.label))
        if frame.instance is not None and frame.instance.shape != frame.depth.shape:
            raise FrameError(
                record.files.get("instance", self.root),
                f"instance map is {frame.instance.shape}, expected the depth size {frame.depth.shape}",
            )
        color_size, depth_size = self.reference_sizes(frame)
        for what, key, found, expected in (
            ("colour", "color", frame.color_size, color_size),
            ("depth", "depth", frame.depth_size, depth_size),
        ):
            if found != expected:
                raise FrameError(
                    record.files[key],
                    f"{what} image is {found[0]}x{found[1]}, the scan's first readable frame "
                    f"({self._reference_id}) is {expected[0]}x{expected[1]}",
                )
        return frame

    def reference_sizes(self, fallback: Frame) -> tuple[tuple[int, int], tuple[int, int]]:
        """(colour (w, h), depth (w, h)) that every frame must have: those of the scan's first readable
        frame in record order, so the same frame is the odd one out on every run, whichever frame a
        decoding thread happens to finish first. `fallback`: a decoded frame, used when no record is
        readable on its own (then the frame checks itself)."""
        with self._sizes_lock:
            if self._sizes is None:
                for record in self.records:
                    try:
                        first = self._decode(record)
                    except FrameError:
                        continue
                    self._sizes, self._reference_id = (first.color_size, first.depth_size), record.frame_id
                    break
                else:
                    self._sizes, self._reference_id = (fallback.color_size, fallback.depth_size), "none"
            return self._sizes

    def __len__(self) -> int:
        return len(self.records)

    def source(self) -> dict[str, str]:
        """Where a scene came from, as `Store.write_part` records it (source_layout, source_path)."""
        return {"source_layout": self.layout, "source_path": str(self.root)}


def prefetch_frames(
    reader: ScanReader, records: list[FrameRecord], workers: int, ahead: int
) -> Iterator[tuple[FrameRecord, Frame | FrameError]]:
    """Each record with its decoded frame (or the FrameError decoding it raised), in order, `ahead` of
    the consumer, decoded by `workers` threads (image decoding releases the GIL: it overlaps the
    consumer's work)."""
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        pending: list[tuple[FrameRecord, Future[Frame]]] = []
        it = iter(records)
        for record in it:
            pending.append((record, pool.submit(reader.load, record)))
            if len(pending) >= ahead:
                break
        while pending:
            record, future = pending.pop(0)
            nxt = next(it, None)
            if nxt is not None:
                pending.append((nxt, pool.submit(reader.load, nxt)))
            try:
                yield record, future.result()
            except FrameError as exc:
                yield record, exc


def _load_in_turn(
    reader: ScanReader, records: list[FrameRecord]
) -> Iterator[tuple[FrameRecord, Frame | FrameError]]:
    for record in records:
        try:
            yield record, reader.load(record)
        except FrameError as exc:
            yield record, exc


def iter_frames(
    reader: ScanReader,
    on_error: OnError = "fail",
    report: ScanReport | None = None,
    records: list[FrameRecord] | None = None,
    read_ahead: int = 0,
) -> Iterator[Frame]:
    """Decoded frames of `reader` (or of `records`, a subset) under the error policy; `read_ahead` > 0:
    that many frames decoded ahead by one background thread (prefetch_frames)."""
    if on_error not in ("fail", "skip"):
        raise ValueError(f"on_error must be 'fail' or 'skip', got {on_error!r}")
    if report is not None:
        report.invalid_poses = list(reader.invalid_poses)
    chosen = reader.records if records is None else records
    loads = (
        prefetch_frames(reader, chosen, 1, read_ahead) if read_ahead > 0 else _load_in_turn(reader, chosen)
    )
    for record, frame in loads:
        if isinstance(frame, FrameError):
            if on_error == "fail":
                raise frame
            if report is not None:
                report.failed.append((record.frame_id, str(frame)))
            continue
        if report is not None:
            report.frames_read += 1
        yield frame
