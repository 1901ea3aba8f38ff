"""Named colours of the synthetic rooms. The stub CLIP bundle knows the same names, so that a text query
("red") and the crop of a red object meet in one embedding."""

from __future__ import annotations

import numpy as np

# name -> albedo RGB (0-255). Twelve saturated object hues about 30 degrees apart; every pair of colours
# here (surfaces included) is at least 0.35 apart in chromaticity (3 rgb / sum), the stub SAM's cue.
OBJECT_COLORS: dict[str, tuple[int, int, int]] = {
    "red": (205, 35, 35),
    "orange": (235, 125, 25),
    "yellow": (225, 205, 35),
    "lime": (140, 210, 30),
    "green": (40, 165, 45),
    "teal": (15, 160, 110),
    "cyan": (25, 185, 195),
    "azure": (30, 125, 225),
    "blue": (35, 70, 210),
    "purple": (135, 45, 180),
    "magenta": (205, 30, 190),
    "pink": (235, 105, 175),
}
# Room surfaces: low saturation, each of its own tint (ceiling white, walls blue-gray, floor brown), so
# that a colour-region segmenter separates them from each other as well as from the objects.
SURFACE_COLORS: dict[str, tuple[int, int, int]] = {
    "white": (215, 213, 208),
    "gray": (140, 165, 220),
    "brown": (150, 110, 80),
}
ALL_COLORS: dict[str, tuple[int, int, int]] = {**OBJECT_COLORS, **SURFACE_COLORS}
COLOR_NAMES: list[str] = list(ALL_COLORS)


def color_table() -> np.ndarray:
    """[K, 3] float32 albedos in 0-1, rows in COLOR_NAMES order."""
    return np.array([ALL_COLORS[n] for n in COLOR_NAMES], dtype=np.float32) / 255.0
