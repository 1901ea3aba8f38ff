"""What `liftgs-eval` reports, typed: `InstanceReport` (OUT/instseg.json) and `ReferReport` (OUT/refer.json),
each written from the dataclass and read back through it (`read`, the one reader). The JSON keys are the
benchmarks' own ("AP50", "Acc@0.25"); a model's report names the checkpoint step, the cleanup radius and
any voxel re-binning, a report of prediction files names the files scored."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

BENCHMARK_CLASS_SETS = ("ScanNet20", "ScanNet200")


@dataclass(frozen=True)
class ClassAP:
    """AP averaged over IoU 0.50-0.90, AP at 0.5 and at 0.25; None where the class has no ground truth
    (left out of the means, as the benchmark's nanmean). For a split, AP is its mean (mAP)."""

    AP: float | None
    AP50: float | None
    AP25: float | None


@dataclass(frozen=True)
class Source:
    """Where a report's predictions came from: a model (checkpoint_step, component_radius: the cleanup
    radius in metres, voxel_notes: scenes re-binned with --rebin) or any method's files (pred, gt)."""

    checkpoint_step: int | None = None
    component_radius: float | None = None
    voxel_notes: list[str] = field(default_factory=list)
    pred: str | None = None
    gt: str | None = None


@dataclass(frozen=True)
class InstanceReport:
    """Open-vocabulary instance segmentation over `scenes`: mAP / AP50 / AP25, per class, per split of the
    class file (ScanNet200's head / common / tail), the class set's name (a benchmark's, or the scored
    names), and for a model where its benchmark prediction files went (scannet_pred)."""

    scenes: list[str]
    class_set: str
    mAP: float | None  # noqa: N815 (the benchmark's own name)
    AP50: float | None
    AP25: float | None
    classes: dict[str, ClassAP]
    source: Source
    splits: dict[str, ClassAP] = field(default_factory=dict)
    scannet_pred: dict[str, Any] | None = None
    task: str = "instseg"

    @property
    def benchmark_classes(self) -> bool:
        return self.class_set in BENCHMARK_CLASS_SETS

    def to_json(self) -> dict[str, Any]:
        data = asdict(self)
        data.update(data.pop("source"))
        data["splits"] = {name: _split_json(ap) for name, ap in self.splits.items()}
        return data

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> InstanceReport:
        data = dict(data)
        source = Source(**{k: data.pop(k) for k in list(data) if k in Source.__dataclass_fields__})
        classes = {name: ClassAP(**ap) for name, ap in data.pop("classes").items()}
        splits = {
            name: ClassAP(ap["mAP"], ap["AP50"], ap["AP25"]) for name, ap in data.pop("splits", {}).items()
        }
        return cls(**data, classes=classes, splits=splits, source=source)

    def write(self, out_dir: Path) -> Path:
        return _write(out_dir, self.task, self.to_json())

    @classmethod
    def read(cls, path: Path) -> InstanceReport:
        return cls.from_json(json.loads(Path(path).read_text()))


def _split_json(ap: ClassAP) -> dict[str, float | None]:
    return {"mAP": ap.AP, "AP50": ap.AP50, "AP25": ap.AP25}


@dataclass(frozen=True)
class Accuracy:
    """Acc@0.25 and Acc@0.5 (share of expressions whose box IoU reaches them; None when count is 0)."""

    acc25: float | None
    acc50: float | None
    count: int

    def to_json(self) -> dict[str, Any]:
        return {"Acc@0.25": self.acc25, "Acc@0.5": self.acc50, "count": self.count}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Accuracy:
        return cls(data["Acc@0.25"], data["Acc@0.5"], int(data["count"]))


REFER_SPLITS = ("overall", "unique", "multiple")  # ScanRefer's: every expression, unique / multiple class


@dataclass(frozen=True)
class ReferReport:
    """Referential grounding over `scenes`: Acc@k per ScanRefer split; axis_aligned: the scenes scored in
    ScanRefer's axis-aligned frame (a model's; None for files, always aligned); missing: expressions
    without a predicted box (files; scored IoU 0)."""

    scenes: list[str]
    splits: dict[str, Accuracy]
    source: Source
    axis_aligned: list[str] | None = None
    missing: int | None = None
    task: str = "refer"

    def to_json(self) -> dict[str, Any]:
        data: dict[str, Any] = {"task": self.task, "scenes": self.scenes}
        data |= {name: acc.to_json() for name, acc in self.splits.items()}
        data |= {"axis_aligned": self.axis_aligned, "missing": self.missing, **asdict(self.source)}
        return data

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> ReferReport:
        source = Source(**{k: data[k] for k in Source.__dataclass_fields__ if k in data})
        splits = {name: Accuracy.from_json(data[name]) for name in REFER_SPLITS if name in data}
        return cls(list(data["scenes"]), splits, source, data.get("axis_aligned"), data.get("missing"))

    def write(self, out_dir: Path) -> Path:
        return _write(out_dir, self.task, self.to_json())

    @classmethod
    def read(cls, path: Path) -> ReferReport:
        return cls.from_json(json.loads(Path(path).read_text()))


EvalReport = InstanceReport | ReferReport


def _write(out_dir: Path, task: str, data: dict[str, Any]) -> Path:
    """OUT/<task>.json, written whole (a temporary beside it, then a rename)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{task}.json"
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=2))
    tmp.replace(path)
    return path
