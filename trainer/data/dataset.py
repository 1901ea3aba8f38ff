"""Training samples streamed from one or more stores, never loading a whole store.

A sample is one training chunk's points and 1..V posed target views among the labeled frames that see the
chunk, with their pseudo-queries (trainer.data.views), augmented consistently (trainer.data.augment).
Points that none of the chunk's labeled frames sees are left out of the sample (`supervised_points`):
fusion may use frames that were not labeled, and such points would get no supervision at all. The
sample list is a cheap index (store, scene, chunk, frame) built from offsets only; the order, the rank and
worker split and the resumable position are trainer.data.stream's.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from liftgs.schemas.frame import points_agreeing_with_depth
from liftgs.schemas.layout import CHUNK_WINDOW
from liftgs.schemas.reader import SceneReader
from liftgs.schemas.store import Store, StoreError
from liftgs.trainer.data.augment import AugmentConfig, augment
from liftgs.trainer.data.batch import View, to_device
from liftgs.trainer.data.stream import SeededStream
from liftgs.trainer.data.views import QUERY_SOURCES, make_view, pick_queries


@dataclass(frozen=True)
class SampleRef:
    store: int
    scene: str
    chunk: int
    frame_row: int  # row in the scene's labels part of the first (primary) view


@dataclass
class Sample:
    """xyz [P,3] float32, rgb [P,3] uint8, V views, queries [S+A,F] float32 (the views' sampled segments,
    view after view, then A absent queries: DataConfig.absent_queries), where it came from and its place
    in the epoch order (epoch, index); features [S,F] float32: the S segments' CLIP image features (the
    feature loss's targets; equal to the first S queries unless DataConfig.query_source uses captions)."""

    xyz: torch.Tensor
    rgb: torch.Tensor
    views: list[View]
    queries: torch.Tensor
    ref: SampleRef
    index: tuple[int, int]
    features: torch.Tensor


PAPER_MIN_PIXELS, PAPER_RENDER_PIXELS = 1024, 512 * 512  # appendix A.1: segments of >= 1024 px at 512x512


@dataclass(frozen=True)
class DataConfig:
    width: int = 128
    height: int = 96
    views: int = 1  # target views per sample: the primary frame plus views - 1 others that see the chunk
    max_segments: int = 8  # per sample, shared out between its views
    min_pixels: int | None = None  # a segment's pixels at the render resolution to be a query; None: the
    # paper's 1024 px at 512x512 scaled to width x height (12 px at 64x48)
    augment: AugmentConfig | None = field(default_factory=AugmentConfig)  # None = off
    seed: int = 0
    query_source: str = "clip_image"  # pseudo-queries: "clip_image", "caption" or "both" (trainer.data.views)
    absent_queries: int = 0  # per sample, pseudo-queries of segments from other scenes that match nothing
    # here: they teach the model to answer no-match, which fine-tuning's and evaluation's absent category
    # names need (every pretraining query otherwise has its segment in view)
    absent_max_cosine: float = 0.9  # a segment this close to one of the scene's (image features): not absent
    absent_candidates: int = 1  # hard negatives: of this many candidates (each below absent_max_cosine)
    # keep the one closest to a segment of the scene, a near miss as evaluation's absent queries are

    def __post_init__(self) -> None:
        if self.query_source not in QUERY_SOURCES:
            raise ValueError(
                f"data.query_source {self.query_source!r}: expected one of {', '.join(QUERY_SOURCES)}"
            )
        if self.absent_queries < 0:
            raise ValueError(f"data.absent_queries must be >= 0, got {self.absent_queries}")
        if self.absent_candidates < 1:
            raise ValueError(f"data.absent_candidates must be >= 1, got {self.absent_candidates}")

    @property
    def segment_min_pixels(self) -> int:
        if self.min_pixels is not None:
            return self.min_pixels
        return max(1, round(PAPER_MIN_PIXELS / PAPER_RENDER_PIXELS * self.width * self.height))


