"""``fsjax infer`` as a library function: frames from images, a folder, a video or a camera ->
the jitted pipeline -> overlays, a bird's-eye plot, PCD files, a rosbag2, an occupancy grid
(the writers are :class:`fsjax.outputs.InferWriters`).

:func:`run` takes an :class:`InferOptions` (the command's flags as fields) and returns a summary;
the CLI only parses the flags into one. ``fsjax demo`` calls it the same way.
"""

from __future__ import annotations

import dataclasses
import itertools
import sys
import time
from pathlib import Path

from fsjax.errors import FsjaxError


@dataclasses.dataclass(frozen=True)
class InferOptions:
    """What to run on what, and what to write (the flags of ``fsjax infer``)."""

    checkpoint: str
    input: str
    out: str
    camera: str | None = None  # a camera_info YAML; None: the default camera, with a warning
    height_m: float | None = None
    pitch_deg: float | None = None
    roll_deg: float | None = None
    yaw_deg: float | None = None
    max_range_m: float | None = None
    border: str = "polar"
    points: int = 64
    pcd: bool = False
    bag: bool = False
    grid: bool = False  # the fused occupancy grid: grid.png, grid.npy, grid.yaml
    batch_size: int = 8
    max_frames: int | None = None
    max_side: int = 2048
    blur_scale: float = 1.0
    # where the network runs (fsjax.runtime.add_runtime_arguments): jax | onnxruntime | openvino
    runtime: str = "jax"
    precision: str | None = None  # float32 | bfloat16 | int8; default: the checkpoint's dtype
    calibration: str | None = None  # int8: dataset spec of the calibration frames
    export_cache: str | None = None
    runtime_threads: int | None = None
    tta: str = "none"  # "flip": average with the mirrored frame (2x the network)
    trained_weights: bool = False  # True: the trained weights even where an EMA was kept


def _batches(stream, batch_size: int):
    """Lists of up to ``batch_size`` frames; a Ctrl-C ends the stream (a camera's way to stop)."""
    batch = []
    try:
        for frame in stream:
            batch.append(frame)
            if len(batch) == batch_size:
                yield batch
                batch = []
    except KeyboardInterrupt:
        print("fsjax infer: interrupted; finishing the outputs", file=sys.stderr)
    if batch:
        yield batch


def run(options: InferOptions) -> dict:
    """Run ``options.checkpoint`` on ``options.input``, writing into ``options.out``.

    Returns ``{"frames", "fps" (pipeline only), "points", "compile_s", "outputs", "line"}``;
    ``line`` is the one-line summary ``fsjax infer`` prints.
    """
    import jax
    import numpy as np
    from tqdm import tqdm

    from fsjax import calibration, checkpoint, frames as frames_lib, pipeline, runtime
    from fsjax.outputs import InferWriters

    model_config, variables, meta = checkpoint.load_for_inference(Path(options.checkpoint),
                                                                  ema=not options.trained_weights)
    predictor = runtime.predictor_for(runtime.RuntimeOptions.from_fields(options), model_config,
                                      variables, meta, options.checkpoint,
                                      log=lambda line: print(f"fsjax: {line}", file=sys.stderr))
    kind, stream = frames_lib.open_frames(options.input, max_side=options.max_side,
                                          max_frames=options.max_frames)
    first = next(stream, None)
    if first is None:
        raise FsjaxError(f"{options.input}: no frames to process")
    height, width = first.image.shape[:2]
    camera = calibration.camera_for_frames(
        width, height, options.camera, height_m=options.height_m, pitch_deg=options.pitch_deg,
        roll_deg=options.roll_deg, yaw_deg=options.yaw_deg, max_range_m=options.max_range_m)
    undistort = pipeline.undistorter_for(camera)  # frames are undistorted here, on the host
    out = Path(options.out)
    out.mkdir(parents=True, exist_ok=True)
    InferWriters.check_new(out, options.bag)
    run = pipeline.freeze(pipeline.make_pipeline(model_config, camera, options.border,
                                                 options.points, options.blur_scale,
                                                 network=predictor.apply, tta=options.tta),
                          variables)
    total = options.max_frames  # video, camera: length unknown
    if kind in ("image", "folder"):
        count = 1 if kind == "image" else len(frames_lib.image_files(options.input))
        total = count if options.max_frames is None else min(count, options.max_frames)

    writers = InferWriters(out, kind, camera, model_config.size, pcd=options.pcd, bag=options.bag,
                           grid=options.grid, n_points=options.points,
                           blur_scale=options.blur_scale, keep=model_config.keep)
    scan = None
    if options.border == "polar" and options.bag:  # polar rays mimic a LIDAR: also a LaserScan
        scan = jax.jit(jax.vmap(writers.scan_fn))
    bar = None
    try:
        started = time.perf_counter()
        shape = jax.ShapeDtypeStruct((options.batch_size, height, width, 3), np.uint8)
        compiled = run.lower(shape).compile()
        compile_s = time.perf_counter() - started
        bar = tqdm(total=total, desc="infer", unit="frame", file=sys.stderr, dynamic_ncols=True)
        pipeline_s = 0.0
        for batch in _batches(itertools.chain([first], stream), options.batch_size):
            images = np.stack([f.image if undistort is None else undistort(f.image) for f in batch])
            if len(batch) < options.batch_size:  # pad, so one compiled shape serves every batch
                images = np.concatenate([images, np.zeros((options.batch_size - len(batch),)
                                                          + images.shape[1:], np.uint8)])
            tic = time.perf_counter()
            result = jax.block_until_ready(compiled(images))
            pipeline_s += time.perf_counter() - tic
            result = jax.tree_util.tree_map(np.asarray, result)
            ranges = None
            if scan is not None:
                ranges = np.asarray(scan(result.points, result.point_valid & result.hit,
                                         result.free))
            writers.write(batch, result, ranges)
            bar.update(len(batch))
    finally:
        if bar is not None:
            bar.close()
        writers.close()
    frames_done = writers.counts["frames"]
    fps = frames_done / pipeline_s if pipeline_s > 0 else float("nan")
    line = (f"fsjax infer: {frames_done} frames, {fps:.1f} fps (pipeline only, batch "
            f"{options.batch_size}, {width}x{height} -> {model_config.size}, on "
            f"{jax.devices()[0].platform}, network on {predictor.name}; compile {compile_s:.1f} s), "
            f"{writers.counts['points']} points; {writers.where()}")
    return {"frames": frames_done, "fps": fps, "points": writers.counts["points"],
            "compile_s": compile_s, "outputs": writers.where(), "line": line}


