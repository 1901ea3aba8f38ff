"""ONNX runtimes of the labeler's bundles (the contract is `schemas.bundles`): the SAM encoder + decoder
(segment-anything, samexporter's SAM 2, Hugging Face SamModel / Sam2Model layouts) and the CLIP image
tower (open_clip or Hugging Face layouts), validated when opened, before any frame is read. A folder without
`bundle.json` still opens: layout, names and constants are found from its files and ONNX signatures (and a
Hugging Face folder's configs); the labeler logs the inferred spec and records it in the store's
provenance (it never writes into the model folder). The CLIP text tower lives in `schemas.text_tower`."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from liftgs.labeler.sam_layouts import (
    SAM_EMBEDDINGS,
    apply_hf_preprocessor,
    find_sam_files,
    resolve_sam_layout,
    sam_decoder_sigs,
)
from liftgs.schemas.bundles import (
    SAM_LOW_RES,
    SamSpec,
    describe,
    load_spec,
    read_bundle_json,
    sha256,
)
from liftgs.schemas.clip_layouts import clip_hashes, open_clip_tower
from liftgs.schemas.onnx_runtime import open_session, pruned_session

# the ClipSpec fields the text tower resolves when it opens (bundle_settings reads them from it)
TEXT_TOWER_SETTINGS = (
    "text_input",
    "text_output",
    "text_mask_input",
    "token_output",
    "context_length",
    "pad_id",
    "pad_token",
    "eos_id",
    "eos_token",
    "text_rules",
)


# ---------------------------------------------------------------------------------------------------------
# SAM
# ---------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SamImage:
    """An image encoded for the decoder: embeddings [1,256,S/16,S/16], original (h, w), resized (h, w) (the
    part of the SxS input frame the image fills), and the other encoder outputs a layout's decoder takes
    (SAM 2's high-resolution features, Hugging Face SAM's positional embeddings) by name."""

    embeddings: np.ndarray
    original_size: tuple[int, int]
    input_size: tuple[int, int]
    extra: dict[str, np.ndarray] = field(default_factory=dict)


def normalise_table(mean: Sequence[float], std: Sequence[float], divide: float = 1.0) -> np.ndarray:
    """[3,256] float32: (v / divide - mean[c]) / std[c] for every uint8 value v and channel c, in float32
    as the elementwise formula computes it (a uint8 image normalised by lookup, value for value equal)."""
    values = np.arange(256, dtype=np.float32)
    if divide != 1.0:
        values = values / np.float32(divide)
    return (values[None, :] - np.asarray(mean, np.float32)[:, None]) / np.asarray(std, np.float32)[:, None]


class SamBundle:
    """SAM encoder + decoder sessions of any layout in `labeler.sam_layouts.SAM_LAYOUTS`, validated at open.
    `batched` is True when the decoder's prompt axis is dynamic, so many prompts go in one call."""

    def __init__(self, folder: str | Path, providers: str = "cpu", threads: int = 0):
        self.folder = Path(folder)
        self.spec, self.inferred = load_spec(self.folder, SamSpec, "SAM")
        bundle_json = self.folder / "bundle.json"
        self.encoder_path, self.decoder_path = find_sam_files(self.folder, self.spec)
        self.encoder = open_session(self.encoder_path, providers, threads)
        self.decoder = open_session(self.decoder_path, providers, threads)
        resolve_sam_layout(
            self.spec,
            (self.encoder_path, describe(self.encoder.get_inputs()), describe(self.encoder.get_outputs())),
            (self.decoder_path, describe(self.decoder.get_inputs()), describe(self.decoder.get_outputs())),
            bundle_json,
        )
        if self.spec.layout.startswith("hf-"):
            apply_hf_preprocessor(self.spec, self.folder, set(read_bundle_json(self.folder) or {}))
        # paths relative to the folder, as a bundle.json would state them
        self.spec.encoder = self.encoder_path.relative_to(self.folder).as_posix()
        self.spec.decoder = self.decoder_path.relative_to(self.folder).as_posix()
        decoder_inputs = {n.name: n for n in self.decoder.get_inputs()}
        layout = self.spec.layout
        # this export's decoder tensor names, by the layout's official name (bundle.json's renames)
        official_in, official_out = sam_decoder_sigs(layout)
        official_names = [s.name for s in official_in] + (["input_boxes"] if layout.startswith("hf-") else [])
        self._in = {name: self.spec.decoder_inputs.get(name, name) for name in official_names}
        self._out = {s.name: self.spec.decoder_outputs.get(s.name, s.name) for s in official_out}
        if layout == "segment-anything":
            prompt_axis = decoder_inputs[self._in["point_coords"]].shape[0]
            # The official export also upsamples every mask to the original image size ("masks"); the
            # labeler upsamples only the masks it keeps, so it runs a copy of the graph without that output.
            self._outputs = [self._out["low_res_masks"], self._out["iou_predictions"]]
            self._decoder = pruned_session(self.decoder_path, self._outputs, providers, threads)
        elif layout == "sam2":
            prompt_axis = decoder_inputs[self._in["point_coords"]].shape[0]
            self._outputs, self._decoder = [self._out["masks"], self._out["iou_predictions"]], self.decoder
        else:
            prompt_axis = decoder_inputs[self._in["input_points"]].shape[1]  # the point-batch axis
            self._outputs, self._decoder = [self._out["pred_masks"], self._out["iou_scores"]], self.decoder
            self._boxes = self._in["input_boxes"] in decoder_inputs  # Sam2Model exports take (no) boxes too
        self.batched = not isinstance(prompt_axis, int)
        self._encoder_outputs = [t.name for t in describe(self.encoder.get_outputs())]
        if self.batched and layout == "sam2":
            self.batched = self._decodes_a_prompt_batch()

    def _decodes_a_prompt_batch(self) -> bool:
        """Whether a SAM 2 decoder whose prompt axis is declared dynamic really takes two prompts in one
        call. samexporter's export_sam2 declares it, but its graph (traced with one prompt) broadcasts
        the image's batch of 1 against the prompts and fails for more than one (tests/test_interop.py);
        such a decoder is run one prompt per call. One call on zero inputs shaped as the encoder's
        outputs; an encoder output of unknown size (other than its batch) means no batching."""
        extra = {}
        for t in describe(self.encoder.get_outputs()):
            shape = (1, *t.shape[1:])
            if not all(isinstance(d, int) for d in shape):
                return False
            extra[t.name] = np.zeros(shape, np.float32)
        main = extra.pop(SAM_EMBEDDINGS["sam2"], None)
        if main is None:
            return False
        s = self.spec.image_size
        try:
            low, iou = self._decode(SamImage(main, (s, s), (s, s), extra), np.zeros((2, 2), np.float32))
        except Exception:  # onnxruntime's own error types: the graph cannot take the batch
            return False
        return len(low) == 2 and len(iou) == 2

    def hashes(self) -> dict[str, str]:
        return {self.spec.encoder: sha256(self.encoder_path), self.spec.decoder: sha256(self.decoder_path)}

    def input_size(self, h: int, w: int) -> tuple[int, int]:
        """(h, w) of the image inside the SxS input frame: the longest side resized to image_size
        (segment-anything's ResizeLongestSide), or SxS for the "square" resize of SAM 2."""
        s = self.spec.image_size
        if self.spec.resize == "square":
            return s, s
        scale = s / max(h, w)
        return int(h * scale + 0.5), int(w * scale + 0.5)

    def pixels(self, rgb: np.ndarray) -> tuple[np.ndarray, tuple[int, int]]:
        """rgb [H,W,3] uint8 -> (the encoder's image input, the resized (h, w)): [1,3,S,S] float32
        normalised with pixel_mean/std and zero-padded (convention nchw), or [h,w,3] 0-255 (hwc)."""
        nh, nw = self.input_size(*rgb.shape[:2])
        # area averaging when shrinking: close to the antialiased PIL resize of segment-anything's and
        # transformers' processors (tests/test_sam_layouts.py), where plain bilinear would alias
        shrink = nh < rgb.shape[0] or nw < rgb.shape[1]
        interpolation = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
        resized = cv2.resize(rgb, (nw, nh), interpolation=interpolation)
        if self.spec.encoder_convention == "hwc":
            return resized.astype(np.float32), (nh, nw)
        s = self.spec.image_size
        padded = np.zeros((1, 3, s, s), np.float32)
        table = normalise_table(self.spec.pixel_mean, self.spec.pixel_std)  # [3,256]: (v - mean) / std
        for c in range(3):  # channel-first straight from the uint8 image: no float HWC copy to transpose
            padded[0, c, :nh, :nw] = table[c][resized[..., c]]
        return padded, (nh, nw)

    def encode(self, rgb: np.ndarray) -> SamImage:
        """rgb: [H,W,3] uint8 -> SamImage (one encoder call)."""
        h, w = rgb.shape[:2]
        pixels, (nh, nw) = self.pixels(rgb)
        feed = {self.spec.encoder_input: pixels}
        if self.spec.layout == "segment-anything":
            (emb,) = self.encoder.run([self.spec.encoder_output], feed)
            return SamImage(np.ascontiguousarray(emb[:1]), (h, w), (nh, nw))
        outs = dict(zip(self._encoder_outputs, self.encoder.run(self._encoder_outputs, feed), strict=True))
        main = SAM_EMBEDDINGS[self.spec.layout]
        extra = {k: np.ascontiguousarray(v[:1]) for k, v in outs.items() if k != main}
        return SamImage(np.ascontiguousarray(outs[main][:1]), (h, w), (nh, nw), extra)

    def decode_points(self, image: SamImage, points_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One positive point per prompt. points_xy: [B,2] in original pixels.

        Returns (low_res_logits [B,M,256,256] float32, iou [B,M] float32) over the SxS input frame;
        M = 4 for segment-anything's multimask exports (index 0 is the single-mask token, 1..3 the
        multimask outputs), 3 for SAM 2 and Hugging Face exports (the multimask outputs), or 1.
        """
        h, w = image.original_size
        nh, nw = image.input_size
        coords = points_xy.astype(np.float32).reshape(-1, 2) * np.array([nw / w, nh / h], np.float32)
        n = len(coords)
        if n == 0:
            m = 4 if self.spec.layout == "segment-anything" else 3
            return np.zeros((0, m, SAM_LOW_RES, SAM_LOW_RES), np.float32), np.zeros((0, m), np.float32)
        if self.batched:
            return self._decode(image, coords)
        lows, ious = zip(*(self._decode(image, coords[i : i + 1]) for i in range(n)), strict=True)
        return np.concatenate(lows), np.concatenate(ious)

    def _decode(self, image: SamImage, coords: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """[P,2] prompt points in the input frame -> (low_res [P,M,256,256], iou [P,M]): one decoder call."""
        n = len(coords)
        layout = self.spec.layout
        if layout == "segment-anything":
            h, w = image.original_size
            # a padding point (label -1), as segment-anything's predictor adds when no box is given
            pc = np.concatenate([coords[:, None, :], np.zeros((n, 1, 2), np.float32)], axis=1)
            feed = {
                "image_embeddings": image.embeddings,
                "orig_im_size": np.array([h, w], np.float32),
                "point_coords": pc,
                "point_labels": np.tile(np.array([[1.0, -1.0]], np.float32), (n, 1)),
                "mask_input": self._zeros((n, 1, SAM_LOW_RES, SAM_LOW_RES)),
                "has_mask_input": self._zeros((n,)),
            }
        elif layout == "sam2":  # the graph adds the padding point itself
            low_res = self.spec.image_size // 4
            feed = {
                "image_embed": image.embeddings,
                **image.extra,
                "point_coords": coords[:, None, :],
                "point_labels": np.ones((n, 1), np.float32),
                "mask_input": self._zeros((n, 1, low_res, low_res)),
                "has_mask_input": self._zeros((n,)),
            }
        else:  # Hugging Face: prompts on the point-batch axis; the model pads point-only prompts
            feed = {
                SAM_EMBEDDINGS[layout]: image.embeddings,
                **image.extra,
                "input_points": coords[None, :, None, :],
                "input_labels": np.ones((1, n, 1), np.int64),
            }
            if self._boxes:
                feed["input_boxes"] = np.zeros((1, 0, 4), np.float32)
        # official names (and the encoder's outputs, passed on by name) -> this export's decoder names
        feed = {self._in.get(name, name): value for name, value in feed.items()}
        low, iou = self._decoder.run(self._outputs, feed)
        if layout.startswith("hf-"):
            low, iou = low[0], iou[0]
        return low, iou

    def _zeros(self, shape: tuple[int, ...]) -> np.ndarray:
        """A read-only float32 zero array of `shape`, made once per shape: the "no mask prompt" inputs
        (64 MB for 256 prompts of segment-anything's [P,1,256,256]) are the same every call."""
        cache = self.__dict__.setdefault("_zero_inputs", {})
        if shape not in cache:
            if len(cache) >= 4:  # two inputs x (a full and a last, smaller prompt batch)
                cache.clear()
            cache[shape] = np.zeros(shape, np.float32)
            cache[shape].flags.writeable = False
        return cache[shape]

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
    """The CLIP image tower of a bundle (preprocessing + image session) in any layout of
    `schemas.clip_layouts.CLIP_LAYOUTS`, validated at open. Embeddings are L2-normalised here."""

    def __init__(self, folder: str | Path, providers: str = "cpu", threads: int = 0):
        self.folder = Path(folder)
        tower = open_clip_tower(self.folder, "image", providers, threads)
        tower.keep_only([tower.spec.image_input], [tower.spec.image_output], providers, threads)
        self.spec, self.inferred, self.stated = tower.spec, tower.inferred, tower.stated
        self.image_path, self.session = tower.path, tower.session

    def hashes(self) -> dict[str, str]:
        return clip_hashes(self.folder, self.spec)

    def bundle_settings(self) -> dict[str, object]:
        """The whole bundle's settings as a bundle.json would state them and as both towers run: the image
        tower's from this one, the text tower's (names read from its signature, pad and end ids looked up
        in tokenizer.json, the tokenizer class's text rules) from the ClipTextTower the trainer and the
        caption embedder open on the same folder."""
        from liftgs.schemas.text_tower import ClipTextTower

        text = ClipTextTower(self.folder).spec
        return asdict(replace(self.spec, **{name: getattr(text, name) for name in TEXT_TOWER_SETTINGS}))

    def preprocess(self, crops: list[np.ndarray]) -> np.ndarray:
        """Square uint8 RGB crops [S,S,3] -> [B,3,size,size] float32 normalised (area-averaged when
        shrinking, bicubic when enlarging)."""
        s = self.spec.image_size
        out = np.empty((len(crops), 3, s, s), np.float32)
        table = normalise_table(self.spec.mean, self.spec.std, divide=255.0)  # [3,256]: (v/255 - m) / s
        for i, crop in enumerate(crops):
            # area averaging when shrinking, bicubic when enlarging: close to the antialiased PIL resize
            # of CLIP's and SigLIP's processors (tests/test_clip_layouts.py)
            interpolation = cv2.INTER_AREA if crop.shape[0] > s else cv2.INTER_CUBIC
            x = cv2.resize(crop, (s, s), interpolation=interpolation)
            for c in range(3):
                out[i, c] = table[c][x[..., c]]
        return out

    def encode_images(self, pixels: np.ndarray) -> np.ndarray:
        """[B,3,size,size] preprocessed -> [B,F] float32 L2-normalised."""
        (emb,) = self.session.run([self.spec.image_output], {self.spec.image_input: pixels})
        emb = emb.astype(np.float32)
        return emb / np.maximum(np.linalg.norm(emb, axis=-1, keepdims=True), 1e-12)