def index_samples(stores: list[Store]) -> list[SampleRef]:
    """Every (training chunk, labeled frame that sees it) pair; window chunks when a scene has them, else
    its whole-scene chunk. Reads offsets and frame indices only."""
    refs = []
    for s, store in enumerate(stores):
        for name in store.scenes():
            scene = store.scene(name)
            if not (scene.has("labels") and scene.has("points")):
                continue
            labeled = {int(f): t for t, f in enumerate(scene.frame_indices)}
            kinds = scene.chunk_kinds
            chunks = [c for c in range(scene.num_chunks) if kinds[c] == CHUNK_WINDOW] or [0]
            for c in chunks:
                lo, hi = scene.chunk_frame_offsets[c], scene.chunk_frame_offsets[c + 1]
                frames = scene.array("points", "chunk_frames")[int(lo) : int(hi)]
                refs += [SampleRef(s, name, c, labeled[int(f)]) for f in frames if int(f) in labeled]
    return refs


def supervised_points(scene: SceneReader, chunk: int, xyz: np.ndarray) -> np.ndarray:
    """[P] bool over the chunk's points xyz [P,3]: seen by at least one labeled frame that the chunk lists
    (depth agreement within the fusion's depth tolerance, as fusion tests visibility)."""
    tolerance = scene.points_provenance().options.depth_tolerance
    lo, hi = scene.chunk_frame_offsets[chunk], scene.chunk_frame_offsets[chunk + 1]
    listed = {int(f) for f in scene.array("points", "chunk_frames")[int(lo) : int(hi)]}
    depth, K, pose = (scene.array("labels", f"frames/{n}") for n in ("depth", "K_depth", "cam_to_world"))
    seen = np.zeros(len(xyz), bool)
    for t, f in enumerate(scene.frame_indices):
        if int(f) in listed:
            world_to_cam = np.linalg.inv(np.asarray(pose[t], np.float64))
            seen |= points_agreeing_with_depth(
                xyz, np.asarray(depth[t]), np.asarray(K[t]), world_to_cam, tolerance
            )
    return seen


def voxel_size(stores: list[Store]) -> float:
    """The fusion voxel size (metres) of every scene with points in the stores, read from the points
    part's provenance: the encoder must voxelise at the size the clouds were fused at. A mix of sizes is
    refused (one model, one voxel grid)."""
    sizes: dict[float, list[str]] = {}
    for store in stores:
        for name in store.scenes():
            scene = store.scene(name)
            if not scene.has("points"):
                continue
            sizes.setdefault(scene.points_provenance().voxel, []).append(f"{store.root}:{name}")
    if not sizes:
        raise StoreError(f"{', '.join(str(s.root) for s in stores)}: no scene has a points part")
    if len(sizes) > 1:
        found = "; ".join(f"{v} m: {', '.join(names[:3])}" for v, names in sorted(sizes.items()))
        raise StoreError(f"the stores mix fusion voxel sizes ({found}); fuse every scene at one --voxel")
    return next(iter(sizes))


@dataclass(frozen=True)
class SegmentTable:
    """Every segment of a scene, frame after frame: features [U,F] (as stored), unit [U,F] float32 (the
    same, L2-normalised), captions [U,F] (caption text embeddings; None unless asked for and present),
    offsets [T+1] int64 (frame row t's segments are rows offsets[t]:offsets[t+1])."""

    features: np.ndarray
    unit: np.ndarray
    captions: np.ndarray | None
    offsets: np.ndarray

    @classmethod
    def read(cls, scene: SceneReader, captions: bool) -> SegmentTable:
        features = np.asarray(scene.array("labels", "segments/features")[:])
        unit = features.astype(np.float32)
        unit /= np.maximum(np.linalg.norm(unit, axis=1, keepdims=True), 1e-12)
        caption_features = None
        if captions and scene.has_captions:
            caption_features = np.asarray(scene.array("labels", "segments/caption_features")[:])
        return cls(features, unit, caption_features, scene.segment_offsets)


