"""ONNX Runtime (CPU, float32, all graph optimisations) running fsjax's own ONNX export.

The model is :func:`fsjax.export.export_onnx` of the same variables, so this peer measures
the runtime, not a different network.
"""

from __future__ import annotations

from fsjax import export
from fsjax.config import ModelConfig


def _make(threads: int):
    def make(config: ModelConfig, variables, batch: int):
        from fsjax.bench import random_inputs

        proto = export.export_onnx(config, variables, batch)
        session = export.onnx_session(proto.SerializeToString(), threads)
        image, aux = random_inputs(config, batch)
        return lambda: export.run_onnx(session, image, aux)

    return make


def peers(threads: int, **_options):
    """The ONNX Runtime peer, with ``threads`` intra-op threads."""
    import onnxruntime  # noqa: F401  (fail here, with the reason, when it is absent)

    from fsjax.bench import Peer

    return [Peer("onnxruntime", "inference", "float32", _make(threads))]
