"""The public scene-parsing model as a peer: DeepLabV3+ MobileNetV2 on ADE20K, int8 per channel
(MLPerf Mobile's ``deeplabv3_mnv2_ade20k_int8.tflite``), on TensorFlow Lite with XNNPACK.

A different network from fsjax's (5.28 G multiply-adds per 512² frame against fsjax's 22.9 G,
docs/DESIGN.md "Scene-parsing weights"), with a fixed 1x512x512 uint8 input: it is timed only
at size 512, batch 1 (at other sizes its row is skipped, saying so). Its rows carry
``network`` and get no fsjax/peer ratio. Weights are the file's own (``variables`` are not used).

The file is ``--peer-model PATH``, else the first ``deeplabv3_mnv2_ade20k_int8.tflite`` in
``$FSJAX_ASSETS``, ``./``, ``~/.cache/fsjax/``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fsjax.config import ModelConfig

NAME = "deeplabv3-tflite"
MODEL_NAME = "deeplabv3_mnv2_ade20k_int8.tflite"
NETWORK = "DeepLabV3+ MobileNetV2 ADE20K (32 classes)"
SIZE = 512


def find_model(explicit: str | Path | None = None) -> Path | None:
    """The .tflite file (see the module docstring); None when there is none."""
    from fsjax.demo import find_asset

    return find_asset(MODEL_NAME, explicit, "--peer-model")


def load(path: str | Path, threads: int):
    """``(interpreter, run)``: the model on XNNPACK with ``threads`` threads; ``run(frame)`` takes a
    uint8 ``(1, 512, 512, 3)`` frame and returns the ``(1, 512, 512)`` int32 class map."""
    from ai_edge_litert.interpreter import Interpreter

    interpreter = Interpreter(model_path=str(path), num_threads=threads)
    interpreter.allocate_tensors()
    (source,), (target,) = interpreter.get_input_details(), interpreter.get_output_details()

    def run(frame):
        interpreter.set_tensor(source["index"], frame)
        interpreter.invoke()
        return interpreter.get_tensor(target["index"])

    return interpreter, run


def _make(path: Path | None, threads: int):
    def make(config: ModelConfig, variables, batch: int):
        from fsjax.bench import PeerUnavailable

        if path is None:
            raise PeerUnavailable(f"no {MODEL_NAME} in $FSJAX_ASSETS, ./ or ~/.cache/fsjax/ "
                                  f"(give it with --peer-model PATH)")
        if (config.size, batch) != (SIZE, 1):
            raise PeerUnavailable(f"fixed 1x{SIZE}x{SIZE} input: timed at size {SIZE}, batch 1 only")
        _, run = load(path, threads)
        frame = np.random.default_rng(0).integers(0, 256, (1, SIZE, SIZE, 3), np.uint8)
        return lambda: run(frame)

    return make


def peers(threads: int, peer_model: str | Path | None = None, **_options):
    """The TFLite DeepLab peer with ``threads`` XNNPACK threads; ``peer_model`` its file."""
    try:
        import ai_edge_litert.interpreter  # noqa: F401  (fail here, with the reason, when it is absent)
    except ImportError as error:
        raise ImportError(f"{error}; pip install -e '.[bench]' (or '.[teacher]')") from None

    from fsjax.bench import Peer

    return [Peer(NAME, "inference", "int8", _make(find_model(peer_model), threads), network=NETWORK)]