def _cached(cache: OrderedDict, key: tuple, size: int, make):
    """cache[key], made by make() when missing; the least recently used entry leaves beyond `size`."""
    if key not in cache:
        cache[key] = make()
        if len(cache) > size:
            cache.popitem(last=False)
    cache.move_to_end(key)
    return cache[key]


class StoreDataset(SeededStream):
    """Iterates (position, Sample) forever, epoch after epoch, from `start` = (epoch, samples taken)."""

    def __init__(
        self,
        stores: list[Store],
        config: DataConfig,
        rank: int = 0,
        world: int = 1,
        start: tuple[int, int] = (0, 0),
    ):
        super().__init__(config.seed, rank, world, start)
        self.stores, self.config = stores, config
        self.refs = index_samples(stores)
        self.check_split("the stores need scenes with both labels and points parts")
        # bounded caches, least recently used out: the readers keep their scenes' offsets and arrays open
        self._readers: OrderedDict[tuple[int, str], SceneReader] = OrderedDict()
        self._supervised: OrderedDict[tuple[int, str, int], np.ndarray] = OrderedDict()
        self._segment_tables: OrderedDict[tuple[int, str], SegmentTable] = OrderedDict()

    def scene(self, store: int, name: str) -> SceneReader:
        """The reader of a scene, opened once (the last 64 kept): a new reader reads its offsets again."""
        return _cached(self._readers, (store, name), 64, lambda: self.stores[store].scene(name))

    def supervised(self, ref: SampleRef, xyz: np.ndarray) -> np.ndarray:
        """supervised_points of the sample's chunk, computed once per chunk (the last 256 kept)."""
        return _cached(
            self._supervised,
            (ref.store, ref.scene, ref.chunk),
            256,
            lambda: supervised_points(self.scene(ref.store, ref.scene), ref.chunk, xyz),
        )

    def segment_table(self, store: int, name: str) -> SegmentTable:
        """Every segment's features of a scene, read once (the last 64 scenes kept)."""
        captions = self.config.query_source != "clip_image"
        return _cached(
            self._segment_tables,
            (store, name),
            64,
            lambda: SegmentTable.read(self.scene(store, name), captions),
        )

    def absent_queries(self, ref: SampleRef, rng: np.random.Generator) -> np.ndarray:
        """[A,F] float32, A <= config.absent_queries: queries (of config.query_source) of segments drawn
        from other scenes' labeled frames, each below config.absent_max_cosine (image features) to every
        segment of this scene; of config.absent_candidates such segments, the one most like a segment of
        this scene (a hard negative). At most 4 draws per candidate, so fewer when few are unlike this
        scene (none in a store of one scene)."""
        config = self.config
        own = self.segment_table(ref.store, ref.scene).unit
        found: list[np.ndarray] = []
        pool: list[tuple[float, np.ndarray]] = []  # (closeness to this scene, query [1,F])
        for _ in range(4 * config.absent_queries * config.absent_candidates):
            if len(found) == config.absent_queries:
                break
            other = self.refs[int(rng.integers(len(self.refs)))]
            if (other.store, other.scene) == (ref.store, ref.scene):
                continue
            table = self.segment_table(other.store, other.scene)
            lo, hi = (int(v) for v in table.offsets[other.frame_row : other.frame_row + 2])
            if hi == lo:
                continue
            chosen = rng.integers(hi - lo, size=1)
            feature = table.features[lo + chosen].astype(np.float32)
            direction = feature[0] / max(float(np.linalg.norm(feature[0])), 1e-12)
            closeness = float((own @ direction).max()) if len(own) else 0.0
            if closeness >= config.absent_max_cosine:
                continue
            captions = None if table.captions is None else table.captions[lo:hi]
            pool.append((closeness, pick_queries(captions, chosen, feature, config.query_source, rng)))
            if len(pool) == config.absent_candidates:
                found.append(max(pool, key=lambda c: c[0])[1])
                pool = []
        return np.concatenate(found) if found else np.zeros((0, own.shape[1]), np.float32)

    def view_rows(self, ref: SampleRef, rng: np.random.Generator) -> list[int]:
        """Label rows of the sample's views: the primary frame, then up to views - 1 other labeled frames
        that see the chunk, drawn at random."""
        if self.config.views == 1:
            return [ref.frame_row]
        scene = self.scene(ref.store, ref.scene)
        lo, hi = scene.chunk_frame_offsets[ref.chunk], scene.chunk_frame_offsets[ref.chunk + 1]
        labeled = {int(f): t for t, f in enumerate(scene.frame_indices)}
        seen = scene.array("points", "chunk_frames")[int(lo) : int(hi)]
        others = [labeled[int(f)] for f in seen if int(f) in labeled and labeled[int(f)] != ref.frame_row]
        return [ref.frame_row, *rng.permutation(others)[: self.config.views - 1].tolist()]

    def load(self, ref: SampleRef, epoch: int, index: int) -> Sample:
        config = self.config
        scene = self.scene(ref.store, ref.scene)
        chunk = scene.chunk(ref.chunk)
        keep = self.supervised(ref, chunk.xyz)
        keep = keep if keep.any() else np.ones_like(keep)  # depth that agrees nowhere: train on all points
        xyz, rgb = chunk.xyz[keep], chunk.rgb[keep]
        rng = np.random.default_rng([config.seed, epoch, index])
        rows = self.view_rows(ref, rng)
        views, features, queries = [], [], []
        for v, row in enumerate(rows):
            quota = config.max_segments // len(rows) + (v < config.max_segments % len(rows))
            view, image_features, query = make_view(
                scene.frame(row),
                scene.segments(row),
                config.width,
                config.height,
                max_segments=quota,
                min_pixels=config.segment_min_pixels,
                first_token=sum(len(q) for q in queries),
                rng=rng,
                points=xyz,
                query_source=config.query_source,
            )
            views.append(view)
            features.append(image_features)
            queries.append(query)
        if config.absent_queries:  # after the views' queries: no view's target refers to them
            queries.append(torch.from_numpy(self.absent_queries(ref, rng)))
        if config.augment is not None:
            xyz, rgb, views = augment(xyz, rgb, views, config.augment, rng)
        return Sample(
            torch.from_numpy(xyz),
            torch.from_numpy(rgb),
            views,
            torch.cat(queries),
            ref,
            (epoch, index),
            torch.cat(features),
        )


