"""Benchmarks: timing helpers and the suite behind ``fsjax bench``.

Every figure is the median wall time of ``repeats`` runs after a first call; the first call
(tracing + XLA compilation + one run) is reported apart as ``compile_s``. Work is made
synchronous with ``jax.block_until_ready``. Nothing here prints: :func:`run_suite` reports
each result through an optional callback as it lands and returns everything as one dict.

Peers (a PyTorch transcription, ONNX Runtime on the exported model) live in
:mod:`fsjax.peers`, imported only when ``fsjax bench`` asks for them; the suite takes them as :class:`Peer` objects and pairs
each peer figure with the fsjax figure of the same task, size, batch and dtype. fsjax and
its peers on one case are timed interleaved (:func:`time_fns`): on a shared, noisy machine
their ratio is then far steadier than their absolute times.
"""

from __future__ import annotations

import dataclasses
import os
import platform
import statistics
import time
from typing import Any, Callable, Sequence

import jax
import numpy as np

from fsjax import model as model_lib, runtime as runtime_lib
from fsjax.config import CameraConfig, ModelConfig, TrainConfig, to_dict

Callback = Callable[[dict], None]


@dataclasses.dataclass(frozen=True)
class Timing:
    """``compile_s``: first call (trace, compile, run); ``median_s``/``min_s`` over ``runs``."""

    compile_s: float
    median_s: float
    min_s: float
    runs: int


def time_fns(fns: dict[str, Callable[[], Any]], repeats: int = 10, warmup: int = 1) -> dict[str, Timing]:
    """Time several ``fn()`` (each returns arrays to wait on) *interleaved*: a first call of
    each, ``warmup - 1`` more untimed rounds, then ``repeats`` rounds that run every function
    (the order rotating each round), so that a machine slowing down or speeding up mid-run
    moves all of them alike and their ratios stay fair. Median per function.

    With several functions, each timed call follows an untimed call of the same function:
    the figure is the steady state of back-to-back frames (weights in cache, worker threads
    awake), not a run just after another runtime has evicted both."""
    if repeats < 1:
        raise ValueError("repeats must be at least 1")
    names = list(fns)
    compile_s = {}
    for name in names:
        start = time.perf_counter()
        jax.block_until_ready(fns[name]())
        compile_s[name] = time.perf_counter() - start
    for _ in range(max(warmup - 1, 0)):
        for name in names:
            jax.block_until_ready(fns[name]())
    times: dict[str, list[float]] = {name: [] for name in names}
    for round_index in range(repeats):
        shift = round_index % len(names)
        for name in names[shift:] + names[:shift]:
            if len(names) > 1:
                jax.block_until_ready(fns[name]())
            start = time.perf_counter()
            jax.block_until_ready(fns[name]())
            times[name].append(time.perf_counter() - start)
    return {name: Timing(compile_s[name], statistics.median(times[name]), min(times[name]), repeats)
            for name in names}


def time_fn(fn: Callable[[], Any], repeats: int = 10, warmup: int = 1) -> Timing:
    """Time ``fn()`` (which returns arrays to wait on): a first call, ``warmup - 1`` more
    untimed calls, then the median of ``repeats`` timed calls."""
    return time_fns({"fn": fn}, repeats, warmup)["fn"]


def machine_info() -> dict:
    """CPU, core count and library versions (the ones that matter for the figures)."""
    info = runtime_lib.cpuinfo()
    cpu = info.get("model name") or platform.processor() or platform.machine()
    flags = set(info.get("flags", "").split())
    features = [f for f in ("avx2", "avx512f", "avx512_bf16", "amx_bf16") if f in flags]
    versions = {"python": platform.python_version(), "numpy": np.__version__, "jax": jax.__version__}
    for name in ("jaxlib", "flax", "torch", "onnxruntime", "jax2onnx", "openvino"):
        try:
            versions[name] = __import__(name).__version__
        except Exception:  # absent optional packages are simply not listed
            pass
    return {"cpu": cpu, "cpu_features": features, "cores": os.cpu_count(),
            "devices": [str(d) for d in jax.devices()], "versions": versions,
            "xla_flags": os.environ.get("XLA_FLAGS", "")}


