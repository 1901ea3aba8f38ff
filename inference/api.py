"""The Python API (re-exported as `liftgs.load`, `liftgs.read_cloud`, ...): load a run once, encode a
cloud once, ask any number of texts against it, write its Gaussians as a 3DGS PLY.

    import liftgs
    model = liftgs.load("demo-out/run", clip="demo-out/bundles/clip", device="cpu")
    cloud = liftgs.read_cloud("room.ply", voxel=model.voxel)     # or liftgs.store_cloud(store, scene)
    encoded = model.encode(cloud)                                # or model.encode(xyz, rgb)
    for answer in model.ask(encoded, ["the red chair", "the lamp"]):
        print(answer.text, answer.score, answer.no_match, answer.box_min, answer.box_max)

Clouds from other tools (a robot's mapper, open3d, a ScanNet mesh's vertices) are voxelised at the
checkpoint's voxel size by the rule fusion builds store clouds with (`schemas.voxel`), so the model sees
them as it saw its training scenes. Every error is an exception naming the file or the argument and what
was expected; nothing here prints."""

from __future__ import annotations

import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

from liftgs.inference.cleanup import COMPONENT_RADIUS
from liftgs.inference.query import (
    EncodedCloud,
    QueryAnswer,
    answer_encoded,
    embed_queries,
    encode_cloud,
    load_model,
)
from liftgs.inference.query import RunError as RunError  # re-exported: liftgs.RunError
from liftgs.schemas.bundles import BundleError
from liftgs.schemas.ply import write_gaussian_ply
from liftgs.schemas.store import Store, StoreError
from liftgs.schemas.text_tower import ClipTextTower
from liftgs.schemas.voxel import VoxelMismatchError, check_voxel, cloud_points, voxelize
from liftgs.trainer.checkpoint import CheckpointMeta
from liftgs.trainer.devices import resolve_device, synchronize
from liftgs.trainer.model.gaussians import Gaussians
from liftgs.trainer.model.lift_gs import LiftGS, SampleOutput

# A scan in metres has surface points centimetres apart; a median nearest-neighbour spacing above this
# (in the file's units) means millimetres or centimetres (a 5 mm depth-camera spacing reads as 5 units).
MAX_METRE_SPACING = 0.5
_SPACING_SAMPLE = 20_000  # points the spacing is measured on (seeded sample; every point below it)


class CloudError(ValueError):
    """A point cloud that cannot be asked: unreadable, no colours, wrong shape or units."""


@dataclass(frozen=True)
class Cloud:
    """A point cloud as the model takes it: xyz [N,3] float32 metres, rgb [N,3] uint8, voxelised at
    `voxel` metres (one point per occupied voxel: the mean position and colour); source names where it
    came from (a file, `store:scene`, "arrays")."""

    xyz: np.ndarray
    rgb: np.ndarray
    voxel: float
    source: str = "arrays"


def prepare_cloud(
    xyz: np.ndarray, rgb: np.ndarray, voxel: float, *, scale: float = 1.0, source: str = "arrays"
) -> Cloud:
    """Any coloured cloud -> a `Cloud` at `voxel` metres. xyz [N,3] in the cloud's units (times `scale`
    gives metres), rgb [N,3] uint8 0-255 or float in [0,1]. Raises CloudError for wrong shapes, non-finite
    points, an empty cloud, or units that look like millimetres (median nearest-neighbour spacing above
    MAX_METRE_SPACING after scaling: pass scale=0.001 for millimetres)."""
    xyz = np.asarray(xyz)
    rgb = np.asarray(rgb)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or len(xyz) == 0:
        raise CloudError(f"{source}: expected points xyz of shape [N, 3] with N > 0, got {list(xyz.shape)}")
    if rgb.shape != xyz.shape:
        raise CloudError(f"{source}: expected colours rgb of shape {list(xyz.shape)}, got {list(rgb.shape)}")
    if not np.issubdtype(xyz.dtype, np.number) or not np.isfinite(xyz).all():
        raise CloudError(f"{source}: points must be finite numbers (found NaN, inf or a non-number)")
    if voxel <= 0 or scale <= 0:
        raise CloudError(f"{source}: voxel and scale must be positive, got voxel={voxel}, scale={scale}")
    if rgb.dtype != np.uint8:
        rgb = rgb.astype(np.float64)
        if rgb.min(initial=0) < 0 or rgb.max(initial=0) > 1:
            raise CloudError(f"{source}: float colours must lie in [0, 1] (uint8 colours: 0-255)")
        rgb = np.clip(np.rint(rgb * 255), 0, 255)
    metres = xyz.astype(np.float64) * scale
    spacing = median_spacing(metres)
    if spacing > MAX_METRE_SPACING:
        raise CloudError(
            f"{source}: points are a median {spacing:.3g} units apart and span "
            f"{np.ptp(metres, axis=0).max():.4g} units; a scan in metres has points centimetres apart, so "
            f"these look like millimetres or centimetres: scale them to metres (scale=0.001 for millimetres, "
            f"0.01 for centimetres; liftgs-query --cloud-scale)"
        )
    points, colours = cloud_points(voxelize(metres, rgb, voxel))
    return Cloud(points, colours, float(voxel), source)


