"""Model bundles (DESIGN section 3): folders of ONNX exports plus a small `bundle.json`.

Each bundle is validated when it is opened, before any frame is read: every input and output the labeler
uses must exist with the expected rank and dtype, and a mismatch lists what was expected and what was found.
A folder without `bundle.json` still opens: the file names and constants are inferred from the ONNX
signatures (SAM / OpenAI-CLIP defaults) and `write_inferred_bundle_json` saves them for the user to check.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import onnxruntime as ort

SAM_PIXEL_MEAN = (123.675, 116.28, 103.53)
SAM_PIXEL_STD = (58.395, 57.12, 57.375)
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
ONNX_DTYPES = {
    "tensor(float)": "float32",
    "tensor(int64)": "int64",
    "tensor(int32)": "int32",
    "tensor(float16)": "float16",
    "tensor(double)": "float64",
    "tensor(bool)": "bool",
}


class BundleError(Exception):
    """A bundle that cannot be used; the message names the file and lists expected vs found signatures."""


@dataclass(frozen=True)
class Sig:
    """Expected tensor: name, rank, dtype ("float32" / "int64")."""

    name: str
    rank: int
    dtype: str

    def __str__(self) -> str:
        return f"{self.name} rank {self.rank} {self.dtype}"


def _found(nodes: list[Any]) -> list[str]:
    return [f"{n.name} rank {len(n.shape)} {ONNX_DTYPES.get(n.type, n.type)} shape {n.shape}" for n in nodes]


def check_signature(session: ort.InferenceSession, path: Path, inputs: list[Sig], outputs: list[Sig]) -> None:
    """Raise BundleError unless `session` has every expected input and output (name, rank, dtype)."""
    problems = []
    for kind, expected, nodes in (
        ("input", inputs, session.get_inputs()),
        ("output", outputs, session.get_outputs()),
    ):
        by_name = {n.name: n for n in nodes}
        for sig in expected:
            node = by_name.get(sig.name)
            if node is None:
                problems.append(f"missing {kind} {sig.name!r}")
            elif len(node.shape) != sig.rank or ONNX_DTYPES.get(node.type, node.type) != sig.dtype:
                problems.append(
                    f"{kind} {sig.name!r} is rank {len(node.shape)} {ONNX_DTYPES.get(node.type, node.type)}, "
                    f"expected rank {sig.rank} {sig.dtype}"
                )
    if problems:
        raise BundleError(
            f"{path}: ONNX signature does not match: {'; '.join(problems)}.\n"
            f"  expected inputs:  {', '.join(map(str, inputs))}\n"
            f"  expected outputs: {', '.join(map(str, outputs))}\n"
            f"  found inputs:     {', '.join(_found(session.get_inputs()))}\n"
            f"  found outputs:    {', '.join(_found(session.get_outputs()))}"
        )


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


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
    """A session of the subgraph of the model at `path` that computes `outputs` (inputs it no longer needs
    are dropped: feed it through `feed_for`)."""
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


def _read_json(folder: Path) -> dict[str, Any] | None:
    path = folder / "bundle.json"
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise BundleError(f"{path}: invalid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise BundleError(f"{path}: expected a JSON object")
    return data


# ---------------------------------------------------------------------------------------------------------
# SAM
# ---------------------------------------------------------------------------------------------------------
SAM_DECODER_INPUTS = [
    Sig("image_embeddings", 4, "float32"),
    Sig("point_coords", 3, "float32"),
    Sig("point_labels", 2, "float32"),
    Sig("mask_input", 4, "float32"),
    Sig("has_mask_input", 1, "float32"),
    Sig("orig_im_size", 1, "float32"),
]
SAM_DECODER_OUTPUTS = [
    Sig("masks", 4, "float32"),
    Sig("iou_predictions", 2, "float32"),
    Sig("low_res_masks", 4, "float32"),
]
SAM_ENCODER_CONVENTIONS = {
    # segment-anything style: normalised, padded NCHW batch
    "image": ([Sig("image", 4, "float32")], [Sig("image_embeddings", 4, "float32")]),
    # samexporter --use-preprocess: HWC RGB 0-255 with the long side already 1024; the graph normalises, pads
    "input_image": ([Sig("input_image", 3, "float32")], [Sig("image_embeddings", 4, "float32")]),
}


@dataclass
class SamSpec:
    """bundle.json of a SAM bundle."""

    kind: str = "sam"
    encoder: str = "encoder.onnx"
    decoder: str = "decoder.onnx"
    encoder_input: str = "image"  # "image" (NCHW normalised) or "input_image" (HWC 0-255)
    image_size: int = 1024
    pixel_mean: tuple[float, float, float] = SAM_PIXEL_MEAN
    pixel_std: tuple[float, float, float] = SAM_PIXEL_STD
    mask_threshold: float = 0.0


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
        if not self.folder.is_dir():
            raise BundleError(f"{self.folder}: SAM bundle folder is missing")
        data = _read_json(self.folder)
        self.inferred = data is None
        self.spec = SamSpec(**{k: v for k, v in (data or {}).items() if k in SamSpec.__dataclass_fields__})
        if self.spec.kind != "sam":
            raise BundleError(f"{self.folder / 'bundle.json'}: kind is {self.spec.kind!r}, expected 'sam'")
        self.encoder_path = self.folder / self.spec.encoder
        self.decoder_path = self.folder / self.spec.decoder
        self.encoder = open_session(self.encoder_path, providers, threads)
        self.decoder = open_session(self.decoder_path, providers, threads)
        if self.inferred:
            first = self.encoder.get_inputs()[0]
            self.spec.encoder_input = "input_image" if len(first.shape) == 3 else "image"
            if first.name != self.spec.encoder_input:
                raise BundleError(
                    f"{self.encoder_path}: cannot infer the encoder convention from input "
                    f"{first.name!r} rank {len(first.shape)}; write a bundle.json"
                )
        if self.spec.encoder_input not in SAM_ENCODER_CONVENTIONS:
            raise BundleError(
                f"{self.folder / 'bundle.json'}: encoder_input {self.spec.encoder_input!r}, expected "
                f"one of {sorted(SAM_ENCODER_CONVENTIONS)}"
            )
        check_signature(self.encoder, self.encoder_path, *SAM_ENCODER_CONVENTIONS[self.spec.encoder_input])
        check_signature(self.decoder, self.decoder_path, SAM_DECODER_INPUTS, SAM_DECODER_OUTPUTS)
        first_axis = {n.name: n.shape[0] for n in self.decoder.get_inputs()}["point_coords"]
        self.batched = not isinstance(first_axis, int)
        # The official export also upsamples every mask to the original image size ("masks"); the labeler
        # upsamples only the masks it keeps, so it runs a copy of the graph without that output.
        self.decoder_low_res = pruned_session(
            self.decoder_path, ["low_res_masks", "iou_predictions"], providers, threads
        )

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
        if self.spec.encoder_input == "input_image":
            feed = {"input_image": resized}
        else:
            s = self.spec.image_size
            x = (resized - np.asarray(self.spec.pixel_mean, np.float32)) / np.asarray(
                self.spec.pixel_std, np.float32
            )
            padded = np.zeros((s, s, 3), np.float32)
            padded[:nh, :nw] = x
            feed = {"image": padded.transpose(2, 0, 1)[None]}
        (emb,) = self.encoder.run(["image_embeddings"], feed)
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
                "mask_input": np.zeros((n, 1, 256, 256), np.float32),
                "has_mask_input": np.zeros(n, np.float32),
            }
            low, iou = self.decoder_low_res.run(["low_res_masks", "iou_predictions"], feed)
            return low, iou
        lows, ious = [], []
        for i in range(n):
            feed = {
                **common,
                "point_coords": pc[i : i + 1],
                "point_labels": pl[i : i + 1],
                "mask_input": np.zeros((1, 1, 256, 256), np.float32),
                "has_mask_input": np.zeros(1, np.float32),
            }
            low, iou = self.decoder_low_res.run(["low_res_masks", "iou_predictions"], feed)
            lows.append(low)
            ious.append(iou)
        if not lows:
            return np.zeros((0, 4, 256, 256), np.float32), np.zeros((0, 4), np.float32)
        return np.concatenate(lows), np.concatenate(ious)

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
# CLIP
# ---------------------------------------------------------------------------------------------------------
@dataclass
class ClipSpec:
    """bundle.json of a CLIP bundle."""

    kind: str = "clip"
    image: str = "image.onnx"
    text: str = "text.onnx"
    tokenizer: str = "tokenizer.json"
    embed_dim: int = 0  # 0 = read from the image tower's output
    image_size: int = 224
    mean: tuple[float, float, float] = CLIP_MEAN
    std: tuple[float, float, float] = CLIP_STD
    context_length: int = 77
    pad_id: int = 0
    image_input: str = "image"
    image_output: str = "image_embeds"
    text_input: str = "text"
    text_output: str = "text_embeds"
    token_output: str = ""  # per-token [B,77,F] output name, "" when the export has none


class ClipBundle:
    """CLIP image and text towers plus tokenizer, validated at open. Features are L2-normalised here."""

    def __init__(self, folder: str | Path, providers: str = "cpu", threads: int = 0):
        from tokenizers import Tokenizer

        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise BundleError(f"{self.folder}: CLIP bundle folder is missing")
        data = _read_json(self.folder)
        self.inferred = data is None
        self.spec = ClipSpec(**{k: v for k, v in (data or {}).items() if k in ClipSpec.__dataclass_fields__})
        if self.spec.kind != "clip":
            raise BundleError(f"{self.folder / 'bundle.json'}: kind is {self.spec.kind!r}, expected 'clip'")
        self.image_path = self.folder / self.spec.image
        self.text_path = self.folder / self.spec.text
        self.tokenizer_path = self.folder / self.spec.tokenizer
        self.image_session = open_session(self.image_path, providers, threads)
        self.text_session = open_session(self.text_path, providers, threads)
        if self.inferred:
            self.spec.image_input = self.image_session.get_inputs()[0].name
            self.spec.image_output = self.image_session.get_outputs()[0].name
            self.spec.text_input = self.text_session.get_inputs()[0].name
            outs = self.text_session.get_outputs()
            self.spec.text_output = next((o.name for o in outs if len(o.shape) == 2), outs[0].name)
            self.spec.token_output = next((o.name for o in outs if len(o.shape) == 3), "")
        check_signature(
            self.image_session,
            self.image_path,
            [Sig(self.spec.image_input, 4, "float32")],
            [Sig(self.spec.image_output, 2, "float32")],
        )
        text_outputs = [Sig(self.spec.text_output, 2, "float32")]
        if self.spec.token_output:
            text_outputs.append(Sig(self.spec.token_output, 3, "float32"))
        check_signature(
            self.text_session, self.text_path, [Sig(self.spec.text_input, 2, "int64")], text_outputs
        )
        dim = self.image_session.get_outputs()[0].shape[1]
        if not self.spec.embed_dim:
            if not isinstance(dim, int):
                raise BundleError(
                    f"{self.image_path}: embedding size is dynamic; set embed_dim in bundle.json"
                )
            self.spec.embed_dim = dim
        if not self.tokenizer_path.is_file():
            raise BundleError(f"{self.tokenizer_path}: tokenizer.json is missing")
        try:
            self.tokenizer = Tokenizer.from_file(str(self.tokenizer_path))
        except Exception as exc:
            raise BundleError(f"{self.tokenizer_path}: not a Hugging Face tokenizer.json: {exc}") from None
        self.tokenizer.no_padding()
        self.tokenizer.no_truncation()

    @property
    def has_tokens(self) -> bool:
        return bool(self.spec.token_output)

    def hashes(self) -> dict[str, str]:
        return {p.name: sha256(p) for p in (self.image_path, self.text_path, self.tokenizer_path)}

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
        (emb,) = self.image_session.run([self.spec.image_output], {self.spec.image_input: pixels})
        return _l2(emb)

    def tokenize(self, texts: list[str]) -> np.ndarray:
        """[B, context_length] int64 ids, truncated (keeping the end token) and padded with pad_id."""
        n = self.spec.context_length
        ids = np.full((len(texts), n), self.spec.pad_id, dtype=np.int64)
        for i, enc in enumerate(self.tokenizer.encode_batch(texts)):
            row = enc.ids
            if len(row) > n:
                row = [*row[: n - 1], row[-1]]
            ids[i, : len(row)] = row
        return ids

    def encode_texts(self, texts: list[str]) -> tuple[np.ndarray, np.ndarray | None]:
        """(pooled [B,F] L2-normalised, per-token [B,77,F] or None when the export has none)."""
        names = [self.spec.text_output] + ([self.spec.token_output] if self.spec.token_output else [])
        outs = self.text_session.run(names, {self.spec.text_input: self.tokenize(texts)})
        return _l2(outs[0]), (outs[1] if len(outs) > 1 else None)


def _l2(x: np.ndarray) -> np.ndarray:
    x = x.astype(np.float32)
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


def write_inferred_bundle_json(bundle: SamBundle | ClipBundle) -> Path:
    """Save the spec a bundle was opened with as `bundle.json` (only when the folder had none)."""
    path = bundle.folder / "bundle.json"
    if path.exists():
        return path
    spec = asdict(bundle.spec)
    path.write_text(json.dumps(spec, indent=2) + "\n")
    return path
