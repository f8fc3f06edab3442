"""``fsjax infer`` as a library function: frames from images, a folder, a video or a camera ->
the jitted pipeline -> overlays, a bird's-eye plot, PCD files, a rosbag2.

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
    batch_size: int = 8
    max_frames: int | None = None
    max_side: int = 2048
    blur_scale: float = 1.0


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


class InferWriters:
    """Everything ``fsjax infer`` writes, per frame: overlays, PCD files, bag, bird's-eye plot."""

    def __init__(self, args: "InferOptions", kind: str, out: Path, camera, model_size: int):
        import math

        from fsjax import pointcloud, visualize

        self.out, self.camera, self.size = out, camera, model_size
        self.blur_scale = args.blur_scale
        self.as_video = kind in ("video", "camera")
        self.video = None
        if not self.as_video:
            (out / "overlays").mkdir(exist_ok=True)
        self.pcd = out / "pcd" if args.pcd else None
        if self.pcd:
            self.pcd.mkdir(exist_ok=True)
        self.bag = None
        if args.bag:
            self.bag = pointcloud.BagWriter(out / "points.bag", frame_id=camera.frame_id)
            self.bag.__enter__()
        # LaserScan rays: the polar rays' half-plane, [-pi/2, pi/2] about x forward.
        self.scan = (-math.pi / 2, math.pi / 2, args.points)
        self.birdseye = visualize.BirdsEye.for_camera(camera, model_size)
        self.counts = {"frames": 0, "points": 0}

    def _overlay(self, frame, result, index):
        from fsjax import visualize

        image = visualize.overlay(frame.image, result.free[index], result.uv[index],
                                  result.border_valid[index], result.hit[index], size=self.size)
        if not self.as_video:
            visualize.write_png(self.out / "overlays" / f"{frame.name}.png", image)
            return
        import cv2

        if self.video is None:
            path = self.out / "overlay.mp4"
            self.video = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10.0,
                                         (image.shape[1], image.shape[0]))
            if not self.video.isOpened():
                raise FsjaxError(f"{path}: cannot write video (OpenCV has no mp4v encoder)")
        self.video.write(cv2.cvtColor(image, cv2.COLOR_RGB2BGR))

    def write(self, frames, result, ranges) -> None:
        """One batch: ``frames`` (list of Frame), ``result`` a numpy PipelineOutput (B, ...),
        ``ranges`` (B, n) LaserScan ranges or None."""
        from fsjax import pointcloud

        for i, frame in enumerate(frames):
            points, valid = result.points[i], result.point_valid[i]
            self._overlay(frame, result, i)
            self.birdseye.add(points, valid)
            if self.pcd:
                pointcloud.write_pcd(self.pcd / f"{frame.name}.pcd", points, result.intensity[i],
                                     valid)
            if self.bag:
                self.bag.write_cloud(points, result.intensity[i], valid, frame.stamp_ns)
                if ranges is not None:
                    lo, hi, n = self.scan
                    self.bag.write_scan(ranges[i], lo, hi, pointcloud.scan_increment(lo, hi, n),
                                        frame.stamp_ns, 0.0, self.camera.max_range_m,
                                        float(result.blur[i]) * self.blur_scale)
            self.counts["frames"] += 1
            self.counts["points"] += int(valid.sum())

    def close(self) -> None:
        from fsjax import visualize

        if self.video is not None:
            self.video.release()
        if self.bag is not None:
            self.bag.__exit__(None, None, None)
        visualize.write_png(self.out / "birdseye.png", self.birdseye.image())

    def where(self) -> str:
        parts = [f"overlays -> {self.out / ('overlay.mp4' if self.as_video else 'overlays')}",
                 f"bird's-eye -> {self.out / 'birdseye.png'}"]
        if self.pcd:
            parts.append(f"pcd -> {self.pcd}")
        if self.bag:
            parts.append(f"bag -> {self.out / 'points.bag'}")
        return ", ".join(parts)


def run(options: InferOptions) -> dict:
    """Run ``options.checkpoint`` on ``options.input``, writing into ``options.out``.

    Returns ``{"frames", "fps" (pipeline only), "points", "compile_s", "outputs", "line"}``;
    ``line`` is the one-line summary ``fsjax infer`` prints.
    """
    import jax
    import numpy as np
    from tqdm import tqdm

    from fsjax import calibration, checkpoint, frames as frames_lib, pipeline, pointcloud

    model_config, variables, _ = checkpoint.load_for_inference(Path(options.checkpoint))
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
    if options.bag and (out / "points.bag").exists():
        raise FsjaxError(f"{out / 'points.bag'}: already exists; choose another --out or remove it")
    run = pipeline.freeze(pipeline.make_pipeline(model_config, camera, options.border,
                                                 options.points, options.blur_scale), variables)
    total = options.max_frames  # video, camera: length unknown
    if kind in ("image", "folder"):
        count = 1 if kind == "image" else len(frames_lib.image_files(options.input))
        total = count if options.max_frames is None else min(count, options.max_frames)

    writers = InferWriters(options, kind, out, camera, model_config.size)
    scan = None
    if options.border == "polar" and options.bag:  # polar rays mimic a LIDAR: also a LaserScan
        lo, hi, n = writers.scan
        scan = jax.jit(jax.vmap(lambda p, v: pointcloud.points_to_scan(p, v, lo, hi, n)))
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
                ranges = np.asarray(scan(result.points, result.point_valid & result.hit))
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
            f"{jax.devices()[0].platform}; compile {compile_s:.1f} s), "
            f"{writers.counts['points']} points; {writers.where()}")
    return {"frames": frames_done, "fps": fps, "points": writers.counts["points"],
            "compile_s": compile_s, "outputs": writers.where(), "line": line}


