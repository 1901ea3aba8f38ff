"""`liftgs-query --ckpt RUN --clip BUNDLE --store STORE --scene SCENE [--out DIR] "red chair" ...`

Writes DIR/answers.json (per query: score, mask row, point count, axis-aligned box), DIR/masks.npz
("masks": [queries, points] bool over the scene's fused points, in store order), DIR/<k>_<query>.ply
(the scene's points, the mask highlighted) and DIR/<k>_<query>.png (input points | 3D mask | rendered RGB |
rendered mask, from a labeled frame's pose), and prints the latency split into load (checkpoint, bundle,
store), the text tower, encode (sparse-conv encoder + Gaussian head, once per scene) and decode (grounding
decoder)."""

from __future__ import annotations

import json
import re
import sys
import time
from pathlib import Path

import click
import cv2
import numpy as np

from labeler.bundles import BundleError, ClipBundle
from labeler.fusion.write import write_ply
from schemas.frame import scale_intrinsics
from schemas.store import Store, StoreError
from trainer.devices import resolve_device, synchronize

from .figure import HIGHLIGHT, query_panels
from .query import RunError, decode_queries, embed_queries, encode_cloud, load_model, select_masks


def slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")[:40] or "query"


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--ckpt", required=True, type=click.Path(exists=True), help="liftgs-train run folder.")
@click.option("--clip", "clip_dir", required=True, type=click.Path(file_okay=False, exists=True))
@click.option("--store", required=True, type=click.Path(file_okay=False, exists=True))
@click.option("--scene", required=True)
@click.option("--out", default="query-out", type=click.Path(file_okay=False), show_default=True)
@click.option("--tokens", is_flag=True, help="Attend to per-token text embeddings (bundles that have them).")
@click.option("--frame", type=int, default=0, help="Labeled frame (row) whose pose the figures use.")
@click.option("--width", type=int, default=320, help="Figure panel width (height follows the frame).")
@click.option("--device", default="auto", show_default=True, help="auto (CUDA if available), cpu, cuda[:N].")
@click.argument("queries", nargs=-1, required=True)
def main(
    ckpt: str,
    clip_dir: str,
    store: str,
    scene: str,
    out: str,
    tokens: bool,
    frame: int,
    width: int,
    device: str,
    queries: tuple[str, ...],
) -> None:
    """Answer text queries with 3D masks on a scene's point cloud."""
    t0 = time.perf_counter()
    try:
        dev = resolve_device(device)
        model, meta = load_model(Path(ckpt), dev)
        clip = ClipBundle(clip_dir)
        reader = Store.open(store).scene(scene)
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
        output = decode_queries(model, encoded, text)
        answers = select_masks(output.predictions[-1], text.spans)  # on the CPU: waits for the GPU
        t4 = time.perf_counter()
    except (RunError, BundleError, StoreError, ValueError) as exc:
        click.echo(f"liftgs-query: {exc}", err=True)
        sys.exit(2)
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
    np.savez_compressed(out_dir / "masks.npz", masks=np.stack([a.mask for a in answers]))
    latency = {
        "load_s": round(t1 - t0, 4),
        "text_s": round(t2 - t1, 4),
        "encode_s": round(t3 - t2, 4),
        "decode_s": round(t4 - t3, 4),
    }
    summary = {"scene": scene, "points": len(cloud.xyz), "checkpoint_step": meta["step"], "latency": latency}
    (out_dir / "answers.json").write_text(json.dumps({**summary, "answers": records}, indent=2))
    for r in records:
        click.echo(
            f"{r['query']!r}: score {r['score']:.3f}, {r['points']} points, "
            f"box {r['box_min']} - {r['box_max']}"
        )
    click.echo(
        f"latency: load {latency['load_s']:.3f} s, text tower {latency['text_s']:.3f} s, encode (sparse-conv "
        f"encoder + Gaussian head) {latency['encode_s']:.3f} s, decode (grounding decoder, {len(queries)} "
        f"queries) {latency['decode_s']:.3f} s; wrote {out_dir / 'answers.json'}"
    )


if __name__ == "__main__":
    main()
