"""segment-anything's automatic mask generator, reimplemented over an ONNX SAM bundle.

Same defaults and order of steps as `SamAutomaticMaskGenerator`: a 32x32 point grid per crop, multimask
outputs, predicted-IoU filter 0.88, stability-score filter 0.95 (offset 1.0), box NMS 0.7 within a crop,
optional crop layers with the crop-edge filter and a cross-crop NMS (0.7, smaller crops preferred), optional
cleanup of small holes and islands. Two differences, both for speed: the IoU and stability filters run on
the decoder's 256x256 low-resolution logits (inside the crop's unpadded area), so only kept masks are
upsampled; and the upsampling/cropping is done here from `low_res_masks`, not taken from the decoder's
`masks` output (exports from segment-anything 1.0 freeze that crop to one aspect ratio).

SAM 2 bundles (layouts sam2, hf-sam2) run with SAM2AutomaticMaskGenerator's defaults, which differ from
SAM 1's in one value: the predicted-IoU filter is `sam2_pred_iou_thresh` (0.8) instead of 0.88. SAM 2's
decoders return the 3 multimask outputs only; SAM 2's `use_m2m` refinement (off by default) is not done.
"""

from __future__ import annotations

import math
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from liftgs.labeler.bundles import SamBundle, SamImage
from liftgs.labeler.sam_layouts import SAM2_AMG_PRED_IOU_THRESH, SAM2_FAMILY


@dataclass(frozen=True)
class AmgConfig:
    points_per_side: int = 32
    points_per_batch: int = 64
    pred_iou_thresh: float = 0.88
    sam2_pred_iou_thresh: float = SAM2_AMG_PRED_IOU_THRESH  # used instead with SAM 2 bundles
    stability_score_thresh: float = 0.95
    stability_score_offset: float = 1.0
    box_nms_thresh: float = 0.7
    crop_n_layers: int = 0
    crop_nms_thresh: float = 0.7
    crop_overlap_ratio: float = 512 / 1500
    crop_n_points_downscale_factor: int = 1
    min_mask_region_area: int = 0
    mask_threshold: float = 0.0


@dataclass
class Mask:
    """One generated mask: segmentation [H,W] bool, box (x0, y0, x1, y1) with inclusive max pixel
    coordinates as segment-anything reports them, predicted IoU, stability, the prompt point, its crop."""

    segmentation: np.ndarray
    area: int
    box: np.ndarray
    pred_iou: float
    stability: float
    point: np.ndarray
    crop_box: tuple[int, int, int, int]


@dataclass
class AmgTimings:
    encoder_s: float = 0.0
    decoder_s: float = 0.0
    decoder_calls: int = 0
    other_s: float = 0.0


# ---- geometry helpers (numpy versions of segment-anything's amg utilities) --------------------------
def build_point_grid(n_per_side: int) -> np.ndarray:
    """[n*n, 2] points in [0,1]^2 at cell centres, x varying fastest."""
    offset = 1 / (2 * n_per_side)
    side = np.linspace(offset, 1 - offset, n_per_side)
    xs = np.tile(side[None, :], (n_per_side, 1))
    ys = np.tile(side[:, None], (1, n_per_side))
    return np.stack([xs, ys], axis=-1).reshape(-1, 2)


def generate_crop_boxes(
    im_size: tuple[int, int], n_layers: int, overlap_ratio: float
) -> tuple[list[tuple[int, int, int, int]], list[int]]:
    """Crop boxes (x0, y0, x1, y1) of every layer (layer 0 = the whole image) and their layer indices."""
    im_h, im_w = im_size
    short_side = min(im_h, im_w)
    boxes, layers = [(0, 0, im_w, im_h)], [0]

    def crop_len(orig_len: int, n_crops: int, overlap: int) -> int:
        return math.ceil((overlap * (n_crops - 1) + orig_len) / n_crops)

    for layer in range(n_layers):
        n_crops_per_side = 2 ** (layer + 1)
        overlap = int(overlap_ratio * short_side * (2 / n_crops_per_side))
        w, h = crop_len(im_w, n_crops_per_side, overlap), crop_len(im_h, n_crops_per_side, overlap)
        x0s = [int((w - overlap) * i) for i in range(n_crops_per_side)]
        y0s = [int((h - overlap) * i) for i in range(n_crops_per_side)]
        for x0 in x0s:
            for y0 in y0s:
                boxes.append((x0, y0, min(x0 + w, im_w), min(y0 + h, im_h)))
                layers.append(layer + 1)
    return boxes, layers


