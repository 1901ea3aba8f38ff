"""Answer text queries on a scene of a store, or on any coloured point cloud file, through the Python API
(inference.api) and write what `liftgs-query` promises: DIR/answers.json (`QueryReport`: per query score,
mask row, point count, the highest point probability, no-match flag, axis-aligned box; a mask with no
point above 0.5 is an empty answer, printed as one), DIR/masks.npz ("masks": [queries, points] bool over
the cloud's points: a scene's fused points in store order, a file's points voxelised; "probabilities": the
chosen slots' point probabilities, float32), DIR/<k>_<query>.ply (the points, the mask highlighted) and,
for a store scene, DIR/<k>_<query>.png (input points | 3D mask | rendered RGB | rendered mask, from a
labeled frame's pose), with the latency split into load (checkpoint, bundle, cloud), the text tower,
encode (sparse-conv encoder + Gaussian head, once per cloud) and decode (grounding decoder)."""

from __future__ import annotations

import json
import re
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from liftgs.inference.api import Answer, Cloud, load, read_cloud, store_cloud
from liftgs.inference.cleanup import COMPONENT_RADIUS
from liftgs.inference.figure import HIGHLIGHT, query_panels
from liftgs.schemas.frame import scale_intrinsics
from liftgs.schemas.ply import write_ply
from liftgs.schemas.store import Store


def slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")[:40] or "query"


@dataclass(frozen=True)
class AnswerRecord:
    """One query's line of answers.json: box_min / box_max [3] metres (None for an empty mask), the
    files written for it (png None without a labeled frame to draw from)."""

    query: str
    score: float
    mask_index: int
    points: int
    max_probability: float
    no_match: bool
    box_min: list[float] | None
    box_max: list[float] | None
    ply: str
    png: str | None


@dataclass(frozen=True)
class Latency:
    """Seconds: load (checkpoint, bundle, cloud), the text tower, encode (once per cloud), decode."""

    load_s: float
    text_s: float
    encode_s: float
    decode_s: float


@dataclass(frozen=True)
class QueryReport:
    """answers.json: the cloud asked (scene name, or None for a --cloud file; source names either), its
    point count, the checkpoint's step, the cleanup radius, the latency and one record per query;
    gaussians: the 3DGS PLY written, if any; voxel_note: how a cloud fused at another voxel size than the
    model's was re-binned (--rebin), None when the sizes agree."""

    scene: str | None
    source: str
    points: int
    checkpoint_step: int
    component_radius: float
    latency: Latency
    answers: list[AnswerRecord]
    gaussians: str | None = None
    voxel_note: str | None = None

    def write(self, path: Path) -> None:
        path.write_text(json.dumps(asdict(self), indent=2))

    @classmethod
    def read(cls, path: Path) -> QueryReport:
        data = json.loads(Path(path).read_text())
        latency = Latency(**data.pop("latency"))
        answers = [AnswerRecord(**a) for a in data.pop("answers")]
        return cls(**data, latency=latency, answers=answers)


def answer_queries(
    ckpt: str | Path,
    clip_dir: str | Path,
    store: str | Path | None,
    scene: str | None,
    queries: list[str],
    out: str | Path,
    *,
    cloud_file: str | Path | None = None,
    cloud_scale: float = 1.0,
    gaussians: str | Path | None = None,
    tokens: bool = False,
    frame: int = 0,
    width: int = 320,
    device: str = "auto",
    component_radius: float = COMPONENT_RADIUS,
    rebin: bool = False,
) -> QueryReport:
    """Answer `queries` on a store's `scene` (or on `cloud_file`, any coloured point cloud open3d reads,
    its coordinates times `cloud_scale` in metres) with the run's model and write the answers into `out`
    (and the predicted Gaussians as a 3DGS PLY to `gaussians`); returns what answers.json holds. Each mask
    keeps its largest piece of points linked within `component_radius` metres (0: every fragment). A
    store scene fused at another voxel size than the model's is refused unless `rebin` (Model.encode).
    Raises RunError, BundleError, StoreError, CloudError, DeviceError or ValueError before anything is
    written."""
    if (cloud_file is None) == (store is None or scene is None):
        raise ValueError(
            "ask either a store scene (--store and --scene) or a --cloud file, not both or neither"
        )
    t0 = time.perf_counter()
    model = load(ckpt, clip_dir, device)
    if cloud_file is not None:
        cloud, view = read_cloud(cloud_file, model.voxel, scale=cloud_scale), None
    else:
        opened = Store.open(store, read_only=True)
        cloud = store_cloud(opened, scene)
        view = _figure_view(opened, scene, frame, width)
    t1 = time.perf_counter()
    encoded = model.encode(cloud, rebin=rebin)
    answers = model.ask(encoded, queries, tokens=tokens, component_radius=component_radius)
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    records = [
        _write_answer(out_dir, f"{k:02d}_{slug(a.text)}", cloud, a, view, answers.output.gaussians)
        for k, a in enumerate(answers)
    ]
    np.savez_compressed(
        out_dir / "masks.npz",
        masks=np.stack([a.mask for a in answers]),
        probabilities=np.stack([a.probabilities for a in answers]).astype(np.float32),
    )
    if gaussians is not None:
        model.write_gaussians(encoded, gaussians)
    latency = Latency(
        round(t1 - t0, 4), round(answers.text_s, 4), round(encoded.encode_s, 4), round(answers.decode_s, 4)
    )
    report = QueryReport(
        scene,
        cloud.source,
        len(cloud.xyz),
        model.step,
        component_radius,
        latency,
        records,
        None if gaussians is None else str(gaussians),
        encoded.voxel_note,
    )
    report.write(out_dir / "answers.json")
    return report