def random_inputs(config: ModelConfig, batch: int, seed: int = 0):
    """Random ``(image, aux)`` network inputs in [-1, 1] (``aux`` None when the branch is off)."""
    rng = np.random.default_rng(seed)
    image = rng.uniform(-1, 1, (batch, config.size, config.size, 3)).astype(np.float32)
    aux = (rng.uniform(-1, 1, (batch, config.size // 2, config.size // 2, 3)).astype(np.float32)
           if config.aux else None)
    return image, aux


def _timed_row(row: dict, timing: Timing, batch: int) -> dict:
    return {**row, "median_ms": 1e3 * timing.median_s, "min_ms": 1e3 * timing.min_s,
            "compile_s": timing.compile_s, "runs": timing.runs, "per_s": batch / timing.median_s}


def _row(task: str, config: ModelConfig, batch: int, timing: Timing, **extra) -> dict:
    row = {"task": task, "impl": "fsjax", "size": config.size, "batch": batch, "dtype": config.dtype}
    return {**_timed_row(row, timing, batch), **extra}


def inference_runner(config: ModelConfig, variables, batch: int) -> Callable[[], Any]:
    """One forward pass on random inputs: the jitted network with its weights frozen in
    (:func:`fsjax.model.inference_fn`, as deployed; the peers' ONNX Runtime folds its
    constants likewise)."""
    image, aux = random_inputs(config, batch)
    forward = jax.jit(model_lib.inference_fn(config, variables))
    return lambda: forward(image, aux)


def bench_inference(config: ModelConfig, variables, batch: int, repeats: int) -> dict:
    """Forward pass latency (:func:`inference_runner`)."""
    return _row("inference", config, batch, time_fn(inference_runner(config, variables, batch), repeats))


def train_runner(config: ModelConfig, variables, batch: int) -> Callable[[], Any]:
    """One jitted train step of :mod:`fsjax.train` (Adam, the paper's loss, no augmentation)."""
    from fsjax import train

    train_config = TrainConfig(batch_size=batch, augment=False)
    # the step donates its state: train on a copy so the caller's variables stay alive
    state = train.create_train_state(config, train_config, jax.device_put(variables, may_alias=False))
    step = train.make_train_step(config, train_config)
    rng = np.random.default_rng(0)
    images = jax.device_put(rng.integers(0, 256, (batch, config.size, config.size, 3), np.uint8))
    labels = jax.device_put(rng.integers(0, 2, (batch, config.size, config.size), np.uint8))
    holder = {"state": state}

    def run():
        holder["state"], metrics = step(holder["state"], images, labels)
        return metrics["loss"]

    return run


def bench_train(config: ModelConfig, variables, batch: int, repeats: int) -> dict:
    """Training throughput (:func:`train_runner`), images per second in ``per_s``."""
    return _row("train", config, batch, time_fn(train_runner(config, variables, batch), repeats))


def bench_border(config: ModelConfig, batch: int, repeats: int, method: str = "polar",
                 n_points: int = 64) -> dict:
    """Border extraction + ground projection of ``batch`` freespace maps (jitted), per frame
    in ``per_frame_ms``."""
    from fsjax import border, geometry

    camera = CameraConfig()
    size = config.size
    rows = np.arange(size)[:, None] > size // 2 + 8 * np.sin(np.arange(size) / 9.0)[None, :]
    free = jax.device_put(np.broadcast_to(rows, (batch, size, size)))

    @jax.jit
    def border_and_project(free):
        found = border.border_points(free, method, n_points)
        return geometry.model_pixels_to_ground(found.uv, found.valid, camera, size, config.keep)

    timing = time_fn(lambda: border_and_project(free), repeats)
    return _row("border+projection", config, batch, timing, method=method, n_points=n_points,
                per_frame_ms=1e3 * timing.median_s / batch)


def bench_pipeline(config: ModelConfig, variables, batch: int, repeats: int) -> dict:
    """The whole chain, uint8 frames (480x640) -> 3D points (:mod:`fsjax.pipeline`), frames/s."""
    try:
        from fsjax import pipeline
    except ImportError as error:  # the pipeline module is optional for the benchmark
        return {"task": "pipeline", "impl": "fsjax", "size": config.size, "batch": batch,
                "dtype": config.dtype, "skipped": f"fsjax.pipeline unavailable ({error})"}
    camera = CameraConfig()
    run = pipeline.freeze(pipeline.make_pipeline(config, camera), variables)
    frames = np.random.default_rng(0).integers(0, 256, (batch, camera.height, camera.width, 3), np.uint8)
    frames = jax.device_put(frames)
    timing = time_fn(lambda: run(frames), repeats)
    return _row("pipeline", config, batch, timing, frame_hw=[camera.height, camera.width])


@dataclasses.dataclass(frozen=True)
class Peer:
    """Another implementation to time against fsjax.

    ``make(config, variables, batch)`` returns a zero-argument callable that runs one
    forward pass (task "inference") or one training step (task "train") and waits for it,
    or raises :class:`PeerUnavailable` (or any exception) with the reason it cannot run.
    ``dtype`` is the fsjax dtype its figures compare with. ``network`` names the network when
    it is not fsjax's (its rows then get no fsjax/peer ratio and count in no target).
    """

    name: str
    task: str
    dtype: str
    make: Callable[[ModelConfig, Any, int], Callable[[], Any]]
    network: str = ""


class PeerUnavailable(RuntimeError):
    """A peer cannot run here (package missing, compiler failure); the message says why."""


def _peer_row(peer: Peer, config: ModelConfig, batch: int) -> dict:
    row = {"task": peer.task, "impl": peer.name, "size": config.size, "batch": batch, "dtype": peer.dtype}
    return {**row, "network": peer.network} if peer.network else row


def _skipped(error: Exception) -> str:
    message = str(error).strip().splitlines()[0] if str(error).strip() else ""
    return f"{type(error).__name__}: {message}"[:300]


def _start(peer: Peer, config: ModelConfig, variables, batch: int,
           progress: Callable[[str], None] | None) -> tuple[Callable[[], Any], float]:
    """``(run, first call s)`` of ``peer`` on one case: built and called once, so that it fails
    here, not in the middle of the timed rounds."""
    if progress is not None:
        progress(f"{peer.task} {config.size} b{batch}: starting {peer.name} {peer.dtype}")
    run = peer.make(config, variables, batch)
    start = time.perf_counter()
    jax.block_until_ready(run())
    return run, time.perf_counter() - start


def bench_with_peers(task: str, fsjax_run: Callable[[], Any], peers: Sequence[Peer], config: ModelConfig,
                     variables, batch: int, repeats: int,
                     progress: Callable[[str], None] | None = None) -> list[dict]:
    """fsjax and every peer of ``task`` on one case, timed interleaved (:func:`time_fns`):
    the fsjax row first, then one row per peer (``skipped`` where it cannot build or run)."""
    runs: dict[str, Callable[[], Any]] = {"fsjax": fsjax_run}
    skipped: dict[str, str] = {}
    first_call_s: dict[str, float] = {}
    for peer in peers:
        try:
            runs[peer.name], first_call_s[peer.name] = _start(peer, config, variables, batch, progress)
        except Exception as error:  # report and carry on: one broken peer must not stop the suite
            skipped[peer.name] = _skipped(error)
    timings = time_fns(runs, repeats)
    rows = [_row(task, config, batch, timings["fsjax"])]
    for peer in peers:
        row = _peer_row(peer, config, batch)
        if peer.name in skipped:
            rows.append({**row, "skipped": skipped[peer.name]})
        else:
            timing = dataclasses.replace(timings[peer.name], compile_s=first_call_s[peer.name])
            rows.append(_timed_row(row, timing, batch))
    return rows


def add_ratios(rows: Sequence[dict]) -> None:
    """Give every peer row of fsjax's network ``ratio`` = fsjax time / peer time for the same
    task, size, batch and dtype (below 1: fsjax is faster), in place."""
    ours = {(r["task"], r["size"], r["batch"], r["dtype"]): r["median_ms"]
            for r in rows if r["impl"] == "fsjax" and "median_ms" in r}
    for r in rows:
        key = (r["task"], r["size"], r["batch"], r["dtype"])
        if not r["impl"].startswith("fsjax") and "median_ms" in r and "network" not in r and key in ours:
            r["ratio"] = ours[key] / r["median_ms"]


# The speed fsjax must reach against its peers: (task, peer, dtype, batch, highest allowed
# fsjax/peer time ratio).
TARGETS = (("inference", "torch-eager", "float32", 1, 0.8), ("inference", "onnxruntime", "float32", 1, 1.0),
           ("inference", "torch-bf16-autocast", "bfloat16", 1, 1.0), ("train", "torch-eager", "float32", None, 1.0))


def check_targets(rows: Sequence[dict]) -> list[dict]:
    """Each measured peer figure that has a target: its ratio, the limit and whether it is met;
    and, where the runtimes were timed (:func:`bench_deploy_case`), the deployment targets."""
    checks = _deploy_targets(rows)
    for task, peer, dtype, batch, limit in TARGETS:
        for r in rows:
            if ((r["task"], r["impl"], r["dtype"]) == (task, peer, dtype) and "ratio" in r
                    and (batch is None or r["batch"] == batch)):
                checks.append({"task": task, "peer": peer, "size": r["size"], "batch": r["batch"],
                               "dtype": dtype, "ratio": r["ratio"], "limit": limit, "met": r["ratio"] <= limit})
    return checks


# ----------------------------------------------------------- fsjax on its deployment runtimes

# (runtime, precision) pairs timed at batch 1 beside JAX; see fsjax.runtime.
DEPLOY = (("onnxruntime", "float32"), ("onnxruntime", "int8"), ("openvino", "float32"),
          ("openvino", "bfloat16"), ("openvino", "int8"))


def deploy_impl(runtime: str) -> str:
    return "fsjax" if runtime == "jax" else f"fsjax-{runtime}"


# Random frames the benchmark's int8 graphs are calibrated on: only their speed is measured,
# which the ranges do not change, and each frame costs an unoptimised float run (seconds at 512).
BENCH_CALIBRATION_FRAMES = 1


def runtime_models(config: ModelConfig, variables, runtimes: Sequence[tuple[str, str]], folder: str,
                   calibration_frames: int = BENCH_CALIBRATION_FRAMES,
                   progress: Callable[[str], None] | None = None) -> tuple[dict, dict]:
    """``({(runtime, precision): ONNX path}, {(runtime, precision): why skipped})`` for the
    non-JAX pairs: fsjax's own export of ``variables`` and its int8 calibrated on random frames
    (only speed is measured); ``progress`` hears of each export before it starts."""
    say = progress or (lambda message: None)
    from pathlib import Path

    from fsjax import export

    paths, skipped = {}, {}
    base = Path(folder) / f"fsjax-{config.size}-float32.onnx"
    for pair in runtimes:
        try:
            runtime_lib.check_choice(*pair)
            if not base.exists():
                say(f"size {config.size}: exporting ONNX")
                export.write(base, export.export_onnx(config, variables).SerializeToString())
            path = base
            if pair[1] == "int8":
                path = base.with_name(f"fsjax-{config.size}-int8.onnx")
                if not path.exists():
                    say(f"size {config.size}: int8 quantization, calibrated on {calibration_frames} random frame(s)")
                    frames = np.random.default_rng(0).integers(
                        0, 256, (calibration_frames, config.size, config.size, 3), np.uint8)
                    export.write(path, export.quantize_onnx(base.read_bytes(), config, frames, progress=progress))
            paths[pair] = path
        except Exception as error:  # one runtime missing must not stop the suite
            skipped[pair] = _skipped(error)
    return paths, skipped


def bench_deploy_case(config: ModelConfig, variables, dtypes: Sequence[str], runtimes, peers: Sequence[Peer],
                      repeats: int, folder: str, threads: int | None = None,
                      progress: Callable[[str], None] | None = None) -> list[dict]:
    """Batch 1, one size: fsjax on JAX (each dtype), fsjax on each (runtime, precision) and
    every inference peer (any dtype), all timed interleaved in one :func:`time_fns` run."""
    batch = 1
    runs: dict[str, Callable[[], Any]] = {}
    rows: dict[str, dict] = {}
    for dtype in dtypes:
        runs[f"fsjax/{dtype}"] = inference_runner(dataclasses.replace(config, dtype=dtype), variables, batch)
        rows[f"fsjax/{dtype}"] = {"task": "inference", "impl": "fsjax", "size": config.size, "batch": batch,
                                  "dtype": dtype, "runtime": "jax"}
    paths, skipped = runtime_models(config, variables, runtimes, folder, progress=progress)
    image, aux = random_inputs(config, batch)
    inputs = (image,) + ((aux,) if config.aux else ())
    for pair in runtimes:
        key = f"{deploy_impl(pair[0])}/{pair[1]}"
        rows[key] = {"task": "inference", "impl": deploy_impl(pair[0]), "size": config.size,
                     "batch": batch, "dtype": pair[1], "runtime": pair[0]}
        if pair in paths:
            run = runtime_lib.onnx_runner(paths[pair], pair[0], pair[1], threads or os.cpu_count())
            runs[key] = lambda run=run: run(*inputs)
        else:
            rows[key]["skipped"] = skipped[pair]
    first_call_s = {}
    for peer in peers:
        key = f"{peer.name}/{peer.dtype}"
        rows[key] = _peer_row(peer, config, batch)
        try:
            runs[key], first_call_s[key] = _start(peer, config, variables, batch, progress)
        except Exception as error:
            rows[key]["skipped"] = _skipped(error)
    timings = time_fns(runs, repeats)
    out = []
    for key, row in rows.items():
        if key in timings:
            timing = timings[key]
            if key in first_call_s:
                timing = dataclasses.replace(timing, compile_s=first_call_s[key])
            row = _timed_row(row, timing, batch)
        out.append(row)
    return out


def bench_pipelines(config: ModelConfig, variables, dtypes: Sequence[str], runtimes, repeats: int,
                    folder: str, threads: int | None = None,
                    progress: Callable[[str], None] | None = None) -> list[dict]:
    """The whole chain (uint8 480x640 frame -> 3D points, batch 1) with the network on JAX
    (each dtype) and on each (runtime, precision), timed interleaved; frames/s in ``per_s``."""
    from fsjax import pipeline

    camera = CameraConfig()
    frames = jax.device_put(np.random.default_rng(0).integers(0, 256, (1, camera.height, camera.width, 3),
                                                             np.uint8))
    predictors = {("jax", d): runtime_lib.jax_predictor(config, d) for d in dtypes}
    paths, skipped = runtime_models(config, variables, runtimes, folder, progress=progress)
    for pair, path in paths.items():
        predictors[pair] = runtime_lib.onnx_predictor(path, config, *pair, threads or os.cpu_count())
    runs = {}
    for pair, predictor in predictors.items():
        run = pipeline.freeze(pipeline.make_pipeline(config, camera, network=predictor.apply), variables)
        runs[pair] = lambda run=run: run(frames)
    timings = time_fns(runs, repeats)
    rows = []
    for pair in [("jax", d) for d in dtypes] + list(runtimes):
        row = {"task": "pipeline", "impl": deploy_impl(pair[0]), "size": config.size, "batch": 1,
               "dtype": pair[1], "runtime": pair[0], "frame_hw": [camera.height, camera.width]}
        rows.append(_timed_row(row, timings[pair], 1) if pair in timings else {**row, "skipped": skipped[pair]})
    return rows


def _deploy_targets(rows: Sequence[dict]) -> list[dict]:
    """At batch 1 where fsjax's runtimes were timed: the fastest fsjax row vs the fastest peer
    (limit 1.0x), and fsjax's own JAX bfloat16 vs its JAX float32 (must be faster)."""
    checks = []
    timed = [r for r in rows if r["task"] == "inference" and r["batch"] == 1 and "median_ms" in r]
    for size in sorted({r["size"] for r in timed if "runtime" in r and r["runtime"] != "jax"}):
        case = [r for r in timed if r["size"] == size]
        ours = [r for r in case if r["impl"].startswith("fsjax")]
        theirs = [r for r in case if not r["impl"].startswith("fsjax") and "network" not in r]
        if ours and theirs:
            best, peer = min(ours, key=lambda r: r["median_ms"]), min(theirs, key=lambda r: r["median_ms"])
            ratio = best["median_ms"] / peer["median_ms"]
            checks.append({"task": "inference (fastest)", "peer": f"{peer['impl']} {peer['dtype']}",
                           "size": size, "batch": 1, "dtype": f"{best['impl']} {best['dtype']}",
                           "ratio": ratio, "limit": 1.0, "met": ratio <= 1.0})
        jax_rows = {r["dtype"]: r for r in case if r["impl"] == "fsjax"}
        if {"float32", "bfloat16"} <= set(jax_rows):
            ratio = jax_rows["bfloat16"]["median_ms"] / jax_rows["float32"]["median_ms"]
            checks.append({"task": "inference (jax bf16/f32)", "peer": "fsjax float32", "size": size,
                           "batch": 1, "dtype": "bfloat16", "ratio": ratio, "limit": 1.0, "met": ratio < 1.0})
    return checks


def run_suite(sizes: Sequence[int] = (224, 512, 768), batches: Sequence[int] = (1, 8),
              dtypes: Sequence[str] = ("float32", "bfloat16"), repeats: int = 10,
              train_size: int | None = 224, train_batch: int = 8, pipeline: bool = True,
              peers: Sequence[Peer] = (), max_pixels: int | None = None,
              on_result: Callback | None = None, runtimes: Sequence[tuple[str, str]] = (),
              config: ModelConfig | None = None, variables=None,
              on_progress: Callable[[str], None] | None = None) -> dict:
    """The benchmark suite: inference at each size x batch x dtype, training throughput,
    border + projection, the full pipeline, and each peer on the same tasks.

    Args:
      sizes, batches, dtypes: the inference grid.
      repeats: timed runs per figure (median reported); at least 10 for real figures.
      train_size: size of the training-throughput figure (None: skip it), batch ``train_batch``.
      pipeline: time the full pipeline and border + projection (batch 1, first size).
      peers: :class:`Peer` objects; inference peers run on the whole grid where their dtype
        is in ``dtypes``, training peers at ``train_size``.
      max_pixels: skip grid points with ``batch * size**2`` above this (keeps big cases out).
      on_result: called with each row as it is measured.
      runtimes: (runtime, precision) pairs of :mod:`fsjax.runtime` (e.g. :data:`DEPLOY`): at
        batch 1 they are timed with fsjax's JAX rows and *all* inference peers in one
        interleaved run (:func:`bench_deploy_case`), and the pipeline once per runtime. Without
        runtimes, batch 1 is that run too when a peer's dtype is none of ``dtypes`` (int8).
      config: the architecture timed, at each size and dtype (default ``ModelConfig()``, the
        paper's); ``variables`` its weights (default: random, seed 0), e.g. a checkpoint's.
      on_progress: called with a line naming each case before it starts.
    Returns:
      ``{"machine", "settings", "results": [row, ...], "targets": check_targets(rows)}``; a row has
      ``task, impl, size, batch, dtype`` and either ``median_ms, min_ms, compile_s, runs,
      per_s`` (and ``ratio`` on peer rows) or ``skipped`` (why).
    """
    import tempfile

    rows: list[dict] = []
    folder = tempfile.mkdtemp(prefix="fsjax-bench-")
    base = config or ModelConfig()
    say = on_progress or (lambda message: None)

    def at(size: int, **fields) -> tuple[ModelConfig, Any]:
        sized = dataclasses.replace(base, size=size, **fields)
        if variables is not None:
            return sized, variables
        say(f"size {size}: random weights")  # the jitted init takes a while at full size
        return sized, model_lib.init_variables(sized, jax.random.PRNGKey(0))

    def record(row):
        rows.append(row)
        add_ratios(rows)  # peers follow the fsjax row they compare with
        if on_result is not None:
            on_result(row)

    inference_peers = [p for p in peers if p.task == "inference"]
    deploy = bool(runtimes) or any(p.dtype not in dtypes for p in inference_peers)
    for size in sizes:
        sized, weights = at(size, dtype="float32")
        if deploy and 1 in batches and (max_pixels is None or size * size <= max_pixels):
            say(f"inference {size} b1: fsjax {'/'.join(dtypes)}, {len(runtimes)} runtimes, "
                f"{len(inference_peers)} peers, interleaved")
            for row in bench_deploy_case(sized, weights, dtypes, runtimes, inference_peers, repeats, folder,
                                         progress=say):
                record(row)
        for dtype in dtypes:
            case = dataclasses.replace(sized, dtype=dtype)
            for batch in batches:
                if (max_pixels is not None and batch * size * size > max_pixels) or (deploy and batch == 1):
                    continue
                case_peers = [p for p in inference_peers if p.dtype == dtype]
                say(f"inference {size} b{batch} {dtype}: fsjax and {len(case_peers)} peers")
                for row in bench_with_peers("inference", inference_runner(case, weights, batch), case_peers,
                                            case, weights, batch, repeats, progress=say):
                    record(row)
    if train_size is not None:
        case, weights = at(train_size)
        case_peers = [p for p in peers if p.task == "train"]
        say(f"train {train_size} b{train_batch}: fsjax and {len(case_peers)} peers")
        for row in bench_with_peers("train", train_runner(case, weights, train_batch), case_peers,
                                    case, weights, train_batch, repeats, progress=say):
            record(row)
    if pipeline:
        case, weights = at(sizes[0])
        say(f"pipeline {sizes[0]} b1" + (f": JAX and {len(runtimes)} runtimes" if runtimes else ""))
        if runtimes:
            for row in bench_pipelines(case, weights, dtypes, runtimes, repeats, folder, progress=say):
                record(row)
        else:
            record(bench_pipeline(case, weights, 1, repeats))
        say(f"border+projection {sizes[0]} b1")
        record(bench_border(case, 1, repeats))
    settings = {"repeats": repeats, "threads": os.cpu_count(), "model": to_dict(base),
                "weights": "given" if variables is not None else "random (seed 0)",
                "timing": "median of repeats after a first (compile) call; block_until_ready; "
                          "fsjax and its peers interleaved, one run each per round"}
    return {"machine": machine_info(), "settings": settings, "results": rows, "targets": check_targets(rows)}


def format_row(row: dict) -> str:
    """One human-readable line for a result row."""
    head = f"{row['task']:<17} {row['impl']:<22} {row['size']:>4} x b{row['batch']:<2} {row['dtype']:<8}"
    if "skipped" in row:
        return f"{head}  skipped: {row['skipped']}"
    text = (f"{head} {row['median_ms']:9.1f} ms  ({row['per_s']:7.2f}/s, compile {row['compile_s']:5.1f} s)")
    if "per_frame_ms" in row:
        text += f"  {row['per_frame_ms']:.2f} ms/frame"
    if "ratio" in row:
        text += f"  fsjax/peer {row['ratio']:.2f}x"
    if "network" in row:
        text += f"  (another network: {row['network']})"
    return text


def header_lines(threads: int, repeats: int) -> list[str]:
    """What ``fsjax bench`` prints first: the machine, the library versions, the method."""
    machine = machine_info()
    return [f"fsjax bench on {machine['cpu']} ({machine['cores']} cores; "
            f"{' '.join(machine['cpu_features'])})",
            "versions: " + ", ".join(f"{k} {v}" for k, v in machine["versions"].items()),
            f"threads: XLA uses all {threads} cores; torch.set_num_threads({threads}); onnxruntime "
            f"intra_op_num_threads={threads}; TFLite XNNPACK num_threads={threads}. Median of {repeats} runs after a first (compile) call; "
            f"ratio = fsjax time / peer time (below 1: fsjax faster)"]


def format_target(check: dict) -> str:
    """One target check of :func:`check_targets` as a line."""
    return (f"target {check['task']} {check['dtype']} {check['size']} b{check['batch']} vs "
            f"{check['peer']}: {check['ratio']:.2f}x (limit {check['limit']:.1f}x) "
            f"{'met' if check['met'] else 'NOT met'}")
