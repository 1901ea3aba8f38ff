"""Text queries from the viewer: the run's model and the CLIP text tower loaded once, each scene's cloud
encoded once (sparse-conv encoder + Gaussian head), every query decoded against it, as liftgs-query does
(inference.query: mask selection, largest connected piece)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from liftgs.inference.cleanup import COMPONENT_RADIUS
from liftgs.inference.query import EncodedCloud, answer_encoded, embed_queries, encode_cloud, load_model
from liftgs.schemas.bundles import BundleError
from liftgs.schemas.text_tower import ClipTextTower
from liftgs.trainer.devices import resolve_device, synchronize


@dataclass(frozen=True)
class ViewerAnswer:
    """One query's answer over the scene's whole cloud: mask [N] bool, score (correspondence
    probability), box_min / box_max [3] (metres, None when the mask is empty), seconds to answer (text
    tower + decoder; the scene's one-time encoding is encode_s, 0 when it was cached)."""

    scene: str
    query: str
    mask: np.ndarray
    score: float
    box_min: np.ndarray | None
    box_max: np.ndarray | None
    seconds: float
    encode_s: float


class QueryEngine:
    """A run's model + a CLIP bundle, answering text queries on clouds; scene encodings are cached."""

    def __init__(self, ckpt: str | Path, clip: ClipTextTower, device: str = "auto"):
        self.device = resolve_device(device)
        self.model, self.meta = load_model(Path(ckpt), self.device)
        self.clip = clip
        probe, _ = clip.encode_texts(["a"])
        if probe.shape[1] != self.meta.text_dim:
            raise BundleError(
                f"{clip.folder}: text embeddings have {probe.shape[1]} dims, the model in {ckpt} was "
                f"trained with {self.meta.text_dim}"
            )
        self._encoded: dict[str, EncodedCloud] = {}

    def answer(
        self, scene: str, xyz: np.ndarray, rgb: np.ndarray, query: str, radius: float = COMPONENT_RADIUS
    ) -> ViewerAnswer:
        """xyz [N,3] float32, rgb [N,3] uint8: the scene's whole cloud -> the answer to one query."""
        t0 = time.perf_counter()
        if scene not in self._encoded:
            self._encoded[scene] = encode_cloud(self.model, xyz, rgb)
            synchronize(self.device)
        t1 = time.perf_counter()
        _, (answer,) = answer_encoded(
            self.model, self._encoded[scene], embed_queries(self.clip, [query]), xyz, radius
        )
        picked = xyz[answer.mask]
        box = (picked.min(0), picked.max(0)) if len(picked) else (None, None)
        return ViewerAnswer(scene, query, answer.mask, answer.score, *box, time.perf_counter() - t1, t1 - t0)