def _figure_view(store: Store, scene: str, frame: int, width: int):
    """(cam_to_world [4,4], K [3,3], width, height) of a labeled frame scaled to `width` pixels, or None
    when the scene has no labeled frame."""
    reader = store.scene(scene)
    if not (reader.has("labels") and reader.num_frames):
        return None
    stored = reader.frame(min(frame, reader.num_frames - 1))
    h0, w0 = stored.color.shape[:2]
    height = round(width * h0 / w0)
    return stored.cam_to_world, scale_intrinsics(stored.K_color, (w0, h0), (width, height)), width, height


def _write_answer(out_dir: Path, name: str, cloud: Cloud, answer: Answer, view, gaussians) -> AnswerRecord:
    """NAME.ply (the cloud, the mask highlighted) and, with a view, NAME.png (input points | 3D mask |
    rendered RGB | rendered mask); the answer's line of answers.json."""
    colours = np.where(answer.mask[:, None], (HIGHLIGHT * 255).astype(np.uint8), cloud.rgb // 2)
    write_ply(out_dir / f"{name}.ply", cloud.xyz, colours.astype(np.uint8))
    if view:
        panel = query_panels(cloud.xyz, cloud.rgb, gaussians, answer.probabilities, *view)
        cv2.imwrite(str(out_dir / f"{name}.png"), cv2.cvtColor(panel, cv2.COLOR_RGB2BGR))
    box = [None, None]
    if answer.box_min is not None:
        box = [np.asarray(b, np.float64).round(3).tolist() for b in (answer.box_min, answer.box_max)]
    return AnswerRecord(
        answer.text,
        round(answer.score, 6),
        answer.mask_index,
        int(answer.mask.sum()),
        round(float(answer.probabilities.max(initial=0.0)), 6),
        answer.no_match,
        *box,
        f"{name}.ply",
        f"{name}.png" if view else None,
    )


def answer_lines(report: QueryReport, out: str | Path) -> list[str]:
    """What liftgs-query prints of a report: the voxel note if any, one line per answer, the latency."""
    lines = [report.voxel_note] if report.voxel_note else []
    lines += [
        f"{r.query!r}: score {r.score:.3f}, {r.points} points, box {r.box_min} - {r.box_max}"
        if r.points
        else f"{r.query!r}: score {r.score:.3f}, empty mask: no point above probability 0.5 (highest "
        f"{r.max_probability:.3f}), the model found nothing for it"
        for r in report.answers
    ]
    latency = report.latency
    lines.append(
        f"latency: load {latency.load_s:.3f} s, text tower {latency.text_s:.3f} s, encode (sparse-conv "
        f"encoder + Gaussian head) {latency.encode_s:.3f} s, decode (grounding decoder, "
        f"{len(report.answers)} queries) {latency.decode_s:.3f} s; wrote {Path(out) / 'answers.json'}"
    )
    if report.gaussians:
        lines.append(f"Gaussians of the encoded cloud (3DGS PLY): {report.gaussians}")
    return lines