def stability_score(logits: np.ndarray, threshold: float, offset: float) -> np.ndarray:
    """[..., H, W] logits -> [...] area(logits > t + offset) / area(logits > t - offset); 1 when empty."""
    inter = np.count_nonzero(logits > threshold + offset, axis=(-2, -1))
    union = np.count_nonzero(logits > threshold - offset, axis=(-2, -1))
    return np.where(union > 0, inter / np.maximum(union, 1), 1.0)


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[N,4] x [M,4] xyxy boxes -> [N,M] IoU (areas as (x1-x0)*(y1-y0), like torchvision)."""
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    wh = np.clip(rb - lt, 0, None)
    inter = wh[..., 0] * wh[..., 1]
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)


def nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Greedy NMS (torchvision.ops.nms semantics): indices kept, by decreasing score."""
    if len(boxes) == 0:
        return np.zeros(0, np.int64)
    order = np.argsort(-scores, kind="stable")
    iou = box_iou(boxes[order], boxes[order])
    suppressed = np.zeros(len(order), bool)
    keep = []
    for i in range(len(order)):
        if suppressed[i]:
            continue
        keep.append(order[i])
        suppressed |= iou[i] > iou_threshold
    return np.asarray(keep, np.int64)


def mask_boxes(masks: np.ndarray) -> np.ndarray:
    """[N,H,W] bool -> [N,4] xyxy with inclusive max coordinates; [0,0,0,0] for empty masks."""
    boxes = np.zeros((len(masks), 4), np.float64)
    if len(masks) == 0:
        return boxes
    rows, cols = masks.any(axis=2), masks.any(axis=1)
    for arr, lo, hi in ((cols, 0, 2), (rows, 1, 3)):
        has = arr.any(axis=1)
        first = np.argmax(arr, axis=1)
        last = arr.shape[1] - 1 - np.argmax(arr[:, ::-1], axis=1)
        boxes[:, lo] = np.where(has, first, 0)
        boxes[:, hi] = np.where(has, last, 0)
    return boxes


def is_box_near_crop_edge(
    boxes: np.ndarray, crop_box: tuple[int, ...], orig_box: tuple[int, ...], atol: float = 20.0
) -> np.ndarray:
    """[N,4] boxes in crop coordinates -> [N] bool: touches a crop edge that is not an image edge."""
    crop = np.asarray(crop_box, np.float64)
    orig = np.asarray(orig_box, np.float64)
    shifted = boxes + np.array([crop[0], crop[1], crop[0], crop[1]])
    near_crop = np.isclose(shifted, crop[None], atol=atol, rtol=0)
    near_image = np.isclose(shifted, orig[None], atol=atol, rtol=0)
    return np.any(near_crop & ~near_image, axis=1)


def remove_small_regions(mask: np.ndarray, area_thresh: int, mode: str) -> tuple[np.ndarray, bool]:
    """Remove holes ("holes") or islands ("islands") smaller than area_thresh. Returns (mask, changed)."""
    correct_holes = mode == "holes"
    working = (correct_holes ^ mask).astype(np.uint8)
    n_labels, regions, stats, _ = cv2.connectedComponentsWithStats(working, 8)
    sizes = stats[:, -1][1:]
    small = [i + 1 for i, s in enumerate(sizes) if s < area_thresh]
    if not small:
        return mask, False
    fill = [0, *small]
    if not correct_holes:
        fill = [i for i in range(n_labels) if i not in fill] or [int(np.argmax(sizes)) + 1]
    return np.isin(regions, fill), True


