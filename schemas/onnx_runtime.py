"""onnxruntime sessions for every bundle runtime (the SAM bundle, both CLIP towers, the captioner): the
runtime loaded on first use with its telemetry off, providers by name, sessions that name the file they
could not open, subgraph sessions of one file. Importing this module loads nothing and sets nothing."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, NamedTuple

from liftgs.schemas.bundles import BundleError, check_signature, describe
from liftgs.schemas.cpu import thread_limit


def no_onnxruntime_telemetry() -> None:
    """Call before onnxruntime is imported: onnxruntime 1.32 looks up Microsoft's telemetry host
    (mobile.events.data.microsoft.com) unless ORT_DISABLE_TELEMETRY is set when it loads. liftgs runs on
    users' private scans and never phones home; the runtimes also call
    `onnxruntime.disable_telemetry_events()` once it is loaded."""
    os.environ["ORT_DISABLE_TELEMETRY"] = "1"


def onnxruntime() -> Any:
    """The onnxruntime module, imported on first use with its telemetry off (no_onnxruntime_telemetry
    before it loads, disable_telemetry_events after)."""
    no_onnxruntime_telemetry()
    import onnxruntime as ort

    ort.disable_telemetry_events()
    return ort


def providers_for(name: str) -> list[str]:
    """onnxruntime providers for "cpu" or "cuda" (CUDA falls back to CPU for unsupported nodes only)."""
    if name == "cpu":
        return ["CPUExecutionProvider"]
    if name == "cuda":
        if "CUDAExecutionProvider" not in onnxruntime().get_available_providers():
            raise BundleError(
                "--providers cuda: this onnxruntime has no CUDAExecutionProvider "
                "(install onnxruntime-gpu: pip install 'liftgs[gpu]')"
            )
        return ["CUDAExecutionProvider", "CPUExecutionProvider"]
    raise BundleError(f"unknown providers {name!r}, expected 'cpu' or 'cuda'")


def _options(threads: int) -> Any:
    """Session options with `threads` intra-op threads; 0: schemas.cpu.thread_limit() (the cores this
    process may use: its affinity capped by a cgroup CPU quota, or LIFTGS_THREADS). onnxruntime's own
    choice (0 there) is the machine's physical cores whatever the affinity or quota: in a container
    limited to 2 CPUs on a large host that is many more threads than cores."""
    options = onnxruntime().SessionOptions()
    options.intra_op_num_threads = threads or thread_limit()
    options.log_severity_level = 3
    return options


def open_session(path: Path, providers: str = "cpu", threads: int = 0) -> Any:
    """An InferenceSession of the ONNX file at `path` (`threads` intra-op threads, 0: the cores this process
    may use, see _options); BundleError naming the file when it is missing or not a loadable model."""
    if not path.is_file():
        raise BundleError(f"{path}: ONNX file is missing")
    try:
        return onnxruntime().InferenceSession(
            str(path), sess_options=_options(threads), providers=providers_for(providers)
        )
    except BundleError:
        raise
    except Exception as exc:
        raise BundleError(f"{path}: not a loadable ONNX model: {exc}") from None


def pruned_session(
    path: Path,
    outputs: list[str],
    providers: str = "cpu",
    threads: int = 0,
    inputs: list[str] | None = None,
) -> Any:
    """A session of the subgraph of the model at `path` that computes `outputs` from `inputs` (default:
    every input of the model, so the same feed serves both)."""
    model = subgraph(path, outputs, inputs)
    return onnxruntime().InferenceSession(
        model, sess_options=_options(threads), providers=providers_for(providers)
    )


def check_session(session: Any, path: Path, inputs: list, outputs: list, fix=None) -> None:
    """The session's signature against the expected one (schemas.bundles.check_signature; `fix` turns
    pairable renames into the bundle.json line a refusal prints)."""
    inputs_found, outputs_found = describe(session.get_inputs()), describe(session.get_outputs())
    check_signature(path, inputs_found, outputs_found, inputs, outputs, fix=fix)


def subgraph(path: Path, outputs: list[str], inputs: list[str] | None = None) -> bytes:
    """The serialized subgraph of the ONNX model at `path` that computes `outputs` from `inputs` (default:
    every input of the model, so the same feed serves both). For one file holding several models (both
    CLIP towers) and for dropping outputs the labeler does not use. onnx is imported here only."""
    import onnx
    import onnx.utils

    model = onnx.load(str(path))
    inputs = inputs or [i.name for i in model.graph.input]
    return onnx.utils.Extractor(model).extract_model(inputs, outputs).SerializeToString()


class _Tensor(NamedTuple):
    name: str
    shape: list[Any]
    type: str


class RenamedSession:
    """A session whose tensors go by their official names: `inputs` / `outputs` map official names to the
    export's (bundle.json's renames); get_inputs / get_outputs show the official names, run takes and
    returns them. Names without a rename pass through."""

    def __init__(self, session: Any, inputs: dict[str, str], outputs: dict[str, str]):
        self.session, self.inputs, self.outputs = session, dict(inputs), dict(outputs)
        self._official_in = {v: k for k, v in self.inputs.items()}
        self._official_out = {v: k for k, v in self.outputs.items()}

    def get_inputs(self) -> list[_Tensor]:
        return [
            _Tensor(self._official_in.get(n.name, n.name), n.shape, n.type) for n in self.session.get_inputs()
        ]

    def get_outputs(self) -> list[_Tensor]:
        return [
            _Tensor(self._official_out.get(n.name, n.name), n.shape, n.type)
            for n in self.session.get_outputs()
        ]

    def run(self, names: list[str], feed: dict[str, Any]) -> list[Any]:
        renamed = {self.inputs.get(k, k): v for k, v in feed.items()}
        return self.session.run([self.outputs.get(n, n) for n in names], renamed)
