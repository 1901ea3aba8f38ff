"""What each stage records with the part it commits (the part's "provenance" attribute), as typed records
with one writer (`to_json`) and one reader (`from_json`, through `SceneReader.points_provenance` and
`SceneReader.labels_provenance`).

- `PointsProvenance` (liftgs-fuse): the fusion options the cloud was fused with (`FuseOptions`, flat in
  the JSON; the voxel size is the one every model trained or asked on these points must use), the stage,
  the tool version, and the label table that mapped its ground-truth labels (`LabelMapRecord`).
- `LabelsProvenance` (liftgs-label): the label config and frame stride, every model file's SHA-256, the
  execution providers, each bundle's settings as the sessions ran them, and the captioner's identity and
  caption counts.

The JSON layout is the one stores have always been written with (a store written before these records
reads the same). A reader fills what an older store lacks with the defaults that applied then, and keeps
the top-level keys it does not know in `extra`, so a round trip through an older liftgs drops none of
them (a key added inside a record, such as the label map's, is not kept).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any

from liftgs.schemas import TOOL_VERSION
from liftgs.schemas.errors import StoreError

JSON = Any  # a value json.dumps writes
FUSION_VOXEL = 0.05  # metres: liftgs-fuse's default voxel size (and checkpoints' older than its record)


@dataclass(frozen=True)
class FuseOptions:
    """How depth is fused into a points part (labeler.fusion.fuse_scan; recorded in its provenance)."""

    voxel: float = FUSION_VOXEL  # metres
    frame_stride: int = 1
    depth_min: float = 0.1  # metres
    depth_max: float = 6.0
    window: int = 0  # frames per training window; 0 = no windows
    window_stride: int = 0  # 0 = window // 2
    min_visible: float = 0.1
    min_coverage: float = 0.8
    depth_tolerance: float = 0.1  # metres: a point agrees with a depth pixel within this
    visibility_step: int = 4  # the visibility test samples every k-th depth pixel (memory per frame / k^2)


FUSE_KEYS = tuple(f.name for f in fields(FuseOptions))


@dataclass(frozen=True)
class LabelMapRecord:
    """The label table fusion mapped raw label ids with (schemas.scannet_labels.LabelMap): its file, the
    file's SHA-256 and the column the ids were mapped to."""

    file: str
    sha256: str
    column: str

    @classmethod
    def from_json(cls, value: dict[str, JSON]) -> LabelMapRecord:
        return cls(str(value.get("file", "")), str(value.get("sha256", "")), str(value.get("column", "")))


@dataclass(frozen=True)
class PointsProvenance:
    """A points part's provenance: the options it was fused with, the stage, the tool version, the label
    table that mapped its ground truth, and keys a later liftgs wrote (`extra`)."""

    options: FuseOptions
    stage: str = "fuse"
    tool_version: str = TOOL_VERSION
    label_map: LabelMapRecord | None = None
    extra: dict[str, JSON] = field(default_factory=dict)

    @property
    def voxel(self) -> float:
        """The voxel size (metres) the cloud was fused at."""
        return self.options.voxel

    def to_json(self) -> dict[str, JSON]:
        out: dict[str, JSON] = {
            **asdict(self.options),
            "stage": self.stage,
            "tool_version": self.tool_version,
        }
        if self.label_map is not None:
            out["label_map"] = asdict(self.label_map)
        return {**out, **self.extra}

    @classmethod
    def from_json(cls, value: dict[str, JSON], where: str) -> PointsProvenance:
        """Read a points part's provenance; StoreError naming `where` when it has no positive voxel size
        (a cloud whose grid is unknown cannot be encoded at the right size)."""
        voxel = value.get("voxel")
        if isinstance(voxel, bool) or not isinstance(voxel, int | float) or voxel <= 0:
            raise StoreError(
                f"{where}: no fusion voxel size in the provenance (expected a positive 'voxel', as "
                f"liftgs-fuse records); found {voxel!r}"
            )
        options = FuseOptions(**{k: value[k] for k in FUSE_KEYS if k in value})
        label_map = value.get("label_map")
        known = {*FUSE_KEYS, "stage", "tool_version", "label_map"}
        return cls(
            options,
            str(value.get("stage", "fuse")),
            str(value.get("tool_version", "")),
            LabelMapRecord.from_json(label_map) if isinstance(label_map, dict) else None,
            {k: v for k, v in value.items() if k not in known},
        )


@dataclass(frozen=True)
class LabelsProvenance:
    """A labels part's provenance: what labeled it and how (see the module docstring)."""

    config: dict[str, JSON] = field(default_factory=dict)  # labeler.config.LabelConfig.to_dict()
    frame_stride: int = 1
    models: dict[str, dict[str, str]] | None = None  # bundle -> {file inside it: SHA-256}
    providers: str | None = None  # onnxruntime execution providers
    bundles: dict[str, dict[str, JSON]] | None = None  # bundle -> settings as run (bundle.json's form)
    captioner: dict[str, JSON] | None = None  # identity (kind, folder or URL, hashes) and caption counts
    stage: str = "label"
    tool_version: str = TOOL_VERSION
    extra: dict[str, JSON] = field(default_factory=dict)

    def to_json(self) -> dict[str, JSON]:
        out: dict[str, JSON] = {
            "stage": self.stage,
            "tool_version": self.tool_version,
            "frame_stride": self.frame_stride,
            "config": self.config,
        }
        for key in ("models", "providers", "bundles", "captioner"):
            if getattr(self, key) is not None:
                out[key] = getattr(self, key)
        return {**out, **self.extra}

    @classmethod
    def from_json(cls, value: dict[str, JSON]) -> LabelsProvenance:
        known = {f.name for f in fields(cls)} - {"extra"}
        return cls(
            config=dict(value.get("config", {})),
            frame_stride=int(value.get("frame_stride", 1)),
            models=value.get("models"),
            providers=value.get("providers"),
            bundles=value.get("bundles"),
            captioner=value.get("captioner"),
            stage=str(value.get("stage", "label")),
            tool_version=str(value.get("tool_version", "")),
            extra={k: v for k, v in value.items() if k not in known},
        )