@dataclass
class Batch:
    """B samples collated offset-style: xyz [P,3] and rgb [P,3] concatenated, offsets [B+1] cumulative
    point counts, per-sample queries and views, and the bank [U,F] of every sampled segment's CLIP image
    feature in the batch (the feature loss's candidates); views' pixel_segment rows index the bank."""

    xyz: torch.Tensor
    rgb: torch.Tensor
    offsets: torch.Tensor
    queries: list[torch.Tensor]
    views: list[list[View]]
    bank: torch.Tensor
    refs: list[SampleRef]

    def to(self, device: torch.device) -> Batch:
        return to_device(self, device)


def collate(samples: list[Sample]) -> Batch:
    counts = torch.tensor([len(s.xyz) for s in samples])
    first = np.cumsum([0] + [len(s.features) for s in samples])  # each sample's rows of the bank
    views = [
        [
            replace(v, pixel_segment=torch.where(v.pixel_segment >= 0, v.pixel_segment + int(f), -1))
            for v in s.views
        ]
        for s, f in zip(samples, first[:-1], strict=True)
    ]
    return Batch(
        torch.cat([s.xyz for s in samples]),
        torch.cat([s.rgb for s in samples]),
        torch.cat([torch.zeros(1, dtype=torch.long), counts.cumsum(0)]),
        [s.queries for s in samples],
        views,
        torch.cat([s.features for s in samples]),
        [s.ref for s in samples],
    )
