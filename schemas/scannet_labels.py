"""ScanNet's label table (`scannetv2-labels.combined.tsv`, shipped with the dataset): raw category ids, as
`label-filt/` images hold them, or raw category names, as `<scene>.aggregation.json` and ScanRefer hold
them, to a benchmark's ids (`nyu40id` for ScanNet20, or another column).

    label_map = read_label_map("scannetv2-labels.combined.tsv")        # column "nyu40id"
    reader.label_map = label_map                                        # frames then carry mapped labels
    label_map.by_name["office chair"]                                   # 5

A raw id or name the table does not list, or lists without a value in the column, maps to 0 (void).
"""

from __future__ import annotations

import csv
import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from liftgs.schemas.provenance import LabelMapRecord

RAW_COLUMN = "id"
NAME_COLUMN = "raw_category"
DEFAULT_COLUMN = "nyu40id"


class LabelMapError(ValueError):
    """A label table that cannot be read; the message names the file and what was expected."""


@dataclass(frozen=True)
class LabelMap:
    """raw id -> mapped id, read from `path`'s `column`; `lut` [max raw id + 1] int32 (0 = void)."""

    path: Path
    column: str
    sha256: str
    lut: np.ndarray
    by_name: dict[str, int]  # raw_category -> mapped id

    def apply(self, raw: np.ndarray) -> np.ndarray:
        """raw label ids [h, w] (any int) -> mapped ids [h, w] int32; unknown ids -> 0."""
        raw = np.asarray(raw)
        inside = (raw >= 0) & (raw < len(self.lut))
        return np.where(inside, self.lut[np.clip(raw, 0, len(self.lut) - 1)], 0).astype(np.int32)

    def record(self) -> LabelMapRecord:
        """What a points part's provenance records of this table (schemas.provenance)."""
        return LabelMapRecord(str(self.path), self.sha256, self.column)


def read_label_map(path: str | Path, column: str = DEFAULT_COLUMN) -> LabelMap:
    """The table at `path` (tab-separated, a header row naming `id` and `column`)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise LabelMapError(f"{path}: cannot read the label table: {exc}") from None
    rows = list(csv.reader(data.decode("utf-8", errors="replace").splitlines(), delimiter="\t"))
    if not rows or RAW_COLUMN not in rows[0] or column not in rows[0]:
        found = rows[0][:8] if rows else []
        raise LabelMapError(
            f"{path}: expected a tab-separated table whose header names {RAW_COLUMN!r} and {column!r} "
            f"(ScanNet's scannetv2-labels.combined.tsv); found columns {found}"
        )
    raw_at, mapped_at = rows[0].index(RAW_COLUMN), rows[0].index(column)
    name_at = rows[0].index(NAME_COLUMN) if NAME_COLUMN in rows[0] else None
    table: dict[int, int] = {}
    by_name: dict[str, int] = {}
    for number, row in enumerate(rows[1:], 2):
        if not row or not any(cell.strip() for cell in row):
            continue
        try:
            raw = int(row[raw_at])
            value = row[mapped_at].strip() if mapped_at < len(row) else ""
            table[raw] = int(value) if value else 0
            if name_at is not None and name_at < len(row):
                by_name[row[name_at].strip()] = table[raw]
        except (IndexError, ValueError):
            raise LabelMapError(
                f"{path}:{number}: expected integers in columns {RAW_COLUMN!r} and {column!r}, got {row[:6]}"
            ) from None
    if not table:
        raise LabelMapError(f"{path}: no rows")
    lut = np.zeros(max(table) + 1, np.int32)
    for raw, value in table.items():
        if raw >= 0:
            lut[raw] = value
    return LabelMap(path, column, hashlib.sha256(data).hexdigest(), lut, by_name)
