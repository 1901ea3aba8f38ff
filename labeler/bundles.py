"""ONNX runtimes of the labeler's bundles (the contract is `schemas.bundles`): the SAM encoder + decoder
and the CLIP image tower, validated when opened, before any frame is read. A folder without `bundle.json`
still opens: names and constants are inferred from the ONNX signatures (SAM / OpenAI-CLIP defaults); the
labeler logs the inferred spec and records it in the store's provenance (it never writes into the model
folder). The CLIP text tower lives on the trainer side (`schemas.text_tower`)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from schemas.bundles import (
    SAM_DECODER_INPUTS,
    SAM_DECODER_OUTPUTS,
    SAM_LOW_RES,
    BundleError,
    ClipSpec,
    SamSpec,
    check_signature,
    clip_hashes,
    describe,
    embed_dim_of,
    image_tower_signature,
    infer_image_tower_names,
    infer_text_tower_names,
    load_spec,
    no_onnxruntime_telemetry,
    resolve_sam_encoder,
    sam_decoder_signature,
    sha256,
)

no_onnxruntime_telemetry()  # before onnxruntime loads
import onnxruntime as ort  # noqa: E402

ort.disable_telemetry_events()


def check_session(session: ort.InferenceSession, path: Path, inputs: list, outputs: list) -> None:
    check_signature(path, describe(session.get_inputs()), describe(session.get_outputs()), inputs, outputs)


def providers_for(name: str) -> list[str]:
    """onnxruntime providers for "cpu" or "cuda" (CUDA falls back to CPU for unsupported nodes only)."""
    if name == "cpu":
        return ["CPUExecutionProvider"]
    if name == "cuda":
        if "CUDAExecutionProvider" not in ort.get_available_providers():
            raise BundleError(
                "--providers cuda: this onnxruntime has no CUDAExecutionProvider "
                "(install onnxruntime-gpu: pip install 'liftgs[gpu]')"
            )
        return ["CUDAExecutionProvider", "CPUExecutionProvider"]
    raise BundleError(f"unknown providers {name!r}, expected 'cpu' or 'cuda'")


def open_session(path: Path, providers: str = "cpu", threads: int = 0) -> ort.InferenceSession:
    if not path.is_file():
        raise BundleError(f"{path}: ONNX file is missing")
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.log_severity_level = 3
    try:
        return ort.InferenceSession(str(path), sess_options=options, providers=providers_for(providers))
    except BundleError:
        raise
    except Exception as exc:
        raise BundleError(f"{path}: not a loadable ONNX model: {exc}") from None


def pruned_session(
    path: Path, outputs: list[str], providers: str = "cpu", threads: int = 0
) -> ort.InferenceSession:
    """A session of the subgraph of the model at `path` that computes `outputs` (it keeps every input of the
    model, so the same feed serves both)."""
    import onnx
    import onnx.utils

    model = onnx.load(str(path))
    inputs = [i.name for i in model.graph.input]
    model = onnx.utils.Extractor(model).extract_model(inputs, outputs)
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.log_severity_level = 3
    return ort.InferenceSession(
        model.SerializeToString(), sess_options=options, providers=providers_for(providers)
    )


# ---------------------------------------------------------------------------------------------------------
# SAM
# ---------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SamImage:
    """An image encoded for the decoder: embeddings [1,256,64,64], original (h, w), resized (h, w)."""

    embeddings: np.ndarray
    original_size: tuple[int, int]
    input_size: tuple[int, int]


class SamBundle:
    """SAM encoder + decoder sessions, validated at open. `batched` is True when the decoder's prompt axis
    (first axis of point_coords) is dynamic, so many prompts go in one call."""

    def __init__(self, folder: str | Path, providers: str = "cpu", threads: int = 0):
        self.folder = Path(folder)
        self.spec, self.inferred = load_spec(self.folder, SamSpec, "SAM")
        self.encoder_path = self.folder / self.spec.encoder
        self.decoder_path = self.folder / self.spec.decoder
        self.encoder = open_session(self.encoder_path, providers, threads)
        self.decoder = open_session(self.decoder_path, providers, threads)
        bundle_json = self.folder / "bundle.json"
        resolve_sam_encoder(
            self.spec,
            self.encoder_path,
            describe(self.encoder.get_inputs()),
            describe(self.encoder.get_outputs()),
            bundle_json,
        )
        check_session(self.decoder, self.decoder_path, *sam_decoder_signature(self.spec, bundle_json))
        # this export's decoder tensor names, by official name
        self._in = {s.name: self.spec.decoder_inputs.get(s.name, s.name) for s in SAM_DECODER_INPUTS}
        self._out = {s.name: self.spec.decoder_outputs.get(s.name, s.name) for s in SAM_DECODER_OUTPUTS}
        first_axis = {n.name: n.shape[0] for n in self.decoder.get_inputs()}[self._in["point_coords"]]
        self.batched = not isinstance(first_axis, int)
        # The official export also upsamples every mask to the original image size ("masks"); the labeler
        # upsamples only the masks it keeps, so it runs a copy of the graph without that output.
        self._low_res_outputs = [self._out["low_res_masks"], self._out["iou_predictions"]]
        self.decoder_low_res = pruned_session(self.decoder_path, self._low_res_outputs, providers, threads)

    def hashes(self) -> dict[str, str]:
        return {self.spec.encoder: sha256(self.encoder_path), self.spec.decoder: sha256(self.decoder_path)}

    def input_size(self, h: int, w: int) -> tuple[int, int]:
        """(h, w) after resizing the longest side to image_size (segment-anything ResizeLongestSide)."""
        scale = self.spec.image_size / max(h, w)
        return int(h * scale + 0.5), int(w * scale + 0.5)

    def encode(self, rgb: np.ndarray) -> SamImage:
        """rgb: [H,W,3] uint8 -> SamImage (one encoder call)."""
        h, w = rgb.shape[:2]
        nh, nw = self.input_size(h, w)
        resized = cv2.resize(rgb, (nw, nh), interpolation=cv2.INTER_LINEAR).astype(np.float32)
        if self.spec.encoder_convention == "hwc":
            feed = {self.spec.encoder_input: resized}
        else:
            s = self.spec.image_size
            x = (resized - np.asarray(self.spec.pixel_mean, np.float32)) / np.asarray(
                self.spec.pixel_std, np.float32
            )
            padded = np.zeros((s, s, 3), np.float32)
            padded[:nh, :nw] = x
            feed = {self.spec.encoder_input: padded.transpose(2, 0, 1)[None]}
        (emb,) = self.encoder.run([self.spec.encoder_output], feed)
        return SamImage(np.ascontiguousarray(emb[:1]), (h, w), (nh, nw))

    def decode_points(self, image: SamImage, points_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One positive point per prompt. points_xy: [B,2] in original pixels.

        Returns (low_res_logits [B,M,256,256] float32, iou [B,M] float32); M = 4 for multimask exports
        (index 0 is the single-mask token, 1..3 the multimask outputs) or 1.
        """
        h, w = image.original_size
        nh, nw = image.input_size
        coords = points_xy.astype(np.float32) * np.array([nw / w, nh / h], np.float32)
        n = len(coords)
        # a padding point (label -1), as segment-anything's predictor adds when no box is given
        pc = np.concatenate([coords[:, None, :], np.zeros((n, 1, 2), np.float32)], axis=1)
        pl = np.tile(np.array([[1.0, -1.0]], np.float32), (n, 1))
        common = {"image_embeddings": image.embeddings, "orig_im_size": np.array([h, w], np.float32)}
        if self.batched and n > 0:
            feed = {
                **common,
                "point_coords": pc,
                "point_labels": pl,
                "mask_input": np.zeros((n, 1, SAM_LOW_RES, SAM_LOW_RES), np.float32),
                "has_mask_input": np.zeros(n, np.float32),
            }
            return self._decode_low_res(feed)
        lows, ious = [], []
        for i in range(n):
            feed = {
                **common,
                "point_coords": pc[i : i + 1],
                "point_labels": pl[i : i + 1],
                "mask_input": np.zeros((1, 1, SAM_LOW_RES, SAM_LOW_RES), np.float32),
                "has_mask_input": np.zeros(1, np.float32),
            }
            low, iou = self._decode_low_res(feed)
            lows.append(low)
            ious.append(iou)
        if not lows:
            return np.zeros((0, 4, SAM_LOW_RES, SAM_LOW_RES), np.float32), np.zeros((0, 4), np.float32)
        return np.concatenate(lows), np.concatenate(ious)

    def _decode_low_res(self, feed: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """feed by official input name -> (low_res_masks, iou_predictions) of this export."""
        named = {self._in[name]: value for name, value in feed.items()}
        low, iou = self.decoder_low_res.run(self._low_res_outputs, named)
        return low, iou

    def upsample_one(self, image: SamImage, logits: np.ndarray) -> np.ndarray:
        """[256,256] low-res logits of the padded frame -> [H,W] float32 logits at original size.

        segment-anything upsamples to image_size, crops the padding and resizes to the original size; the
        composition of those two coordinate maps is one affine map, sampled here once (bilinear, pixel
        centres), so no image_size x image_size intermediate is made for every mask."""
        h, w = image.original_size
        nh, nw = image.input_size
        stride = self.spec.image_size / logits.shape[-1]  # 4: one low-res pixel per 4 input pixels
        ax, ay = nw / (w * stride), nh / (h * stride)
        inverse = np.array([[ax, 0.0, 0.5 * ax - 0.5], [0.0, ay, 0.5 * ay - 0.5]])
        return cv2.warpAffine(
            np.asarray(logits, np.float32),
            inverse,
            (w, h),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REPLICATE,
        )

    def upsample(self, image: SamImage, low_res: np.ndarray, threshold: float | None = None) -> np.ndarray:
        """[B,256,256] low-res logits -> [B,H,W] float32 logits at original size (see `upsample_one`), or
        bool masks (logits > threshold) when a threshold is given (no float stack is kept then)."""
        out = np.empty((len(low_res), *image.original_size), np.float32 if threshold is None else bool)
        for k, logits in enumerate(low_res):
            up = self.upsample_one(image, logits)
            out[k] = up if threshold is None else up > threshold
        return out


# ---------------------------------------------------------------------------------------------------------
# CLIP image tower
# ---------------------------------------------------------------------------------------------------------
class ClipImageTower:
    """The CLIP image tower of a bundle (preprocessing + image session), validated at open. Embeddings are
    L2-normalised here."""

    def __init__(self, folder: str | Path, providers: str = "cpu", threads: int = 0):
        self.folder = Path(folder)
        self.spec, self.inferred = load_spec(self.folder, ClipSpec, "CLIP")
        self.image_path = self.folder / self.spec.image
        self.session = open_session(self.image_path, providers, threads)
        if self.inferred:
            infer_image_tower_names(
                self.spec, describe(self.session.get_inputs()), describe(self.session.get_outputs())
            )
        check_session(self.session, self.image_path, *image_tower_signature(self.spec))
        pooled = next(o for o in describe(self.session.get_outputs()) if o.name == self.spec.image_output)
        self.spec.embed_dim = embed_dim_of(self.spec, self.image_path, pooled)

    def hashes(self) -> dict[str, str]:
        return clip_hashes(self.folder, self.spec)

    def bundle_settings(self) -> dict[str, object]:
        """The whole bundle's settings as a bundle.json would state them: for a folder without one, the
        text tower's names are read from its signature too (the trainer's text tower reads them so)."""
        spec = replace(self.spec)
        if self.inferred:
            text = open_session(self.folder / spec.text)
            infer_text_tower_names(spec, describe(text.get_inputs()), describe(text.get_outputs()))
        return asdict(spec)

    def preprocess(self, crops: list[np.ndarray]) -> np.ndarray:
        """Square uint8 RGB crops [S,S,3] -> [B,3,size,size] float32 normalised (bicubic resize)."""
        s = self.spec.image_size
        out = np.empty((len(crops), 3, s, s), np.float32)
        mean, std = np.asarray(self.spec.mean, np.float32), np.asarray(self.spec.std, np.float32)
        for i, crop in enumerate(crops):
            x = cv2.resize(crop, (s, s), interpolation=cv2.INTER_CUBIC).astype(np.float32) / 255.0
            out[i] = ((x - mean) / std).transpose(2, 0, 1)
        return out

    def encode_images(self, pixels: np.ndarray) -> np.ndarray:
        """[B,3,size,size] preprocessed -> [B,F] float32 L2-normalised."""
        (emb,) = self.session.run([self.spec.image_output], {self.spec.image_input: pixels})
        emb = emb.astype(np.float32)
        return emb / np.maximum(np.linalg.norm(emb, axis=-1, keepdims=True), 1e-12)
