"""An image-to-text ONNX export in Hugging Face's layout (schemas.captions: optimum's encoder +
decoder (+ decoder_with_past or merged) files, config.json, generation_config.json,
preprocessor_config.json, tokenizer.json), run with onnxruntime: greedy decoding or beam search batched
over a frame's segments, with the export's key/value cache when it has one, stopping at EOS or the token
cap."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from liftgs.schemas.bundles import (
    BundleError,
    CaptionerSpec,
    Sig,
    TensorInfo,
    accepted_bundle_json,
    check_signature,
    describe,
    load_spec,
    sha256,
)
from liftgs.schemas.captions import (
    HF_DECODER,
    HF_DECODER_MERGED,
    HF_DECODER_WITH_PAST,
    HF_ENCODER,
    HF_JSON_FILES,
    PAST_PREFIX,
    PRESENT_PREFIX,
)
from liftgs.schemas.onnx_runtime import RenamedSession, open_session

FLOATS = ("float32", "float16")


@dataclass(frozen=True)
class Preprocess:
    """preprocessor_config.json as the pixel pipeline needs it: resize to (height, width), rescale, then
    normalise with mean / std (Hugging Face's image processors)."""

    height: int
    width: int
    do_resize: bool
    rescale: float | None
    mean: np.ndarray | None
    std: np.ndarray | None

    @classmethod
    def read(cls, path: Path, encoder_input: TensorInfo) -> Preprocess:
        data = _read_json(path)
        size = data.get("size", data.get("crop_size"))
        if isinstance(size, int):
            height = width = size
        elif isinstance(size, dict) and "height" in size and "width" in size:
            height, width = int(size["height"]), int(size["width"])
        elif isinstance(size, dict) and "shortest_edge" in size:
            height = width = int(size["shortest_edge"])
        else:  # the encoder's fixed input size, when the export has one
            dims = encoder_input.shape[2:]
            if not all(isinstance(d, int) for d in dims):
                raise BundleError(
                    f"{path}: no 'size' ({{height, width}} or shortest_edge) and no fixed input"
                )
            height, width = int(dims[0]), int(dims[1])
        rescale = float(data.get("rescale_factor", 1 / 255)) if data.get("do_rescale", True) else None
        normalize = data.get("do_normalize", True)
        mean = np.asarray(data.get("image_mean", (0.5, 0.5, 0.5)), np.float32) if normalize else None
        std = np.asarray(data.get("image_std", (0.5, 0.5, 0.5)), np.float32) if normalize else None
        return cls(height, width, bool(data.get("do_resize", True)), rescale, mean, std)

    def __call__(self, images: list[np.ndarray]) -> np.ndarray:
        """[n] uint8 RGB images -> [n,3,height,width] float32 pixel_values."""
        out = np.empty((len(images), 3, self.height, self.width), np.float32)
        for i, image in enumerate(images):
            x = image
            if self.do_resize and x.shape[:2] != (self.height, self.width):
                x = cv2.resize(x, (self.width, self.height), interpolation=cv2.INTER_LINEAR)
            x = x.astype(np.float32)
            if self.rescale is not None:
                x = x * self.rescale
            if self.mean is not None and self.std is not None:
                x = (x - self.mean) / self.std
            out[i] = x.transpose(2, 0, 1)
        return out


def _read_json(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise BundleError(
            f"{path}: missing (a Hugging Face image-to-text export has {', '.join(HF_JSON_FILES)})"
        )
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise BundleError(f"{path}: not readable JSON: {exc}") from None
    if not isinstance(data, dict):
        raise BundleError(f"{path}: expected a JSON object")
    return data


def _token(value: Any) -> list[int]:
    if value is None:
        return []
    return [int(v) for v in value] if isinstance(value, list) else [int(value)]


class OnnxCaptioner:
    """The captioner bundle in `folder` (or its onnx/ subfolder, Transformers.js's place for the ONNX
    files), validated at open before any frame is read."""

    kind = "onnx"

    def __init__(self, folder: str | Path, providers: str = "cpu", threads: int = 0):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise BundleError(f"{self.folder}: captioner bundle folder does not exist")
        onnx_dir = self.folder if (self.folder / HF_ENCODER).is_file() else self.folder / "onnx"
        self.spec = load_spec(self.folder, CaptionerSpec, "captioner")[0]  # bundle.json's renames, if any
        self._read_token_ids()
        self._open_encoder(onnx_dir, providers, threads)
        self._open_decoders(onnx_dir, providers, threads)
        self.model_s = 0.0  # seconds inside onnxruntime calls, summed over this captioner's life
        self.tokenizer = _read_tokenizer(self.folder / "tokenizer.json")

    def _read_token_ids(self) -> None:
        """Start, end and pad token ids and the decoder's head count from config.json and
        generation_config.json (generation's first, then the model's, then its decoder's)."""
        config = _read_json(self.folder / "config.json")
        generation_path = self.folder / "generation_config.json"
        generation = _read_json(generation_path) if generation_path.is_file() else {}
        decoder_config = config.get("decoder", {}) if isinstance(config.get("decoder"), dict) else {}

        def setting(name: str) -> Any:
            for source in (generation, config, decoder_config):
                if source.get(name) is not None:
                    return source[name]
            return None

        start = _token(setting("decoder_start_token_id")) or _token(setting("bos_token_id"))
        self.eos = set(_token(setting("eos_token_id")))
        if not start or not self.eos:
            raise BundleError(
                f"{self.folder}: config.json / generation_config.json name no decoder_start_token_id (or "
                "bos_token_id) and eos_token_id"
            )
        self.start = start[0]
        pad = _token(setting("pad_token_id"))
        self.pad = pad[0] if pad else min(self.eos)
        self.heads = int(decoder_config.get("num_attention_heads", decoder_config.get("n_head", 0)) or 0)

    def _open_encoder(self, onnx_dir: Path, providers: str, threads: int) -> None:
        """The image encoder's session (renamed by bundle.json), its signature checked, and its
        preprocessing (preprocessor_config.json)."""
        self.files = {HF_ENCODER: onnx_dir / HF_ENCODER}
        session = open_session(self.files[HF_ENCODER], providers, threads)
        self.encoder = RenamedSession(session, self.spec.encoder_inputs, self.spec.encoder_outputs)
        enc_in, enc_out = describe(self.encoder.get_inputs()), describe(self.encoder.get_outputs())
        pixel = next((t for t in enc_in if t.name == "pixel_values"), None)
        check_signature(
            self.files[HF_ENCODER],
            enc_in,
            enc_out,
            [Sig("pixel_values", 4, pixel.dtype if pixel and pixel.dtype in FLOATS else "float32")],
            [Sig("last_hidden_state", 3, _dtype(enc_out, "last_hidden_state"))],
            fix=self._fix("encoder"),
        )
        self.pixel_dtype = pixel.dtype if pixel else "float32"
        self.preprocess = Preprocess.read(self.folder / "preprocessor_config.json", pixel)  # type: ignore[arg-type]

    def _open_decoders(self, onnx_dir: Path, providers: str, threads: int) -> None:
        """The text decoder: optimum's pair (decoder_model.onnx, then decoder_with_past_model.onnx when
        present) or its merged decoder (one session for both)."""
        if (onnx_dir / HF_DECODER).is_file():
            self.first = self._decoder(onnx_dir / HF_DECODER, providers, threads, past=False)
            with_past = onnx_dir / HF_DECODER_WITH_PAST
            self.later = (
                self._decoder(with_past, providers, threads, past=True) if with_past.is_file() else None
            )
            self.merged = False
        elif (onnx_dir / HF_DECODER_MERGED).is_file():
            self.first = self.later = self._decoder(
                onnx_dir / HF_DECODER_MERGED, providers, threads, past=True
            )
            self.merged = True
        else:
            raise BundleError(
                f"{onnx_dir}: no {HF_DECODER} (with or without {HF_DECODER_WITH_PAST}) and no "
                f"{HF_DECODER_MERGED}"
            )

    def _fix(self, part: str):
        """check_signature's `fix`: the renames it pairs by rank and dtype, as the bundle.json
        (<part>_inputs / <part>_outputs, official name -> this export's) that would be accepted."""

        def fix(renamed_in: dict[str, str], renamed_out: dict[str, str]) -> str:
            settings = {
                f"{part}_{kind}": names
                for kind, names in (("inputs", renamed_in), ("outputs", renamed_out))
                if names
            }
            bundle_json = self.folder / "bundle.json"
            return "map the official names to this export's: " + accepted_bundle_json(
                bundle_json, "captioner", **settings
            )

        return fix

    def _decoder(self, path: Path, providers: str, threads: int, past: bool) -> Any:
        session = RenamedSession(
            open_session(path, providers, threads), self.spec.decoder_inputs, self.spec.decoder_outputs
        )
        self.files[path.name] = path
        inputs, outputs = describe(session.get_inputs()), describe(session.get_outputs())
        names = {t.name for t in inputs}
        expected_in = [Sig("input_ids", 2, "int64")]
        if "encoder_hidden_states" in names or not past:
            expected_in.append(Sig("encoder_hidden_states", 3, _dtype(inputs, "encoder_hidden_states")))
        pasts = [t for t in inputs if t.name.startswith(PAST_PREFIX)]
        if past and not pasts:
            expected_in.append(Sig(f"{PAST_PREFIX}0.decoder.key", 4, "float32"))
        presents = {t.name for t in outputs if t.name.startswith(PRESENT_PREFIX)}
        expected_out = [Sig("logits", 3, _dtype(outputs, "logits"))]
        expected_out += [
            Sig(PRESENT_PREFIX + t.name[len(PAST_PREFIX) :], 4, t.dtype)
            for t in pasts
            if ".encoder." not in t.name or PRESENT_PREFIX + t.name[len(PAST_PREFIX) :] in presents
        ]
        check_signature(path, inputs, outputs, expected_in, expected_out, fix=self._fix("decoder"))
        known = {"input_ids", "encoder_hidden_states", "encoder_attention_mask", "attention_mask"}
        known |= {"decoder_attention_mask", "use_cache_branch", "position_ids"}
        unknown = [t.name for t in inputs if t.name not in known and not t.name.startswith(PAST_PREFIX)]
        if unknown:
            raise BundleError(f"{path}: decoder inputs this runtime cannot feed: {', '.join(unknown)}")
        return session, {t.name: t for t in inputs}, [t.name for t in outputs]

    def identity(self) -> dict[str, Any]:
        """The provenance of this captioner: kind, folder, every model file's SHA-256."""
        files = {name: sha256(path) for name, path in self.files.items()}
        files["tokenizer.json"] = sha256(self.folder / "tokenizer.json")
        return {"kind": self.kind, "folder": str(self.folder), "sha256": files}

    @property
    def input_side(self) -> int:
        return max(self.preprocess.height, self.preprocess.width)

    def caption(self, images: list[np.ndarray], max_tokens: int) -> list[str]:
        """[n] uint8 RGB prompt images -> n raw captions (greedy decoding, one batch)."""
        return self.decode(self.encode(self.pixels(images)), max_tokens) if images else []

    def pixels(self, images: list[np.ndarray]) -> np.ndarray:
        """[n] uint8 RGB prompt images -> the encoder's pixel_values [n,3,height,width] (its dtype)."""
        return self.preprocess(images).astype(self.pixel_dtype, copy=False)

    def encode(self, pixels: np.ndarray) -> np.ndarray:
        """pixel_values [n,3,height,width] -> the encoder's last_hidden_state [n,N,D]."""
        t = time.perf_counter()
        (hidden,) = self.encoder.run(["last_hidden_state"], {"pixel_values": pixels})
        self.model_s += time.perf_counter() - t
        return hidden

    def decode(
        self, hidden: np.ndarray, max_tokens: int, beams: int = 1, length_penalty: float = 1.0
    ) -> list[str]:
        """Encoder states [n,N,D] -> n raw captions (one batch; greedy with beams=1, else beam search)."""
        tokens = (
            self.generate(hidden, max_tokens)
            if beams == 1
            else self.beam_search(hidden, max_tokens, beams, length_penalty)
        )
        return self.tokenizer.decode_batch(tokens, skip_special_tokens=True)

    def _step(
        self, step: int, ids: np.ndarray, hidden: np.ndarray, cache: dict[str, np.ndarray]
    ) -> np.ndarray:
        """One decoder call: ids [b,t] int64 (the whole prefix; only its last token is fed when the export
        has a cache), hidden [b,N,D]; updates `cache` in place (left empty for an export without one, so
        nothing is kept or reordered that no step reads), returns the last position's logits [b,V]
        float32."""
        use_cache = step > 0 and self.later is not None
        session, inputs, names = self.later if use_cache else self.first  # type: ignore[misc]
        feed = self._feed(inputs, ids, hidden, cache if use_cache else None)
        t = time.perf_counter()
        outs = dict(zip(names, session.run(names, feed), strict=True))
        self.model_s += time.perf_counter() - t
        for name, value in outs.items():
            if self.later is None or not name.startswith(PRESENT_PREFIX):
                continue
            key = name[len(PRESENT_PREFIX) :]
            if use_cache and ".encoder." in key and key in cache:
                continue  # the cross-attention cache is the first step's (merged graphs return dummies)
            cache[key] = value
        return outs["logits"][:, -1].astype(np.float32)

    def _strip(self, rows: list[list[int]]) -> list[list[int]]:
        """Each row up to its first EOS token (excluded)."""
        return [row[: next((i for i, t in enumerate(row) if t in self.eos), len(row))] for row in rows]

    def generate(self, hidden: np.ndarray, max_tokens: int) -> list[list[int]]:
        """Greedy token ids [n][<= max_tokens] (EOS and what follows dropped) for encoder states
        hidden [n,N,D]."""
        n = len(hidden)
        ids = np.full((n, 1), self.start, np.int64)
        done = np.zeros(n, bool)
        cache: dict[str, np.ndarray] = {}
        for step in range(max_tokens):
            token = self._step(step, ids, hidden, cache).argmax(-1)
            token = np.where(done, self.pad, token)
            ids = np.concatenate([ids, token[:, None]], axis=1)
            done |= np.isin(token, list(self.eos))
            if done.all():
                break
        return self._strip(ids[:, 1:].tolist())

    def beam_search(
        self, hidden: np.ndarray, max_tokens: int, beams: int, length_penalty: float = 1.0
    ) -> list[list[int]]:
        """Beam-search token ids [n][<= max_tokens] (EOS dropped) for encoder states hidden [n,N,D]: the
        n segments' `beams` hypotheses decoded as one batch of n*beams rows (the cache reordered as beams
        are chosen). transformers' beam search with its defaults (early_stopping=False): each step keeps
        the best 2*beams (more with several EOS ids) continuations per segment; those among the best
        `beams` that end (EOS, or the token cap) join the segment's finished hypotheses, scored by sum of
        log-probabilities / generated tokens ** length_penalty (the best `beams` kept); the best others
        go on. A segment stops once it holds `beams` finished hypotheses and its best running beam,
        scored at its current length, cannot beat the worst of them."""
        n, width = len(hidden), beams
        eos = np.array(sorted(self.eos))
        hidden = np.repeat(hidden, width, axis=0)  # [n*beams,N,D]
        seqs = np.full((n, width, 1), self.start, np.int64)
        scores = np.full((n, width), -1e9, np.float32)
        scores[:, 0] = 0.0  # the beams start identical: only one of them is expanded
        finished: list[list[tuple[float, list[int]]]] = [[] for _ in range(n)]
        open_ = np.ones(n, bool)  # whether a segment's finished hypotheses can still improve
        cache: dict[str, np.ndarray] = {}
        segment = np.arange(n)[:, None]
        for step in range(max_tokens):
            logits = self._step(step, seqs.reshape(n * width, -1), hidden, cache)  # [n*beams,V]
            vocab = logits.shape[1]
            keep = min(max(2, 1 + len(eos)) * width, width * vocab)
            logp = logits - logits.max(-1, keepdims=True)
            logp -= np.log(np.exp(logp).sum(-1, keepdims=True))
            total = (logp.reshape(n, width, vocab) + scores[:, :, None]).reshape(n, width * vocab)
            top = np.argpartition(-total, keep - 1, axis=1)[:, :keep]  # the best `keep`, any order
            top_scores = np.take_along_axis(total, top, axis=1)
            best_first = np.argsort(-top_scores, axis=1, kind="stable")
            top, top_scores = (np.take_along_axis(a, best_first, axis=1) for a in (top, top_scores))
            beam, token = top // vocab, top % vocab
            ends = np.isin(token, eos) | (step == max_tokens - 1)
            generated = step + 1
            for i in np.flatnonzero(open_ & ends[:, :width].any(1)):  # only the best `beams` can be final
                for k in np.flatnonzero(ends[i, :width]):
                    tokens = [*seqs[i, beam[i, k], 1:].tolist(), int(token[i, k])]
                    finished[i].append((float(top_scores[i, k]) / generated**length_penalty, tokens))
                finished[i] = sorted(finished[i], key=lambda f: -f[0])[:width]
            running = np.where(ends, -1e9, top_scores)
            order = np.argsort(-running, axis=1, kind="stable")[:, :width]
            chosen = np.take_along_axis(beam, order, axis=1)  # [n,beams] the beam each row continues
            seqs = np.concatenate(
                [seqs[segment, chosen], np.take_along_axis(token, order, axis=1)[..., None]], axis=2
            )
            scores = np.take_along_axis(running, order, axis=1).astype(np.float32)
            rows = (segment * width + chosen).reshape(-1)
            for key, value in cache.items():
                if ".encoder." not in key:  # cross-attention rows are the same for a segment's beams
                    cache[key] = value[rows]
            for i in np.flatnonzero(open_):
                if len(finished[i]) == width and not scores[i, 0] / generated**length_penalty > min(
                    f[0] for f in finished[i]
                ):
                    open_[i] = False
            if not open_.any() or ends.all():
                break
        return self._strip([f[0][1] for f in finished])

    def _feed(
        self,
        inputs: dict[str, TensorInfo],
        ids: np.ndarray,
        hidden: np.ndarray,
        cache: dict[str, np.ndarray] | None,
    ) -> dict[str, np.ndarray]:
        """The decoder's feed for one step: the last token with a cache, every token without one."""
        n, length = ids.shape
        feed: dict[str, np.ndarray] = {"input_ids": ids[:, -1:] if cache is not None else ids}
        if "encoder_hidden_states" in inputs:
            feed["encoder_hidden_states"] = hidden.astype(inputs["encoder_hidden_states"].dtype, copy=False)
        if "encoder_attention_mask" in inputs:
            feed["encoder_attention_mask"] = np.ones(hidden.shape[:2], np.int64)
        for name in ("attention_mask", "decoder_attention_mask"):
            if name in inputs:
                feed[name] = np.ones((n, length), np.int64)
        if "position_ids" in inputs:
            feed["position_ids"] = np.arange(length, dtype=np.int64)[None].repeat(n, 0)[
                :, -feed["input_ids"].shape[1] :
            ]
        if "use_cache_branch" in inputs:
            feed["use_cache_branch"] = np.array([cache is not None])
        for name, info in inputs.items():
            if not name.startswith(PAST_PREFIX):
                continue
            key = name[len(PAST_PREFIX) :]
            if cache is not None and key in cache:
                feed[name] = cache[key]
            else:  # a merged graph's first step: an empty cache of the declared heads and width
                heads = info.shape[1] if isinstance(info.shape[1], int) else self.heads
                width = info.shape[3] if isinstance(info.shape[3], int) else None
                if not heads or width is None:
                    raise BundleError(
                        f"{name}: cache shape {list(info.shape)} has no fixed heads / head size"
                    )
                feed[name] = np.zeros((n, heads, 0, width), info.dtype)
        return feed


def _dtype(nodes: list[TensorInfo], name: str) -> str:
    """The dtype `name` has if it is float16, else float32 (what the check then expects)."""
    found = next((t.dtype for t in nodes if t.name == name), "float32")
    return found if found in FLOATS else "float32"


def _read_tokenizer(path: Path) -> Any:
    """The captioner's Hugging Face tokenizer (tokenizers.Tokenizer) from its tokenizer.json."""
    from tokenizers import Tokenizer

    if not path.is_file():
        raise BundleError(f"{path}: missing (the captioner's Hugging Face tokenizer)")
    try:
        return Tokenizer.from_file(str(path))
    except Exception as exc:
        raise BundleError(f"{path}: not a Hugging Face tokenizer.json: {exc}") from None
