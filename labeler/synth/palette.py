"""Named colours of the synthetic rooms. The stub CLIP bundle knows the same names, so that a text query
("red") and the crop of a red object meet in one embedding."""

from __future__ import annotations

import numpy as np

# name -> albedo RGB (0-255). Object colours are saturated and far apart in chromaticity.
OBJECT_COLORS: dict[str, tuple[int, int, int]] = {
    "red": (205, 35, 35),
    "green": (40, 165, 45),
    "blue": (35, 70, 210),
    "yellow": (225, 205, 35),
    "purple": (135, 45, 180),
    "orange": (235, 125, 25),
    "cyan": (25, 185, 195),
    "pink": (235, 105, 175),
}
# Room surfaces: low saturation, told apart from objects by chroma.
SURFACE_COLORS: dict[str, tuple[int, int, int]] = {
    "white": (215, 213, 208),
    "gray": (115, 115, 118),
}
ALL_COLORS: dict[str, tuple[int, int, int]] = {**OBJECT_COLORS, **SURFACE_COLORS}
COLOR_NAMES: list[str] = list(ALL_COLORS)


def color_table() -> np.ndarray:
    """[K, 3] float32 albedos in 0-1, rows in COLOR_NAMES order."""
    return np.array([ALL_COLORS[n] for n in COLOR_NAMES], dtype=np.float32) / 255.0
