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
  jax2onnx keeps fsjax's NHWC layout by wrapping every convolution in a pair of
  ``Transpose`` nodes; :func:`lay_out` cancels them (ONNX Runtime's transpose optimizer,
  saved), so the graph is NCHW inside, NHWC only at its three ends, and OpenVINO runs it as
  fast as an NCHW export of the same network (measured: ``fsjax bench`` times
  fsjax-openvino beside the openvino peer, the PyTorch transcription's NCHW export). Float32; :func:`quantize_onnx` makes the calibrated int8 graph.

``relu6_as_relu`` (either format) writes ReLU6 as relu(x) - relu(x - 6), the paper's
TensorRT rewrite.
"""

from __future__ import annotations

import contextlib
import dataclasses
import sys
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from fsjax.config import ModelConfig
from fsjax.errors import FsjaxError
from fsjax.model import inference_fn, input_shapes

FORMATS = ("stablehlo", "onnx")
PRECISIONS = ("float32", "int8")
CALIBRATION_FRAMES = 32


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


def export_onnx(config: ModelConfig, variables: Any, batch: int = 1, relu6_as_relu: bool = False,
                layout: bool = True):
    """ONNX ``ModelProto`` of the network (weights included) for ``batch``, via jax2onnx,
    laid out for the runtimes (:func:`lay_out`) unless ``layout`` is False.

    Inputs are named ``image`` (and ``aux``), the output ``logits``.
    """
    if config.dtype != "float32":
        raise FsjaxError(f"export: ONNX export is float32 only (got dtype {config.dtype}); runtimes "
                         f"such as TensorRT pick lower precision themselves")
    to_onnx = _require_jax2onnx()
    plain = dataclasses.replace(config, relu6_as_relu=relu6_as_relu)
    names = ["image", "aux"][:len(_input_specs(plain, batch))]
    fn = inference_fn(plain, variables, kernels="xla")  # the plain (XLA) layers above
    proto = to_onnx(fn, _input_specs(plain, batch), model_name="freespacenet",
                    input_names=names, output_names=["logits"])
    return lay_out(proto) if layout else proto


def lay_out(proto):
    """The same graph with jax2onnx's per-convolution NHWC<->NCHW ``Transpose`` pairs
    cancelled: ONNX Runtime's transpose optimizer at its *basic* level (standard ONNX ops
    only, so any runtime reads the result), saved. The optimizer's stale shape annotations
    and unused operator-set imports are dropped."""
    import tempfile

    import onnx
    try:
        import onnxruntime as ort
    except ImportError as error:
        raise FsjaxError(f"ONNX export needs onnxruntime to lay the graph out ({error}); install "
                         f"it with pip install -e '.[export]'") from None

    with tempfile.TemporaryDirectory() as folder:
        options = ort.SessionOptions()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
        options.optimized_model_filepath = str(Path(folder) / "laid.onnx")
        options.log_severity_level = 3
        ort.InferenceSession(proto.SerializeToString(), options, providers=["CPUExecutionProvider"])
        laid = onnx.load(options.optimized_model_filepath)
    del laid.graph.value_info[:]
    used = {node.domain for node in laid.graph.node}
    kept = [o for o in laid.opset_import if o.domain in used or o.domain in ("", "ai.onnx")]
    del laid.opset_import[:]
    laid.opset_import.extend(kept)
    return laid


def calibration_frames(spec: str, count: int = CALIBRATION_FRAMES, split: str = "train"):
    """Up to ``count`` uint8 frames of the dataset ``spec`` (evenly spread over the split)."""
    from fsjax.data.spec import load_dataset

    frames = load_dataset(spec, split).frames
    if len(frames) == 0:
        raise FsjaxError(f"--calibration {spec}: no frames in its {split} split")
    picks = np.linspace(0, len(frames) - 1, min(count, len(frames))).round().astype(int)
    return np.asarray(frames)[np.unique(picks)]


# ONNX Runtime's Entropy calibrator is left out: quantize_static (1.32) runs it with 128 bins
# and 128 quantized bins, so its KL search has one candidate, the MinMax range (measured: the
# same scales as minmax).
CALIBRATION_METHODS = ("minmax", "percentile")


def quantize_onnx(float_model: bytes, config: ModelConfig, frames, method: str = "minmax",
                  progress: Callable[[str], None] | None = None) -> bytes:
    """Calibrated int8 ONNX (QDQ) of a float32 :func:`export_onnx` model (bytes).

    The quantizer is ONNX Runtime's static quantization (``quantize_static``): int8 weights
    per output channel, uint8 activations with ranges from ``frames`` (uint8 ``(N, H, W, 3)``,
    preprocessed by fsjax as in inference), chosen by ``method``: ``minmax`` (the observed
    range) or ``percentile`` (the 0.0005th and 99.9995th percentiles: outliers clipped).
    Why this quantizer rather than NNCF: it writes plain QuantizeLinear/DequantizeLinear pairs
    that *both* runtimes run as int8 (OpenVINO fuses them into its int8 kernels as fast as
    NNCF's own output, measured); NNCF 3.4's ONNX output fails ONNX Runtime 1.32's QDQ fusion
    ("output_dtype INT8 does not match y_zero_point type UINT8"), so one artifact could not
    serve both.

    Calibration runs the float graph, unoptimised, once per frame: its cost grows with the
    frame count times S² (at 512 about half of the quantization's time), the rest does not.
    ``progress`` hears of each calibration frame as ONNX Runtime takes it.
    """
    import tempfile

    from onnxruntime.quantization import (CalibrationDataReader, CalibrationMethod, QuantFormat,
                                          QuantType, quantize_static)

    from fsjax import preprocess

    methods = dict(zip(CALIBRATION_METHODS, (CalibrationMethod.MinMax, CalibrationMethod.Percentile)))
    if method not in methods:
        raise FsjaxError(f"calibration method: must be one of {', '.join(CALIBRATION_METHODS)}, "
                         f"got {method!r}")

    # one jitted call for all frames: eager, each frame paid for its ops' dispatch and compiles
    images, auxes = jax.jit(preprocess.preprocess, static_argnums=(1, 2))(
        jnp.asarray(frames, jnp.uint8), config.size, config.keep)
    images, auxes = np.asarray(images, np.float32), np.asarray(auxes, np.float32)
    feeds = [{"image": images[i:i + 1], **({"aux": auxes[i:i + 1]} if config.aux else {})}
             for i in range(len(images))]

    class Frames(CalibrationDataReader):
        def __init__(self):
            self.items = iter(enumerate(feeds, 1))

        def get_next(self):
            index, feed = next(self.items, (None, None))
            if feed is not None and progress is not None:
                progress(f"int8 calibration: frame {index}/{len(feeds)} at {config.size}x{config.size}")
            return feed

    with tempfile.TemporaryDirectory() as folder:
        source, target = Path(folder) / "float.onnx", Path(folder) / "int8.onnx"
        source.write_bytes(float_model)
        with contextlib.redirect_stdout(sys.stderr):  # the percentile calibrator prints
            quantize_static(str(source), str(target), Frames(), quant_format=QuantFormat.QDQ,
                            per_channel=True, activation_type=QuantType.QUInt8,
                            weight_type=QuantType.QInt8, calibrate_method=methods[method],
                            # percentile: an asymmetric range (its default symmetric one spends
                            # half the uint8 codes on negative values a ReLU never makes)
                            extra_options={"CalibTensorRangeSymmetric": False})
        return target.read_bytes()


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
           relu6_as_relu: bool = False, precision: str = "float32",
           calibration: str | None = None) -> dict:
    """Export to ``out`` in format ``fmt`` ("stablehlo" or "onnx"); returns a summary dict.
    ``precision`` "int8" (ONNX only) calibrates on frames of the dataset spec ``calibration``."""
    if fmt not in FORMATS:
        raise FsjaxError(f"export: format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if precision not in PRECISIONS:
        raise FsjaxError(f"--precision: must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    if precision == "int8" and (fmt != "onnx" or not calibration):
        raise FsjaxError("--precision int8: needs --format onnx and --calibration SPEC (frames "
                         "to calibrate on, e.g. camvid:DIR)")
    if relu6_as_relu:
        config = dataclasses.replace(config, relu6_as_relu=True)
    if fmt == "stablehlo":
        data = export_stablehlo(config, variables, batch)
    else:
        data = export_onnx(config, variables, batch, relu6_as_relu).SerializeToString()
        if precision == "int8":
            data = quantize_onnx(data, config, calibration_frames(calibration))
    write(out, data)
    inputs = {spec_name: list(spec.shape) for spec_name, spec in
              zip(("image", "aux"), _input_specs(config, batch))}
    return {"format": fmt, "out": str(out), "bytes": len(data), "inputs": inputs,
            "output": {"logits": [batch, config.size, config.size, 2]}, "dtype": config.dtype,
            "precision": precision}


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
    return config, jax.device_put(variables)
