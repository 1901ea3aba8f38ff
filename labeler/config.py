"""The labeler's thresholds in one place: labeler/configs/label.json, a user's --config file on top,
then --set key=value overrides (dotted keys reach into "amg" and "caption")."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any

from liftgs.labeler.amg import AmgConfig
from liftgs.schemas.captions import CaptionConfig


@dataclass(frozen=True)
class LabelConfig:
    amg: AmgConfig = field(default_factory=AmgConfig)
    caption: CaptionConfig = field(default_factory=CaptionConfig)  # used with --captioner only
    min_segment_pixels: int = 100  # segments left with fewer painted pixels are dropped
    crop_margin: float = 0.1  # CLIP crop = segment box grown by this share of its size
    clip_batch: int = 32
    max_side: int = 640  # labeling resolution: colour resized so its longer side is at most this (0 = as is)
    prefetch: int = 4  # frames decoded ahead in background threads

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# the range every numeric setting must lie in (inclusive); None: unbounded on that side
RANGES: dict[str, tuple[float | None, float | None]] = {
    "amg.points_per_side": (1, None),
    "amg.points_per_batch": (1, None),
    "amg.pred_iou_thresh": (0, 1),
    "amg.sam2_pred_iou_thresh": (0, 1),
    "amg.stability_score_thresh": (0, 1),
    "amg.stability_score_offset": (0, None),
    "amg.box_nms_thresh": (0, 1),
    "amg.crop_n_layers": (0, None),
    "amg.crop_nms_thresh": (0, 1),
    "amg.crop_overlap_ratio": (0, 1),
    "amg.crop_n_points_downscale_factor": (1, None),
    "amg.min_mask_region_area": (0, None),
    "amg.mask_threshold": (None, None),
    "min_segment_pixels": (0, None),
    "crop_margin": (0, None),
    "clip_batch": (1, None),
    "max_side": (0, None),
    "prefetch": (1, None),
    "caption.context": (0, None),
    "caption.side": (16, None),
    "caption.highlight_alpha": (0, 1),
    "caption.box_px": (1, None),
    "caption.max_tokens": (1, None),
    "caption.max_chars": (1, None),
    "caption.beams": (1, None),
}


def _merge(base: dict[str, Any], update: dict[str, Any], source: str, prefix: str = "") -> dict[str, Any]:
    """`update` over `base`; every key must exist and every value have its default's type and range.
    `source` (a file, "--set") and the dotted key name the setting in errors."""
    if not isinstance(update, dict):
        raise ValueError(
            f"{source}: {prefix.rstrip('.') or 'the config'} must be a JSON object, got {update!r}"
        )
    out = dict(base)
    for key, value in update.items():
        name = f"{prefix}{key}"
        if key not in base:
            raise ValueError(f"{source}: unknown setting {name!r} (known: {', '.join(sorted(base))})")
        if isinstance(base[key], dict):
            out[key] = _merge(base[key], value, source, f"{name}.")
        else:
            out[key] = _checked(name, value, base[key], source)
    return out


def _checked(name: str, value: Any, default: Any, source: str) -> Any:
    """value, when it has the type of `default` (an int for an int, a number for a float) and lies in
    RANGES[name]; otherwise a ValueError naming the setting and what was expected."""
    if isinstance(default, bool) or not isinstance(default, int | float):
        return value
    is_int = isinstance(value, int) and not isinstance(value, bool)
    if isinstance(default, int) and not is_int:
        raise ValueError(f"{source}: {name} must be an integer, got {value!r}")
    if isinstance(default, float) and not (is_int or isinstance(value, float)):
        raise ValueError(f"{source}: {name} must be a number, got {value!r}")
    lo, hi = RANGES.get(name, (None, None))
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        bounds = f">= {lo}" if hi is None else f"in [{lo}, {hi}]" if lo is not None else f"<= {hi}"
        raise ValueError(f"{source}: {name} must be {bounds}, got {value!r}")
    return value


def _parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def load_label_config(
    path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()
) -> LabelConfig:
    """Defaults from the packaged label.json, then the file at `path`, then "key=value" overrides."""
    data = json.loads(resources.files("liftgs.labeler").joinpath("configs/label.json").read_text())
    if path is not None:
        try:
            user = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"{path}: cannot read the config: {exc}") from None
        data = _merge(data, user, str(path))
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--set {item!r}: expected key=value")
        nested: dict[str, Any] = {}
        cursor = nested
        parts = key.split(".")
        for part in parts[:-1]:
            cursor = cursor.setdefault(part, {})
        cursor[parts[-1]] = _parse_value(value)
        data = _merge(data, nested, "--set")
    amg_names = {f.name for f in fields(AmgConfig)}
    amg = AmgConfig(**{k: v for k, v in data.pop("amg").items() if k in amg_names})
    caption = dict(data.pop("caption"))
    for key in ("highlight_rgb", "box_rgb"):
        value = caption[key]
        if not (
            isinstance(value, list | tuple) and len(value) == 3 and all(0 <= int(v) <= 255 for v in value)
        ):
            raise ValueError(f"caption.{key} must be three integers in [0, 255], got {value!r}")
        caption[key] = tuple(int(v) for v in value)
    return LabelConfig(amg=amg, caption=CaptionConfig(**caption), **data)
