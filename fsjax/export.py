"""Export a trained FreespaceNet for deployment: StableHLO (``jax.export``) or ONNX.

Both artifacts hold the network with its weights baked in, evaluated in inference mode
(batch norm from its running statistics), for a fixed input size and batch:

    image (B, S, S, 3) float32 in [-1, 1]   (and, with the aux branch,)
    aux   (B, S/2, S/2, 3) float32 in [-1, 1]  ->  logits (B, S, S, 2) float32

(:func:`fsjax.preprocess.preprocess` makes both inputs from uint8 frames; channel 1 of the
logits is free space.)

* StableHLO: :func:`export_stablehlo` serializes a :class:`jax.export.Exported`;
  :func:`load_stablehlo` gives back a callable (any JAX backend the artifact was lowered for).
* ONNX: :func:`export_onnx` converts with ``jax2onnx``. It traces the *plain* layer
  formulations (``kernels="xla"``): grouped and transposed convolutions then become single
  ONNX ``Conv`` / ``ConvTranspose`` nodes, which ONNX Runtime and TensorRT run natively,
  instead of the slices and sums of :mod:`fsjax.ops` that only help XLA:CPU.
  Float32 only.

``relu6_as_relu`` (either format) writes ReLU6 as relu(x) - relu(x - 6), the paper's
TensorRT rewrite.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp

from fsjax.config import ModelConfig
from fsjax.errors import FsjaxError
from fsjax.model import inference_fn, input_shapes

FORMATS = ("stablehlo", "onnx")


def _input_specs(config: ModelConfig, batch: int) -> list:
    image, aux = input_shapes(config, batch)
    return [image] if aux is None else [image, aux]


def export_stablehlo(config: ModelConfig, variables: Any, batch: int = 1) -> bytes:
    """Serialized ``jax.export`` artifact of the network (weights included) for ``batch``."""
    exported = jax.export.export(jax.jit(inference_fn(config, variables)))(*_input_specs(config, batch))
    return bytes(exported.serialize())


def load_stablehlo(data: bytes) -> Callable:
    """The callable ``(image[, aux]) -> logits`` of a :func:`export_stablehlo` artifact."""
    return jax.export.deserialize(bytearray(data)).call


def _require_jax2onnx():
    try:
        from jax2onnx import to_onnx
    except ImportError as error:
        raise FsjaxError(f"ONNX export needs the jax2onnx package ({error}); install it with "
                         f"pip install -e '.[bench]'") from None
    return to_onnx


def export_onnx(config: ModelConfig, variables: Any, batch: int = 1, relu6_as_relu: bool = False):
    """ONNX ``ModelProto`` of the network (weights included) for ``batch``, via jax2onnx.

    Inputs are named ``image`` (and ``aux``), the output ``logits``.
    """
    if config.dtype != "float32":
        raise FsjaxError(f"export: ONNX export is float32 only (got dtype {config.dtype}); runtimes "
                         f"such as TensorRT pick lower precision themselves")
    to_onnx = _require_jax2onnx()
    plain = dataclasses.replace(config, relu6_as_relu=relu6_as_relu)
    names = ["image", "aux"][:len(_input_specs(plain, batch))]
    fn = inference_fn(plain, variables, kernels="xla")
    return to_onnx(fn, _input_specs(plain, batch), model_name="freespacenet",
                   input_names=names, output_names=["logits"])


def write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` (via a temporary file, so a failed export leaves nothing)."""
    path = Path(path)
    if path.parent and not path.parent.exists():
        raise FsjaxError(f"{path}: the output folder {path.parent} does not exist")
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_bytes(data)
        tmp.replace(path)
    except OSError as error:
        raise FsjaxError(f"{path}: cannot write the export ({error.strerror or error})") from None


def export(config: ModelConfig, variables: Any, fmt: str, out: Path, batch: int = 1,
           relu6_as_relu: bool = False) -> dict:
    """Export to ``out`` in format ``fmt`` ("stablehlo" or "onnx"); returns a summary dict."""
    if fmt not in FORMATS:
        raise FsjaxError(f"export: format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if relu6_as_relu:
        config = dataclasses.replace(config, relu6_as_relu=True)
    if fmt == "stablehlo":
        data = export_stablehlo(config, variables, batch)
    else:
        data = export_onnx(config, variables, batch, relu6_as_relu).SerializeToString()
    write(out, data)
    inputs = {spec_name: list(spec.shape) for spec_name, spec in
              zip(("image", "aux"), _input_specs(config, batch))}
    return {"format": fmt, "out": str(out), "bytes": len(data), "inputs": inputs,
            "output": {"logits": [batch, config.size, config.size, 2]}, "dtype": config.dtype}


def onnx_session(model_bytes: bytes, threads: int | None = None):
    """An ONNX Runtime CPU session (all graph optimisations on, quiet logging)."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.log_severity_level = 3  # jax2onnx's layout transposes trigger harmless shape notes
    if threads:
        options.intra_op_num_threads = threads
    return ort.InferenceSession(model_bytes, options, providers=["CPUExecutionProvider"])


def run_onnx(session, image, aux=None):
    """Run an :func:`export_onnx` model: ``(image[, aux]) -> logits`` as a NumPy array."""
    feeds = {"image": image} if aux is None else {"image": image, "aux": aux}
    feeds = {i.name: feeds[i.name] for i in session.get_inputs()}
    return session.run(["logits"], feeds)[0]


def load_variables(checkpoint: Path) -> tuple[ModelConfig, Any]:
    """Model config and variables of ``--checkpoint DIR`` (see fsjax.checkpoint)."""
    from fsjax import checkpoint as checkpoint_lib

    config, variables, _ = checkpoint_lib.load_for_inference(Path(checkpoint))
    return config, jax.tree_util.tree_map(jnp.asarray, variables)
