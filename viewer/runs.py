"""A training run as the viewer shows it: the loss curves of RUN/scalars.csv and RUN/previews/*.png."""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np


class RunFolderError(ValueError):
    """A --run folder without what liftgs-train writes."""


@dataclass(frozen=True)
class RunCurves:
    """steps [K] float64 and per scalar column its values [K] float64 (nan where a row has none)."""

    steps: np.ndarray
    columns: dict[str, np.ndarray]


def read_scalars(run: str | Path) -> RunCurves:
    """RUN/scalars.csv (step, lr, losses..., total) -> curves; a clear error naming the file otherwise."""
    path = Path(run) / "scalars.csv"
    try:
        with path.open(newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as exc:
        raise RunFolderError(
            f"{path}: cannot read the run's scalars ({exc}); expected a liftgs-train run"
        ) from None
    if not rows or "step" not in rows[0]:
        raise RunFolderError(f"{path}: expected a CSV with a 'step' column and one row per logged step")

    def value(text: str | None) -> float:
        try:
            return float(text) if text not in (None, "") else float("nan")
        except ValueError:
            return float("nan")

    steps = np.array([value(r["step"]) for r in rows])
    names = [c for c in rows[0] if c != "step"]
    return RunCurves(steps, {c: np.array([value(r.get(c)) for r in rows]) for c in names})


def preview_images(run: str | Path) -> list[Path]:
    """RUN/previews/*.png sorted by name (step_000120.png ...); [] when there are none."""
    folder = Path(run) / "previews"
    return sorted(folder.glob("*.png")) if folder.is_dir() else []
