"""Scan readers: one `Frame` iterator for every supported layout (docs/DESIGN.md, "Scan readers").

reader = open_scan("scans/scene0000_00")          # layout auto-detected, or layout="scannet"
for frame in iter_frames(reader, on_error="skip", report=report): ...
"""

from __future__ import annotations

from pathlib import Path

from liftgs.labeler.scans import scannet, sevenscenes, tum
from liftgs.labeler.scans.base import (
    FrameRecord,
    OnError,
    ScanError,
    ScanReader,
    ScanReport,
    iter_frames,
    natural_key,
    prefetch_frames,
)
from liftgs.labeler.scans.images import FrameError
from liftgs.labeler.scans.scannet import ScanNetReader
from liftgs.labeler.scans.sevenscenes import SevenScenesReader
from liftgs.labeler.scans.tum import TumReader

LAYOUTS: dict[str, tuple[type[ScanReader], object]] = {
    "scannet": (ScanNetReader, scannet.looks_like),
    "7scenes": (SevenScenesReader, sevenscenes.looks_like),
    "tum": (TumReader, tum.looks_like),
}


def detect_layout(root: Path) -> str | None:
    """The layout of a scan folder, or None when it matches none."""
    for name, (_, looks_like) in LAYOUTS.items():
        if looks_like(root):  # type: ignore[operator]
            return name
    return None


def open_scan(root: str | Path, layout: str | None = None) -> ScanReader:
    """A reader for one scan folder; `layout` overrides detection."""
    root = Path(root)
    if not root.is_dir():
        raise ScanError(f"{root}: not a folder")
    layout = layout or detect_layout(root)
    if layout is None:
        raise ScanError(
            f"{root}: no supported scan layout found (expected ScanNet color/ depth/ pose/, "
            "7-Scenes frame-*.depth.png, or TUM rgb.txt + depth.txt)"
        )
    if layout not in LAYOUTS:
        raise ScanError(f"unknown layout {layout!r}; expected one of {sorted(LAYOUTS)}")
    return LAYOUTS[layout][0](root)


def find_scans(paths: list[str | Path], layout: str | None = None) -> list[Path]:
    """Scan folders among `paths`: each path is a scan, or a parent whose direct children are scans.

    Sorted by name; raises ScanError for a path that holds no scan.
    """
    found: list[Path] = []
    for p in map(Path, paths):
        if not p.is_dir():
            raise ScanError(f"{p}: not a folder")
        if layout or detect_layout(p):
            found.append(p)
            continue
        children = sorted(
            (c for c in p.iterdir() if c.is_dir() and detect_layout(c)), key=lambda c: natural_key(c.name)
        )
        if not children:
            raise ScanError(f"{p}: neither a scan folder nor a folder of scans")
        found += children
    return sorted(dict.fromkeys(found), key=lambda c: natural_key(c.name))


__all__ = [
    "LAYOUTS",
    "FrameError",
    "FrameRecord",
    "OnError",
    "ScanError",
    "ScanNetReader",
    "ScanReader",
    "ScanReport",
    "SevenScenesReader",
    "TumReader",
    "detect_layout",
    "find_scans",
    "iter_frames",
    "open_scan",
    "prefetch_frames",
]
