"""A tiny randomly initialised Hugging Face VisionEncoderDecoder (ViT encoder, GPT-2 decoder with
cross-attention) exported in the image-to-text ONNX layout real exports have: encoder_model.onnx,
decoder_model.onnx + decoder_with_past_model.onnx (past_key_values.{i}.{decoder,encoder}.{key,value} in,
present.* out), or the two merged into decoder_model_merged.onnx with a `use_cache_branch` If node (the
layout of the Transformers.js repositories, files under onnx/). Tests decode with liftgs and compare with
transformers' own greedy `generate`."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import onnx
import torch
from onnx import TensorProto, helper
from torch import nn

from liftgs.labeler.stubs import export_onnx

VOCAB = 48
LAYERS = 2
IMAGE = 32


def tiny_model(
    seed: int = 0,
    image: int = IMAGE,
    hidden: int = 32,
    layers: int = LAYERS,
    vocab: int = VOCAB,
    patch: int = 8,
):
    """A random ViT + GPT-2 VisionEncoderDecoderModel (eval mode), start token 1, end token 2 (the
    defaults are tiny; benchmarks/bench_captioner.py builds a CPU-realistic one)."""
    from transformers import GPT2Config, VisionEncoderDecoderConfig, VisionEncoderDecoderModel, ViTConfig

    torch.manual_seed(seed)
    heads = max(2, hidden // 64)
    enc = ViTConfig(
        image_size=image, patch_size=patch, hidden_size=hidden, num_hidden_layers=layers,
        num_attention_heads=heads, intermediate_size=2 * hidden, initializer_range=0.5,
    )  # fmt: skip
    dec = GPT2Config(
        vocab_size=vocab, n_positions=64, n_embd=hidden, n_layer=layers, n_head=heads,
        add_cross_attention=True, is_decoder=True, bos_token_id=1, eos_token_id=2, pad_token_id=0,
        initializer_range=0.5,
    )  # fmt: skip
    config = VisionEncoderDecoderConfig.from_encoder_decoder_configs(enc, dec)
    config.decoder_start_token_id, config.pad_token_id, config.eos_token_id = 1, 0, 2
    return VisionEncoderDecoderModel(config=config).eval()


def _flat(cache) -> list[torch.Tensor]:
    out = []
    for i in range(len(cache.self_attention_cache.layers)):
        self_, cross = cache.self_attention_cache.layers[i], cache.cross_attention_cache.layers[i]
        out += [self_.keys, self_.values, cross.keys, cross.values]
    return out


class _Encoder(nn.Module):
    def __init__(self, model) -> None:
        super().__init__()
        self.model = model

    def forward(self, pixel_values):
        return self.model.encoder(pixel_values=pixel_values).last_hidden_state


class _Decoder(nn.Module):
    def __init__(self, model) -> None:
        super().__init__()
        self.model = model

    def forward(self, input_ids, encoder_hidden_states):
        out = self.model.decoder(
            input_ids=input_ids, encoder_hidden_states=encoder_hidden_states, use_cache=True
        )
        return (out.logits, *_flat(out.past_key_values))


class _DecoderWithPast(nn.Module):
    def __init__(self, model) -> None:
        super().__init__()
        self.model = model

    def forward(self, input_ids, encoder_hidden_states, *past):
        from transformers.cache_utils import DynamicCache, EncoderDecoderCache

        layers = len(past) // 4
        own = DynamicCache(ddp_cache_data=[(past[4 * i], past[4 * i + 1]) for i in range(layers)])
        cross = DynamicCache(ddp_cache_data=[(past[4 * i + 2], past[4 * i + 3]) for i in range(layers)])
        out = self.model.decoder(
            input_ids=input_ids,
            encoder_hidden_states=encoder_hidden_states,
            past_key_values=EncoderDecoderCache(own, cross),
            use_cache=True,
        )
        flat = _flat(out.past_key_values)
        return (out.logits, *[flat[4 * i + j] for i in range(layers) for j in (0, 1)])


def _names(layers: int) -> list[str]:
    return [f"{i}.{p}.{kv}" for i in range(layers) for p in ("decoder", "encoder") for kv in ("key", "value")]


def _axes(prefix: str, names: list[str]) -> dict[str, dict[int, str]]:
    return {prefix + n: {0: "batch", 2: "past" if ".decoder." in n else "encoder_sequence"} for n in names}


def export_tiny_captioner(out: Path, model, merged: bool = False) -> Path:
    """Write `model` in the Hugging Face layout into `out` (ONNX files in out/onnx when merged, like
    Transformers.js); returns `out`."""
    onnx_dir = out / "onnx" if merged else out
    onnx_dir.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():  # the tracer's notes on transformers' Python-side cache logic
        warnings.simplefilter("ignore")
        _export(model, onnx_dir)
    model.eval()  # the exporter restores the wrappers' (training) mode onto the model
    if merged:
        merge_decoders(onnx_dir / "decoder_model.onnx", onnx_dir / "decoder_with_past_model.onnx", onnx_dir)
    model.config.to_json_file(str(out / "config.json"))
    model.generation_config.to_json_file(str(out / "generation_config.json"))
    image = model.config.encoder.image_size
    preprocessor = {
        "do_resize": True, "size": {"height": image, "width": image}, "do_rescale": True,
        "rescale_factor": 1 / 255, "do_normalize": True, "image_mean": [0.5] * 3, "image_std": [0.5] * 3,
    }  # fmt: skip
    (out / "preprocessor_config.json").write_text(json.dumps(preprocessor))
    (out / "tokenizer.json").write_text(json.dumps(word_tokenizer(model.config.decoder.vocab_size)))
    return out


def _export(model, onnx_dir: Path) -> None:
    image = model.config.encoder.image_size
    x = torch.zeros(2, 3, image, image)
    names = _names(model.config.decoder.n_layer)
    own = [n for n in names if ".decoder." in n]
    export_onnx(
        _Encoder(model).eval(), (x,), onnx_dir / "encoder_model.onnx",
        input_names=["pixel_values"], output_names=["last_hidden_state"],
        dynamic_axes={"pixel_values": {0: "batch"}, "last_hidden_state": {0: "batch"}},
    )  # fmt: skip
    with torch.no_grad():
        hidden = model.encoder(pixel_values=x).last_hidden_state
        # the first decoder is traced on a 3-token prefix: traced on one token, transformers' causal mask
        # is skipped and the graph would be wrong for the longer prefixes an export without a cache gets
        prefix = torch.ones(2, 3, dtype=torch.int64)
        ids = torch.ones(2, 1, dtype=torch.int64)
        past = _Decoder(model).eval()(prefix, hidden)[1:]
    export_onnx(
        _Decoder(model).eval(), (prefix, hidden), onnx_dir / "decoder_model.onnx",
        input_names=["input_ids", "encoder_hidden_states"],
        output_names=["logits"] + ["present." + n for n in names],
        dynamic_axes={"input_ids": {0: "batch", 1: "sequence"}, "encoder_hidden_states": {0: "batch"},
                      "logits": {0: "batch", 1: "sequence"}, **_axes("present.", names)},
    )  # fmt: skip
    export_onnx(
        _DecoderWithPast(model).eval(), (ids, hidden, *past), onnx_dir / "decoder_with_past_model.onnx",
        input_names=["input_ids", "encoder_hidden_states"] + ["past_key_values." + n for n in names],
        output_names=["logits"] + ["present." + n for n in own],
        dynamic_axes={"input_ids": {0: "batch", 1: "sequence"}, "encoder_hidden_states": {0: "batch"},
                      "logits": {0: "batch", 1: "sequence"}, **_axes("past_key_values.", names),
                      **{"present." + n: {0: "batch", 2: "total"} for n in own}},
    )  # fmt: skip


def word_tokenizer(size: int = VOCAB) -> dict:
    """A WordLevel tokenizer.json over `size` tokens: <pad>, <s>, </s>, <unk>, then w4, w5, ..."""
    from liftgs.labeler.stubs.clip import tokenizer_json

    special = ["<pad>", "<s>", "</s>", "<unk>"]
    vocab = {t: i for i, t in enumerate(special + [f"w{i}" for i in range(len(special), size)])}
    return tokenizer_json(vocab, special, ("<s>", "</s>"))


def merge_decoders(no_past_path: Path, with_past_path: Path, out_dir: Path) -> Path:
    """decoder_model_merged.onnx: one graph whose `use_cache_branch` input picks the with-past graph or
    the first-step graph in an If node (optimum's merged layout); the with-past branch passes the
    encoder cache through. Removes the two source files."""
    first, later = onnx.load(str(no_past_path)), onnx.load(str(with_past_path))

    def branch(model: onnx.ModelProto, tag: str, outer: set[str], outputs: list[str]) -> onnx.GraphProto:
        graph = model.graph
        rename = {}
        for node in graph.node:
            for name in node.output:
                rename[name] = f"{tag}/{name}"
        for init in graph.initializer:
            rename[init.name] = f"{tag}/{init.name}"
        nodes = []
        for node in graph.node:
            new = onnx.NodeProto()
            new.CopyFrom(node)
            new.name = f"{tag}/{node.name}"
            new.input[:] = [rename.get(n, n) for n in node.input]
            new.output[:] = [rename.get(n, n) for n in node.output]
            nodes.append(new)
        inits = []
        for init in graph.initializer:
            new = onnx.TensorProto()
            new.CopyFrom(init)
            new.name = rename[init.name]
            inits.append(new)
        produced = {o.name: o for o in graph.output}
        outs = []
        for name in outputs:
            if name in produced:
                value = onnx.ValueInfoProto()
                value.CopyFrom(produced[name])
                value.name = rename.get(name, name)
                outs.append(value)
            else:  # an encoder cache entry the with-past graph does not return: pass its input through
                source = "past_key_values." + name[len("present.") :]
                nodes.append(helper.make_node("Identity", [source], [f"{tag}/{name}"]))
                outs.append(helper.make_tensor_value_info(f"{tag}/{name}", TensorProto.FLOAT, None))
        return helper.make_graph(nodes, f"{tag}_branch", [], outs, initializer=inits)

    outputs = [o.name for o in first.graph.output]
    inputs = {i.name: i for i in first.graph.input}
    inputs.update({i.name: i for i in later.graph.input})
    flag = helper.make_tensor_value_info("use_cache_branch", TensorProto.BOOL, [1])
    graph = helper.make_graph(
        [
            helper.make_node(
                "If", ["use_cache_branch"], outputs,
                then_branch=branch(later, "with_past", set(inputs), outputs),
                else_branch=branch(first, "first", set(inputs), outputs),
            )
        ],
        "merged_decoder", [*inputs.values(), flag],
        [helper.make_tensor_value_info(n, TensorProto.FLOAT, None) for n in outputs],
    )  # fmt: skip
    merged = helper.make_model(graph, opset_imports=first.opset_import)
    merged.ir_version = first.ir_version
    path = out_dir / "decoder_model_merged.onnx"
    onnx.save(merged, str(path))
    no_past_path.unlink()
    with_past_path.unlink()
    return path
