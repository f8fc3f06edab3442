"""OpenVINO (CPU) running the PyTorch transcription's own NCHW ONNX export: float32, bfloat16
(``INFERENCE_PRECISION_HINT``) and int8 (the same quantizer as fsjax's, ONNX Runtime static
QDQ, calibrated on random inputs: only its speed is measured here).

This is the peer of fsjax-openvino: same network, same weights, same runtime — so the ratio
of the two measures what fsjax's export layout costs OpenVINO against a native NCHW graph.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from fsjax.config import ModelConfig

_FOLDER = tempfile.mkdtemp(prefix="fsjax-openvino-peer-")


def _nchw_export(config: ModelConfig, variables, batch: int) -> Path:
    import torch

    from fsjax.peers.torch_freespace import from_fsjax

    path = Path(_FOLDER) / f"nchw-{config.size}-b{batch}.onnx"
    if not path.exists():
        net = from_fsjax(config, variables)
        s = config.size
        inputs = (torch.zeros(batch, 3, s, s), torch.zeros(batch, 3, s // 2, s // 2) if config.aux else None)
        names = ["image", "aux"] if config.aux else ["image"]
        torch.onnx.export(net, inputs, str(path), input_names=names, output_names=["logits"],
                          opset_version=17, dynamo=False)
    return path


def _int8(path: Path, feeds: dict) -> Path:
    from onnxruntime.quantization import (CalibrationDataReader, QuantFormat, QuantType,
                                          quantize_static)

    from fsjax.bench import BENCH_CALIBRATION_FRAMES

    target = path.with_name(path.stem + "-int8.onnx")
    if not target.exists():
        class Reader(CalibrationDataReader):
            def __init__(self):
                self.items = iter([feeds] * BENCH_CALIBRATION_FRAMES)

            def get_next(self):
                return next(self.items, None)

        quantize_static(str(path), str(target), Reader(), quant_format=QuantFormat.QDQ, per_channel=True,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8)
    return target


def _make(precision: str, threads: int):
    def make(config: ModelConfig, variables, batch: int):
        import openvino as ov

        from fsjax.bench import random_inputs

        image, aux = random_inputs(config, batch)
        feeds = {"image": np.ascontiguousarray(image.transpose(0, 3, 1, 2))}
        if aux is not None:
            feeds["aux"] = np.ascontiguousarray(aux.transpose(0, 3, 1, 2))
        path = _nchw_export(config, variables, batch)
        if precision == "int8":
            path = _int8(path, feeds)
        hint = "bf16" if precision == "bfloat16" else "f32"
        compiled = ov.Core().compile_model(str(path), "CPU", {
            "INFERENCE_PRECISION_HINT": hint, "INFERENCE_NUM_THREADS": threads, "PERFORMANCE_HINT": "LATENCY"})
        request = compiled.create_infer_request()
        return lambda: request.infer(feeds)["logits"]

    return make


def peers(threads: int, **_options):
    """OpenVINO on the NCHW export at float32, bfloat16 and int8, with ``threads`` threads."""
    import openvino  # noqa: F401  (fail here, with the reason, when it is absent)
    import torch  # noqa: F401

    from fsjax.bench import Peer

    return [Peer("openvino-nchw", "inference", precision, _make(precision, threads))
            for precision in ("float32", "bfloat16", "int8")]
