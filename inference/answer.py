"""Answer text queries on a scene of a store and write what `liftgs-query` promises: DIR/answers.json (per
query: score, mask row, point count, the highest point probability, axis-aligned box; a mask with no point
above 0.5 is an empty answer, printed as one), DIR/masks.npz ("masks": [queries, points] bool over
the scene's fused points, in store order; "probabilities": the chosen slots' point probabilities, float32),
DIR/<k>_<query>.ply (the scene's points, the mask highlighted) and DIR/<k>_<query>.png (input points |
3D mask | rendered RGB | rendered mask, from a labeled frame's pose), with the latency split into load
(checkpoint, bundle, store), the text tower, encode (sparse-conv encoder + Gaussian head, once per
scene) and decode (grounding decoder)."""

from __future__ import annotations

import json
import re
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from liftgs.inference.cleanup import COMPONENT_RADIUS
from liftgs.inference.figure import HIGHLIGHT, query_panels
from liftgs.inference.query import answer_encoded, embed_queries, encode_cloud, load_model
from liftgs.schemas.bundles import BundleError
from liftgs.schemas.frame import scale_intrinsics
from liftgs.schemas.ply import write_ply
from liftgs.schemas.store import Store, StoreError
from liftgs.schemas.text_tower import ClipTextTower
from liftgs.trainer.devices import resolve_device, synchronize


def slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")[:40] or "query"


def answer_queries(
    ckpt: str | Path,
    clip_dir: str | Path,
    store: str | Path,
    scene: str,
    queries: list[str],
    out: str | Path,
    *,
    tokens: bool = False,
    frame: int = 0,
    width: int = 320,
    device: str = "auto",
    component_radius: float = COMPONENT_RADIUS,
) -> dict[str, Any]:
    """Answer `queries` on `scene` with the run's model and write the answers into `out`; returns the
    contents of answers.json (scene, points, checkpoint_step, latency, answers). Each mask keeps its
    largest piece of points linked within `component_radius` metres (0: every fragment). Raises RunError,
    BundleError, StoreError, DeviceError or ValueError before anything is written."""
    t0 = time.perf_counter()
    dev = resolve_device(device)
    model, meta = load_model(Path(ckpt), dev)
    clip = ClipTextTower(clip_dir)
    reader = Store.open(store, read_only=True).scene(scene)
    if not reader.has("points"):
        raise StoreError(f"{store}: scene {scene!r} has no points part; run liftgs-fuse first")
    cloud = reader.chunk(0)
    t1 = time.perf_counter()
    text = embed_queries(clip, list(queries), per_token=tokens)
    if text.tokens.shape[1] != meta["text_dim"]:
        raise BundleError(
            f"{clip_dir}: text embeddings have {text.tokens.shape[1]} dims, the model was trained with "
            f"{meta['text_dim']}"
        )
    t2 = time.perf_counter()
    encoded = encode_cloud(model, cloud.xyz, cloud.rgb)
    synchronize(dev)
    t3 = time.perf_counter()
    output, answers = answer_encoded(model, encoded, text, cloud.xyz, component_radius)  # waits for the GPU
    t4 = time.perf_counter()
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    view = None
    if reader.has("labels") and reader.num_frames:
        stored = reader.frame(min(frame, reader.num_frames - 1))
        h0, w0 = stored.color.shape[:2]
        height = round(width * h0 / w0)
        view = (stored.cam_to_world, scale_intrinsics(stored.K_color, (w0, h0), (width, height)), height)
    records = []
    for k, (query, answer) in enumerate(zip(queries, answers, strict=True)):
        name = f"{k:02d}_{slug(query)}"
        picked = cloud.xyz[answer.mask]
        records.append(
            {
                "query": query,
                "score": round(answer.score, 6),
                "mask_index": answer.mask_index,
                "points": int(answer.mask.sum()),
                "max_probability": round(float(answer.probabilities.max(initial=0.0)), 6),
                "box_min": picked.min(0).astype(np.float64).round(3).tolist() if len(picked) else None,
                "box_max": picked.max(0).astype(np.float64).round(3).tolist() if len(picked) else None,
                "ply": f"{name}.ply",
                "png": f"{name}.png" if view else None,
            }
        )
        colours = np.where(answer.mask[:, None], (HIGHLIGHT * 255).astype(np.uint8), cloud.rgb // 2)
        write_ply(out_dir / f"{name}.ply", cloud.xyz, colours.astype(np.uint8))
        if view:
            pose, K, height = view
            panel = query_panels(
                cloud.xyz, cloud.rgb, output.gaussians, answer.probabilities, pose, K, width, height
            )
            cv2.imwrite(str(out_dir / f"{name}.png"), cv2.cvtColor(panel, cv2.COLOR_RGB2BGR))
    np.savez_compressed(
        out_dir / "masks.npz",
        masks=np.stack([a.mask for a in answers]),
        probabilities=np.stack([a.probabilities for a in answers]).astype(np.float32),
    )
    latency = {
        "load_s": round(t1 - t0, 4),
        "text_s": round(t2 - t1, 4),
        "encode_s": round(t3 - t2, 4),
        "decode_s": round(t4 - t3, 4),
    }
    summary = {
        "scene": scene,
        "points": len(cloud.xyz),
        "checkpoint_step": meta["step"],
        "component_radius": component_radius,
        "latency": latency,
    }
    report = {**summary, "answers": records}
    (out_dir / "answers.json").write_text(json.dumps(report, indent=2))
    return report


def answer_lines(report: dict[str, Any], out: str | Path) -> list[str]:
    """What liftgs-query prints of a report: one line per answer, then the latency."""
    lines = [
        f"{r['query']!r}: score {r['score']:.3f}, {r['points']} points, box {r['box_min']} - {r['box_max']}"
        if r["points"]
        else f"{r['query']!r}: score {r['score']:.3f}, empty mask: no point above probability 0.5 (highest "
        f"{r['max_probability']:.3f}), the model found nothing for it"
        for r in report["answers"]
    ]
    latency = report["latency"]
    lines.append(
        f"latency: load {latency['load_s']:.3f} s, text tower {latency['text_s']:.3f} s, encode (sparse-conv "
        f"encoder + Gaussian head) {latency['encode_s']:.3f} s, decode (grounding decoder, "
        f"{len(report['answers'])} queries) {latency['decode_s']:.3f} s; wrote {Path(out) / 'answers.json'}"
    )
    return lines
