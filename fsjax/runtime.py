"""Where the network runs: JAX (XLA), ONNX Runtime or OpenVINO, at float32, bfloat16 or int8.

A :class:`Predictor` is the network as fsjax's pipeline and evaluation call it:
``apply(variables, image, aux) -> logits`` — the signature of ``FreespaceNet.apply``, traceable
under ``jit`` and ``vmap``. Everything around the network (preprocessing, the freespace map,
border extraction, projection, metrics) stays fsjax's own JAX code, so every output is made the
same way whichever runtime computes the logits.

* ``jax``: ``FreespaceNet.apply`` with the precision as the model's dtype (float32, bfloat16).
* ``onnxruntime`` / ``openvino``: the checkpoint's ONNX export (:func:`fsjax.export.export_onnx`,
  laid out for the runtimes), exported on first use and cached next to the checkpoint, keyed
  by step, size and precision (``<checkpoint>/export/freespacenet-step<N>-<S>-<float32|int8>.onnx``).
  The runtime is called from inside the jitted program through ``jax.pure_callback``; the
  weights are the runtime's, so ``variables`` is ignored. bfloat16 is OpenVINO's
  ``INFERENCE_PRECISION_HINT`` on the float32 graph; int8 is the calibrated QDQ graph of
  :func:`fsjax.export.quantize_onnx` (both runtimes run it).

:func:`add_runtime_arguments` and :func:`predictor_from_args` give every command (infer, eval,
bench, the ROS 2 node) the same ``--runtime`` / ``--precision`` flags::

    add_runtime_arguments(parser)                       # building the parser
    config, variables, meta = checkpoint.load_for_inference(Path(args.checkpoint))
    predictor = predictor_for(RuntimeOptions.from_fields(args), config, variables, meta,
                              args.checkpoint)
    run = pipeline.freeze(pipeline.make_pipeline(config, camera, network=predictor.apply), variables)
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any, Callable

# jax and numpy are imported where used: the CLI builds its parser from this module

from fsjax.config import ModelConfig
from fsjax.errors import FsjaxError

RUNTIMES = ("jax", "onnxruntime", "openvino")
PRECISIONS = ("float32", "bfloat16", "int8")
INSTALL = "pip install -e '.[deploy]'"
_MODULES = {"onnxruntime": "onnxruntime", "openvino": "openvino"}


@dataclasses.dataclass(frozen=True)
class RuntimeOptions:
    """Where the network runs: the fields behind :func:`add_runtime_arguments`' flags.

    Attributes:
      runtime: one of RUNTIMES.
      precision: one of PRECISIONS; None: the checkpoint's dtype on jax, else float32.
      calibration: int8: dataset spec of the frames to calibrate on (when none is cached).
      export_cache: folder of the cached ONNX exports (None: CHECKPOINT/export; for a shipped
        model, :func:`fsjax.models.export_folder`).
      runtime_threads: threads of the ONNX runtime (None: all cores).
    """

    runtime: str = "jax"
    precision: str | None = None
    calibration: str | None = None
    export_cache: str | None = None
    runtime_threads: int | None = None

    @classmethod
    def from_fields(cls, source: Any) -> "RuntimeOptions":
        """The options ``source`` holds under these fields' names (parsed flags, an
        ``InferOptions``); the ones it lacks take their defaults."""
        return cls(**{f.name: getattr(source, f.name, f.default) for f in dataclasses.fields(cls)})


@dataclasses.dataclass(frozen=True)
class Predictor:
    """The network on one runtime at one precision.

    ``apply(variables, image (..., S, S, 3), aux (..., S/2, S/2, 3) or None) -> logits
    (..., S, S, 2) float32``, traceable (use it where ``FreespaceNet(config).apply`` was).
    ``config`` is the model's (size, aux branch)."""

    runtime: str
    precision: str
    config: ModelConfig
    apply: Callable

    @property
    def name(self) -> str:
        return f"{self.runtime}-{self.precision}"


def check_choice(runtime: str, precision: str) -> None:
    """FsjaxError for an unknown or unsupported runtime x precision, or a missing package."""
    if runtime not in RUNTIMES:
        raise FsjaxError(f"runtime options: field 'runtime' must be one of {', '.join(RUNTIMES)}, "
                         f"got {runtime!r}")
    if precision not in PRECISIONS:
        raise FsjaxError(f"runtime options: field 'precision' must be one of "
                         f"{', '.join(PRECISIONS)}, got {precision!r}")
    if runtime == "jax" and precision == "int8":
        raise FsjaxError("runtime options: field 'precision' int8 runs on runtime openvino or "
                         "onnxruntime (the calibrated ONNX export), not on jax")
    if runtime == "onnxruntime" and precision == "bfloat16":
        raise FsjaxError("runtime options: field 'precision' bfloat16: ONNX Runtime's CPU "
                         "provider has no bfloat16 convolutions; use runtime openvino or jax")
    if runtime != "jax":
        require_package(runtime)


def require_package(runtime: str):
    """Import the runtime's package, or FsjaxError with the install line."""
    try:
        return __import__(_MODULES[runtime])
    except ImportError as error:
        raise FsjaxError(f"runtime {runtime}: the {_MODULES[runtime]} package is not installed "
                         f"({error}); install it with {INSTALL}") from None