def median_spacing(xyz: np.ndarray) -> float:
    """Median distance from a point to its nearest other point, over a seeded sample of at most
    _SPACING_SAMPLE points of xyz [N,3] (0 for a single point)."""
    if len(xyz) < 2:
        return 0.0
    sample = xyz
    if len(xyz) > _SPACING_SAMPLE:
        sample = xyz[np.random.default_rng(0).choice(len(xyz), _SPACING_SAMPLE, replace=False)]
    distances, _ = cKDTree(xyz).query(sample, k=2)
    return float(np.median(distances[:, 1]))


def read_cloud(path: str | Path, voxel: float, *, scale: float = 1.0) -> Cloud:
    """A coloured point cloud file (PLY, PCD, XYZRGB, PTS: whatever open3d's read_point_cloud reads; a
    mesh PLY gives its vertices) voxelised at `voxel` metres. Raises CloudError when the file is missing,
    unreadable, empty or has no colours, or its units look wrong (see prepare_cloud)."""
    import open3d as o3d  # a few hundred ms to import: only when a file is read

    path = Path(path)
    if not path.is_file():
        raise CloudError(f"{path}: no such file (expected a point cloud: .ply, .pcd, .xyzrgb, .pts)")
    cloud = o3d.io.read_point_cloud(str(path))
    if not cloud.has_points():
        raise CloudError(f"{path}: open3d read no points from it (expected a point cloud: .ply, .pcd, ...)")
    if not cloud.has_colors():
        raise CloudError(
            f"{path}: the points have no colours; the model needs RGB per point (a PLY with red, green, "
            f"blue vertex properties, or a .pcd / .xyzrgb with colours)"
        )
    return prepare_cloud(
        np.asarray(cloud.points), np.asarray(cloud.colors), voxel, scale=scale, source=str(path)
    )


def store_cloud(store: str | Path | Store, scene: str) -> Cloud:
    """A store scene's whole-scene cloud (chunk 0, as fused: no re-voxelising), at the fusion voxel size
    its points part records. Raises StoreError for a missing scene, a scene without points or provenance."""
    opened = store if isinstance(store, Store) else Store.open(store, read_only=True)
    reader = opened.scene(scene)
    if not reader.has("points"):
        raise StoreError(f"{opened.root}: scene {scene!r} has no points part; run liftgs-fuse first")
    chunk = reader.chunk(0)
    return Cloud(chunk.xyz, chunk.rgb, reader.points_provenance().voxel, f"{opened.root}:{scene}")


@dataclass(frozen=True)
class Encoded:
    """A cloud after the encoder: its Gaussians (one per point, torch on the model's device) and the
    per-point features the grounding decoder reads; encode_s the seconds it took; voxel_note what was
    done when the cloud was fused at another voxel size than the model's and re-binned (None if not)."""

    cloud: Cloud
    gaussians: Gaussians
    features: torch.Tensor
    encode_s: float
    voxel_note: str | None = None


@dataclass(frozen=True)
class Answer:
    """One text's answer over the encoded cloud's N points: mask [N] bool (largest connected piece of the
    points above probability 0.5), probabilities [N] float32 (the chosen mask's, before the cut), score
    (correspondence probability over the text's tokens), no_match (the model says the text is not in the
    scene: empty mask, or the no-match column beats the text), no_match_probability, box_min / box_max
    [3] float32 metres of the mask's points (None when empty), mask_index (the decoder slot chosen)."""

    text: str
    mask: np.ndarray
    probabilities: np.ndarray
    score: float
    no_match: bool
    no_match_probability: float
    box_min: np.ndarray | None
    box_max: np.ndarray | None
    mask_index: int


@dataclass(frozen=True)
class Answers(Sequence[Answer]):
    """The answers to one `ask`, in the order of its texts, with the seconds the text tower (text_s) and
    the grounding decoder (decode_s) took; `output` holds the decoder's raw masks and correspondence."""

    answers: tuple[Answer, ...]
    text_s: float
    decode_s: float
    output: SampleOutput

    def __getitem__(self, index):  # type: ignore[override]
        return self.answers[index]

    def __len__(self) -> int:
        return len(self.answers)

    def __iter__(self) -> Iterator[Answer]:
        return iter(self.answers)