# ---- the generator ------------------------------------------------------------------------------------
class MaskGenerator:
    """Automatic masks for whole images from a SamBundle."""

    def __init__(self, sam: SamBundle, config: AmgConfig | None = None):
        self.sam = sam
        self.config = config or AmgConfig()
        c = self.config
        self.point_grids = [
            build_point_grid(int(c.points_per_side / (c.crop_n_points_downscale_factor**i)))
            for i in range(c.crop_n_layers + 1)
        ]
        self.timings = AmgTimings()
        self._pool = ThreadPoolExecutor(max_workers=1)

    def generate(self, image: np.ndarray) -> list[Mask]:
        """image: [H,W,3] uint8 RGB -> masks, before painting (segment-anything's output order)."""
        c = self.config
        h, w = image.shape[:2]
        crop_boxes, layers = generate_crop_boxes((h, w), c.crop_n_layers, c.crop_overlap_ratio)
        masks: list[Mask] = []
        for crop_box, layer in zip(crop_boxes, layers, strict=True):
            masks += self._process_crop(image, crop_box, layer, (0, 0, w, h))
        if len(crop_boxes) > 1 and masks:
            boxes = np.stack([m.box for m in masks])
            # prefer masks from smaller crops
            crop_area = np.array(
                [(m.crop_box[2] - m.crop_box[0]) * (m.crop_box[3] - m.crop_box[1]) for m in masks]
            )
            masks = [masks[i] for i in nms(boxes, 1.0 / crop_area, c.crop_nms_thresh)]
        if c.min_mask_region_area > 0:
            masks = self._postprocess_small_regions(
                masks, c.min_mask_region_area, max(c.box_nms_thresh, c.crop_nms_thresh)
            )
        return masks

    def _process_crop(
        self,
        image: np.ndarray,
        crop_box: tuple[int, int, int, int],
        layer: int,
        orig_box: tuple[int, int, int, int],
    ) -> list[Mask]:
        c = self.config
        x0, y0, x1, y1 = crop_box
        crop = np.ascontiguousarray(image[y0:y1, x0:x1])
        t = time.perf_counter()
        encoded = self.sam.encode(crop)
        self.timings.encoder_s += time.perf_counter() - t
        ch, cw = crop.shape[:2]
        points = self.point_grids[layer] * np.array([cw, ch])
        nh, nw = encoded.input_size
        low_h, low_w = math.ceil(nh / 4), math.ceil(nw / 4)  # unpadded part of the 256x256 low-res frame
        kept: list[tuple[np.ndarray, ...]] = []
        pending: Future | None = None
        for lo in range(0, len(points), c.points_per_batch):
            batch = points[lo : lo + c.points_per_batch]
            t = time.perf_counter()
            low, iou = self.sam.decode_points(encoded, batch)
            self.timings.decoder_s += time.perf_counter() - t
            self.timings.decoder_calls += 1 if self.sam.batched else len(batch)
            # filter this batch in a worker while the decoder runs the next one (both release the GIL)
            if pending is not None:
                kept.append(pending.result())
            pending = self._pool.submit(self._filter, encoded, low, iou, batch, low_h, low_w)
        if pending is not None:
            kept.append(pending.result())
        t = time.perf_counter()
        if sum(len(k[0]) for k in kept) == 0:
            return []
        low = [m for block in kept for m in block[0]]  # views into each batch's kept logits, no copy
        iou, stab, pts, boxes = (np.concatenate([k[i] for k in kept]) for i in range(1, 5))
        ok = ~is_box_near_crop_edge(boxes, crop_box, orig_box) & (boxes[:, 2] >= 0)
        low = [low[k] for k in np.flatnonzero(ok)]
        iou, stab, pts, boxes = iou[ok], stab[ok], pts[ok], boxes[ok]
        order = nms(boxes, iou, c.box_nms_thresh)
        full_h, full_w = orig_box[3], orig_box[2]
        out = []
        for i in order:
            mask = self.sam.upsample_one(encoded, low[i]) > c.mask_threshold
            if crop_box != orig_box:
                full = np.zeros((full_h, full_w), bool)
                full[y0:y1, x0:x1] = mask
                mask = full
            box = boxes[i] + np.array([x0, y0, x0, y0])
            out.append(
                Mask(
                    mask,
                    int(mask.sum()),
                    box,
                    float(iou[i]),
                    float(stab[i]),
                    pts[i] + np.array([x0, y0]),
                    crop_box,
                )
            )
        self.timings.other_s += time.perf_counter() - t
        return out

    def _filter(
        self, encoded: SamImage, low: np.ndarray, iou: np.ndarray, points: np.ndarray, low_h: int, low_w: int
    ) -> tuple[np.ndarray, ...]:
        """Predicted-IoU then stability filter of one decoder batch on the low-res logits inside the
        unpadded area, then the full-size box of each kept mask (one mask at a time, no [K,H,W] stack).

        low [B,M,256,256], iou [B,M], points [B,2] -> kept (logits [K,256,256], iou [K], stability [K],
        points [K,2], boxes [K,4] xyxy inclusive, -1 for an empty mask); only candidates are copied."""
        c = self.config
        first = 1 if low.shape[1] == 4 else 0  # multimask export: outputs 1..3 (0 = single-mask token)
        scores = iou[:, first:]
        sam2 = self.sam.spec.layout in SAM2_FAMILY
        rows, cols = np.nonzero(scores > (c.sam2_pred_iou_thresh if sam2 else c.pred_iou_thresh))
        stab = stability_score(
            low[rows, cols + first, :low_h, :low_w], c.mask_threshold, c.stability_score_offset
        )
        good = stab >= c.stability_score_thresh
        rows, cols = rows[good], cols[good]
        kept = low[rows, cols + first]
        boxes = np.full((len(kept), 4), -1.0)
        for k, logits in enumerate(kept):
            mask = (self.sam.upsample_one(encoded, logits) > c.mask_threshold).view(np.uint8)
            x, y, bw, bh = cv2.boundingRect(mask)
            if bw > 0:
                boxes[k] = (x, y, x + bw - 1, y + bh - 1)
        return kept, scores[rows, cols], stab[good], points[rows], boxes

    @staticmethod
    def _postprocess_small_regions(masks: list[Mask], min_area: int, nms_thresh: float) -> list[Mask]:
        if not masks:
            return masks
        cleaned, scores = [], []
        for m in masks:
            mask, changed = remove_small_regions(m.segmentation, min_area, "holes")
            unchanged = not changed
            mask, changed = remove_small_regions(mask, min_area, "islands")
            unchanged = unchanged and not changed
            cleaned.append(mask)
            scores.append(float(unchanged))  # prefer masks that needed no change
        boxes = mask_boxes(np.stack(cleaned))
        keep = nms(boxes, np.asarray(scores), nms_thresh)
        out = []
        for i in keep:
            m = masks[i]
            if scores[i] == 0.0:
                m = Mask(
                    cleaned[i], int(cleaned[i].sum()), boxes[i], m.pred_iou, m.stability, m.point, m.crop_box
                )
            out.append(m)
        return out