def jax_predictor(config: ModelConfig, precision: str = "float32") -> Predictor:
    """``FreespaceNet.apply`` at ``precision`` (the model's compute dtype)."""
    from fsjax.model import FreespaceNet

    check_choice("jax", precision)
    config = dataclasses.replace(config, dtype=precision)
    net = FreespaceNet(config)

    def apply(variables, image, aux=None):
        return net.apply(variables, image, aux if config.aux else None)

    return Predictor("jax", precision, config, apply)


# --------------------------------------------------------------------- ONNX runtimes

def onnx_runner(model: bytes | str | Path, runtime: str, precision: str,
                threads: int | None = None) -> Callable:
    """``(image (N,S,S,3)[, aux]) -> logits (N,S,S,2)`` NumPy function running an ONNX model
    of batch 1 on ``runtime`` (frames one by one)."""
    import numpy as np

    check_choice(runtime, precision)
    if runtime == "onnxruntime":
        from fsjax.export import onnx_session

        session = onnx_session(model if isinstance(model, bytes) else Path(model).read_bytes(),
                               threads)
        names = [i.name for i in session.get_inputs()]

        def one(*inputs):
            return session.run(["logits"], dict(zip(names, inputs)))[0]
    else:
        import openvino as ov

        if isinstance(model, bytes):
            raise TypeError("openvino reads the ONNX model from a file: pass its path")
        core = ov.Core()
        read = core.read_model(str(model))
        properties = {"INFERENCE_PRECISION_HINT": "bf16" if precision == "bfloat16" else "f32",
                      "PERFORMANCE_HINT": "LATENCY"}
        if threads:
            properties["INFERENCE_NUM_THREADS"] = threads
        request = core.compile_model(read, "CPU", properties).create_infer_request()
        names = [i.get_any_name() for i in read.inputs]

        def one(*inputs):
            return request.infer(dict(zip(names, inputs)))["logits"]

    def run(*inputs):
        inputs = [np.ascontiguousarray(x, np.float32) for x in inputs]
        return np.concatenate([np.asarray(one(*(x[i:i + 1] for x in inputs)), np.float32)
                               for i in range(len(inputs[0]))])

    return run


def callback_apply(run: Callable, config: ModelConfig) -> Callable:
    """A traceable ``apply(variables, image, aux)`` that calls the host function ``run``
    (flattening any leading batch axes, as ``vmap`` adds them)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    def host(*inputs):
        lead = inputs[0].shape[:-3]
        flat = [np.reshape(x, (-1,) + x.shape[-3:]) for x in inputs]
        return run(*flat).reshape(lead + (config.size, config.size, 2))

    def apply(variables, image, aux=None):
        del variables  # the weights are in the exported model
        inputs = (image,) + ((aux,) if config.aux else ())
        out = jax.ShapeDtypeStruct(image.shape[:-1] + (2,), jnp.float32)
        return jax.pure_callback(host, out, *inputs, vmap_method="broadcast_all")

    return apply


def onnx_predictor(model: bytes | str | Path, config: ModelConfig, runtime: str,
                   precision: str, threads: int | None = None) -> Predictor:
    """A :class:`Predictor` running the ONNX ``model`` (batch 1) on ``runtime``."""
    run = onnx_runner(model, runtime, precision, threads)
    return Predictor(runtime, precision, config, callback_apply(run, config))


def cache_path(checkpoint: Path, step: int, size: int, precision: str,
               cache_dir: Path | None = None) -> Path:
    """Where the ONNX file of a checkpoint step lives (bfloat16 shares the float32 graph)."""
    from fsjax import models

    graph = "int8" if precision == "int8" else "float32"
    if cache_dir is not None:
        folder = Path(cache_dir)
    elif models.shipped(checkpoint):
        folder = models.export_folder(checkpoint)
    else:
        folder = Path(checkpoint) / "export"
    return folder / f"freespacenet-step{step}-{size}-{graph}.onnx"


def cached_export(checkpoint: Path, config: ModelConfig, variables: Any, step: int,
                  precision: str, calibration: str | None = None,
                  cache_dir: Path | None = None, log: Callable[[str], None] | None = None) -> Path:
    """The checkpoint's ONNX export for ``precision``, exported (and, for int8, calibrated on
    ``calibration`` frames) only when the cache has none."""
    from fsjax import export

    path = cache_path(checkpoint, step, config.size, precision, cache_dir)
    if path.exists():
        return path
    if precision == "int8" and not calibration:
        raise FsjaxError(f"runtime options: field 'precision' int8: no calibrated model at "
                         f"{path}; give field 'calibration' (a dataset spec of the frames to "
                         f"calibrate on, e.g. camvid:DIR) to make it")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise FsjaxError(f"{path.parent}: cannot create the export cache ({error.strerror}); "
                         f"give field 'export_cache' (another folder)") from None
    if log:
        log(f"exporting {path.name} (first use of this checkpoint on an ONNX runtime)")
    float_path = cache_path(checkpoint, step, config.size, "float32", cache_dir)
    if not float_path.exists():
        export.write(float_path, export.export_onnx(config, variables).SerializeToString())
    if precision == "int8":
        frames = export.calibration_frames(calibration)
        export.write(path, export.quantize_onnx(float_path.read_bytes(), config, frames))
    return path


def cpuinfo() -> dict[str, str]:
    """The first CPU's fields in /proc/cpuinfo (``"model name"``, ``"flags"``, ...); empty where
    it cannot be read (not Linux)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return {}
    fields = {}
    for line in text.splitlines():
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    return fields


