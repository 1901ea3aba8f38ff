"""The labeler's thresholds in one place: labeler/configs/label.json, a user's --config file on top,
then --set key=value overrides (dotted keys reach into "amg")."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any

from labeler.amg import AmgConfig


@dataclass(frozen=True)
class LabelConfig:
    amg: AmgConfig = field(default_factory=AmgConfig)
    min_segment_pixels: int = 100  # segments left with fewer painted pixels are dropped
    crop_margin: float = 0.1  # CLIP crop = segment box grown by this share of its size
    clip_batch: int = 32
    max_side: int = 640  # labeling resolution: colour resized so its longer side is at most this (0 = as is)
    prefetch: int = 4  # frames decoded ahead in background threads

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _merge(base: dict[str, Any], update: dict[str, Any], where: str) -> dict[str, Any]:
    out = dict(base)
    for key, value in update.items():
        if key not in base:
            raise ValueError(f"{where}: unknown setting {key!r} (known: {', '.join(sorted(base))})")
        out[key] = _merge(base[key], value, f"{where}.{key}") if isinstance(base[key], dict) else value
    return out


def _parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def load_label_config(
    path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()
) -> LabelConfig:
    """Defaults from the packaged label.json, then the file at `path`, then "key=value" overrides."""
    data = json.loads(resources.files("labeler").joinpath("configs/label.json").read_text())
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
        data = _merge(data, nested, f"--set {key}")
    amg_names = {f.name for f in fields(AmgConfig)}
    return LabelConfig(amg=AmgConfig(**{k: v for k, v in data.pop("amg").items() if k in amg_names}), **data)