def _answer(text: str, xyz: np.ndarray, raw: QueryAnswer) -> Answer:
    picked = xyz[raw.mask]
    box = (picked.min(0), picked.max(0)) if len(picked) else (None, None)
    return Answer(
        text, raw.mask, raw.probabilities, raw.score, raw.says_no_match, raw.no_match, *box, raw.mask_index
    )


class Model:
    """A trained run, loaded once (`liftgs.load`): `encode` clouds, `ask` texts, `write_gaussians`.
    voxel: the fusion voxel size (metres) it was trained on; step: its training step; device."""

    def __init__(
        self, model: LiftGS, clip: ClipTextTower, meta: CheckpointMeta, device: torch.device, run: Path
    ):
        self.network, self.clip, self.device, self.run = model, clip, device, run
        self.voxel, self.step, self.text_dim = meta.voxel, meta.step, meta.text_dim

    def encode(
        self, cloud: Cloud | np.ndarray, rgb: np.ndarray | None = None, *, rebin: bool = False
    ) -> Encoded:
        """A Cloud (read_cloud / store_cloud) or arrays xyz [N,3] metres + rgb [N,3] (voxelised here) ->
        the encoder's output. A cloud at another voxel size than the model's raises CloudError, unless
        `rebin`: then the encoder groups its points into the model's voxels (answers stay per point of
        the cloud) and Encoded.voxel_note says so (schemas.voxel.check_voxel)."""
        if not isinstance(cloud, Cloud):
            if rgb is None:
                raise CloudError("arrays: encode(xyz, rgb) needs the colours rgb [N, 3] beside the points")
            cloud = prepare_cloud(cloud, rgb, self.voxel)
        try:
            note = check_voxel(cloud.voxel, self.voxel, cloud.source, str(self.run), rebin=rebin)
        except VoxelMismatchError as exc:
            raise CloudError(str(exc)) from None
        start = time.perf_counter()
        encoded = encode_cloud(self.network, cloud.xyz, cloud.rgb)
        synchronize(self.device)
        return Encoded(cloud, encoded.gaussians, encoded.features, time.perf_counter() - start, note)

    def ask(
        self,
        encoded: Encoded,
        texts: Sequence[str],
        *,
        tokens: bool = False,
        component_radius: float = COMPONENT_RADIUS,
    ) -> Answers:
        """Answer `texts` (decoded together, as one query set) against an encoded cloud. tokens: attend to
        per-token text embeddings (CLIP exports that have them); component_radius: each mask keeps its
        largest piece of points linked within it (metres; 0 keeps every fragment)."""
        texts = list(texts)
        if not texts or not all(isinstance(t, str) and t.strip() for t in texts):
            raise ValueError(f"ask: expected one or more non-empty texts, got {texts!r}")
        start = time.perf_counter()
        text = embed_queries(self.clip, texts, per_token=tokens)
        if text.tokens.shape[1] != self.text_dim:
            raise BundleError(
                f"{self.clip.folder}: text embeddings have {text.tokens.shape[1]} dims, the model at "
                f"{self.run} was trained with {self.text_dim}"
            )
        text_s = time.perf_counter() - start
        start = time.perf_counter()
        cloud = EncodedCloud(encoded.gaussians, encoded.features)
        xyz = encoded.cloud.xyz
        output, raw = answer_encoded(self.network, cloud, text, xyz, component_radius)
        answers = tuple(_answer(t, xyz, a) for t, a in zip(texts, raw, strict=True))
        return Answers(answers, text_s, time.perf_counter() - start, output)

    def write_gaussians(self, encoded: Encoded, path: str | Path, sh_degree: int = 3) -> Path:
        """The encoded cloud's predicted Gaussians as a 3DGS PLY (schemas.ply.write_gaussian_ply: the
        reference implementation's layout, readable by splat viewers). Returns the path written."""
        g = encoded.gaussians
        arrays = [t.detach().float().cpu().numpy() for t in (g.means, g.quats, g.scales, g.opacities, g.rgb)]
        write_gaussian_ply(Path(path), *arrays, sh_degree=sh_degree)
        return Path(path)


def load(run: str | Path, clip: str | Path, device: str = "auto") -> Model:
    """A liftgs-train run folder (or its checkpoint.pt) and the CLIP bundle its stores were labeled with
    -> a Model on `device` ("auto": CUDA when available, "cpu", "cuda[:N]"). Raises RunError,
    BundleError or DeviceError."""
    dev = resolve_device(device)
    network, meta = load_model(Path(run), dev)
    return Model(network, ClipTextTower(clip), meta, dev, Path(run))