def cpu_flags() -> set[str] | None:
    """The CPU's feature flags from /proc/cpuinfo; None where it cannot be read (not Linux)."""
    flags = cpuinfo().get("flags")
    return None if flags is None else set(flags.split())


def bfloat16_warning(runtime: str, precision: str) -> str | None:
    """A line for users who ask for bfloat16 on a CPU without bfloat16 arithmetic (AVX512-BF16 or
    AMX): there XLA emulates it (2.3x float32's time at 224 on an AVX2 AMD EPYC, README
    "Deployment") and OpenVINO runs its bf16 hint in float32. None when it does not apply."""
    import jax

    if precision != "bfloat16" or (runtime == "jax" and jax.default_backend() != "cpu"):
        return None
    flags = cpu_flags()
    if flags is None or {"avx512_bf16", "amx_bf16"} & flags:
        return None
    effect = "emulated, slower than float32" if runtime == "jax" else "run as float32"
    return (f"--precision bfloat16: this CPU has no bfloat16 arithmetic (AVX512-BF16 or AMX), "
            f"so on --runtime {runtime} it is {effect}")


def build_predictor(runtime: str, precision: str, config: ModelConfig, variables: Any = None,
                    checkpoint: Path | None = None, step: int = 0,
                    calibration: str | None = None, cache_dir: Path | None = None,
                    threads: int | None = None, log: Callable[[str], None] | None = None
                    ) -> Predictor:
    """The predictor for a checkpoint's model on ``runtime`` at ``precision``."""
    check_choice(runtime, precision)
    warning = bfloat16_warning(runtime, precision)
    if warning and log is not None:
        log(warning)
    if runtime == "jax":
        return jax_predictor(config, precision)
    if checkpoint is None and cache_dir is None:
        raise FsjaxError(f"runtime options: field 'runtime' {runtime} needs a checkpoint (its "
                         f"export is cached there)")
    if config.dtype != "float32":
        config = dataclasses.replace(config, dtype="float32")  # the export is float32
    path = cached_export(checkpoint, config, variables, step, precision, calibration,
                         cache_dir, log)
    return onnx_predictor(path, config, runtime, precision, threads)


def add_runtime_arguments(parser) -> None:
    """``--runtime``, ``--precision``, ``--calibration``, ``--export-cache``, ``--runtime-threads``."""
    from fsjax.argtypes import positive_int
    from fsjax.data.spec import usage

    group = parser.add_argument_group("runtime (where the network runs)")
    group.add_argument("--runtime", default="jax", choices=RUNTIMES,
                       help="jax (XLA, default), onnxruntime or openvino (the ONNX export, "
                            f"cached next to the checkpoint; needs {INSTALL})")
    group.add_argument("--precision", default=None, choices=PRECISIONS,
                       help="float32, bfloat16 (jax, openvino) or int8 (calibrated; openvino, "
                            "onnxruntime); default: the checkpoint's dtype on jax, else float32")
    group.add_argument("--calibration", metavar="SPEC", default=None,
                       help="int8: dataset spec of the frames to calibrate on, used when the "
                            f"checkpoint has no int8 export cached yet: {usage()}".replace("%", "%%"))
    group.add_argument("--export-cache", metavar="DIR", default=None,
                       help="folder of the cached ONNX exports (default: CHECKPOINT/export)")
    group.add_argument("--runtime-threads", type=positive_int, default=None, metavar="N",
                       help="threads of the ONNX runtime (default: all cores)")


def predictor_for(options: RuntimeOptions, config: ModelConfig, variables: Any,
                  meta: dict | None = None, checkpoint: str | Path | None = None,
                  log: Callable[[str], None] | None = None) -> Predictor:
    """The predictor ``options`` ask for, for the model of ``checkpoint`` (``meta``: its step)."""
    step = int((meta or {}).get("step", 0))
    precision = options.precision or (config.dtype if options.runtime == "jax" else "float32")
    return build_predictor(options.runtime, precision, config, variables,
                           Path(checkpoint) if checkpoint else None, step, options.calibration,
                           Path(options.export_cache) if options.export_cache else None,
                           options.runtime_threads or os.cpu_count(), log)


def predictor_from_args(args, config: ModelConfig, variables: Any, meta: dict | None = None,
                        log: Callable[[str], None] | None = None) -> Predictor:
    """:func:`predictor_for` the parsed :func:`add_runtime_arguments` flags (and ``checkpoint``)."""
    return predictor_for(RuntimeOptions.from_fields(args), config, variables, meta,
                         getattr(args, "checkpoint", None), log)
