"""One camera frame -> the node's messages, with the same pipeline as ``fsjax infer``.

:class:`FrameProcessor` holds what outlives a frame (the compiled pipeline per camera, the fused
grid) and turns a decoded RGB frame plus its stamp and camera into :class:`~fsjax.ros.messages.
RosMessage`s: PointCloud2, LaserScan (polar), freespace Image, OccupancyGrid, optional overlay.
No rclpy here, so it runs (and is tested) without ROS; :mod:`fsjax.ros.node` feeds it.
"""

from __future__ import annotations

import time
from typing import NamedTuple

import jax
import numpy as np

from fsjax import geometry, grid as grid_lib, pipeline, preprocess, visualize
from fsjax.config import CameraConfig, ModelConfig
from fsjax.pointcloud import blur_weight
from fsjax.ros import messages


class Compiled(NamedTuple):
    """Everything compiled for one camera (and so one frame size)."""

    camera: CameraConfig
    run: object            # frames (1, H, W, 3) uint8 -> PipelineOutput
    undistort: object      # host-side Undistorter or None
    scan: object           # (points, valid, free) -> ranges, or None
    scan_view: object      # messages.ScanView of the scan, or None
    grid_step: object      # see fsjax.grid.make_grid_step
    grid_spec: grid_lib.GridSpec
    forward_xy: np.ndarray  # the optical axis on the ground plane (for "behind the camera")
    sensor_xy: np.ndarray
    free_frame: object     # margin (S, S) -> (H, W) bool freespace at frame resolution


class Result(NamedTuple):
    messages: list          # (output name, RosMessage): points, scan, freespace, grid, overlay
    points: int             # valid points published
    dropped_points: int     # points removed as NaN / inf / behind the camera
    pipeline_s: float       # the jitted pipeline's own time


class FrameProcessor:
    """The node's per-frame work (see module doc).

    Args:
      model_config, variables: the network (``fsjax.checkpoint.load_for_inference``).
      method, n_points, blur_scale: border method, points per frame, intensity scale.
      frame_id: base frame of points, scan and (without odometry) grid.
      overlay: also produce an rgb8 overlay Image.
      fuse: fuse the grid over frames in the odometry frame (poses given per frame); else each
        frame's grid alone, in the base frame.
      grid_resolution_m, grid_size_m: the grid's cell and, when fusing, its side.
      blur_reference: blur factor of a frame that counts fully in the fused grid.
      network: where the network runs (a :class:`fsjax.runtime.Predictor`'s ``apply``;
        default JAX, :func:`fsjax.pipeline.make_pipeline`).
      thresholds: (free, occupied) occupancy probabilities of the OccupancyGrid's cells.
    """

    def __init__(self, model_config: ModelConfig, variables, method: str = "polar",
                 n_points: int = pipeline.DEFAULT_POINTS, blur_scale: float = 1.0,
                 frame_id: str = "base_link", overlay: bool = False, fuse: bool = False,
                 grid_resolution_m: float = 0.05, grid_size_m: float = 20.0,
                 blur_reference: float = grid_lib.BLUR_REFERENCE, network=None,
                 thresholds: tuple[float, float] = (grid_lib.MAP_FREE_THRESH,
                                                    grid_lib.MAP_OCCUPIED_THRESH)):
        self.model_config, self.variables, self.network = model_config, variables, network
        self.method, self.n_points, self.blur_scale = method, n_points, blur_scale
        self.frame_id, self.overlay, self.fuse = frame_id, overlay, fuse
        self.grid_resolution_m, self.grid_size_m = grid_resolution_m, grid_size_m
        self.blur_reference, self.thresholds = blur_reference, tuple(thresholds)
        self.compiled: Compiled | None = None
        self.compiles = 0
        self.logodds = None
        self.fused_spec: grid_lib.GridSpec | None = None

    def reconfigure(self, **options) -> None:
        """Change constructor options (not ``fuse`` or the network) between frames. The next
        :meth:`prepare` recompiles when an option the compiled programs depend on changed; a new grid
        cell or size restarts the fused grid (centred again by :meth:`fused_grid_for`)."""
        allowed = ("method", "n_points", "blur_scale", "frame_id", "overlay",
                   "grid_resolution_m", "grid_size_m", "blur_reference", "thresholds")
        unknown = set(options) - set(allowed)
        if unknown:
            raise TypeError(f"reconfigure: unknown options {sorted(unknown)}")
        changed = {k for k, v in options.items() if getattr(self, k) != v}
        for key in changed:
            setattr(self, key, options[key])
        if changed & {"grid_resolution_m", "grid_size_m"}:
            self.fused_spec, self.logodds = None, None
        if changed & {"method", "n_points", "blur_scale", "grid_resolution_m", "grid_size_m"}:
            self.compiled = None

    def is_prepared(self, camera: CameraConfig) -> bool:
        """Whether :meth:`prepare` for ``camera`` has nothing to compile."""
        return self.compiled is not None and self.compiled.camera == camera

    def prepare(self, camera: CameraConfig) -> Compiled:
        """Compile for ``camera`` (ahead of time, on a dummy frame of its size) unless it is
        the camera compiled last; returns the compiled set."""
        if self.is_prepared(camera):
            return self.compiled
        size, keep = self.model_config.size, self.model_config.keep
        # The weights stay an argument (not frozen in as fsjax infer does): XLA then does not
        # constant-fold them, which made compiling several times slower for the same output.
        run = pipeline.make_pipeline(self.model_config, camera, self.method, self.n_points,
                                     self.blur_scale, network=self.network)
        compiled = run.lower(self.variables, jax.ShapeDtypeStruct(
            (1, camera.height, camera.width, 3), np.uint8)).compile()
        compiled_run = lambda frames: compiled(self.variables, frames)  # noqa: E731
        scan = view = None
        if self.method == "polar":
            view, scan = messages.make_camera_scan(camera, size, self.n_points, keep)
            scan = jax.jit(scan)
        spec = self.fused_spec if self.fuse and self.fused_spec else \
            grid_lib.GridSpec.ahead_of(camera, self.grid_resolution_m)
        transform = np.asarray(geometry.camera_to_base(camera))
        axis = transform[:2, 2]
        norm = float(np.hypot(*axis))
        self.compiled = Compiled(camera, compiled_run, pipeline.undistorter_for(camera), scan,
                                 view, grid_lib.make_grid_step(camera, size, spec, keep), spec,
                                 axis / norm if norm > 1e-3 else np.zeros(2), transform[:2, 3],
                                 jax.jit(lambda margin: preprocess.to_frame(
                                     margin, (camera.height, camera.width), keep)))
        self.compiles += 1
        # Warm up the host-side jits too, so the first real frame is not the slow one.
        out = self._outputs(np.zeros((camera.height, camera.width, 3), np.uint8), np.zeros(3))[0]
        self.compiled.free_frame(out.margin)
        return self.compiled

    def _outputs(self, frame, pose):
        c = self.compiled
        tic = time.perf_counter()
        out = jax.tree_util.tree_map(lambda a: np.asarray(a)[0], jax.block_until_ready(
            c.run(frame[None])))
        pipeline_s = time.perf_counter() - tic
        points = out.points
        finite = np.all(np.isfinite(points), axis=1) & np.isfinite(out.intensity)
        ahead = (points[:, :2] - c.sensor_xy) @ c.forward_xy >= 0
        valid = out.point_valid & finite & ahead
        dropped = int((out.point_valid & ~valid).sum())
        points = np.where(valid[:, None], points, 0.0).astype(np.float32)
        ranges = None if c.scan is None else np.asarray(c.scan(points, valid & out.hit, out.free))
        if self.fuse:
            if self.logodds is None:
                self.logodds = grid_lib.empty_grid(c.grid_spec)
            weight = blur_weight(out.blur, self.blur_reference)
            start = self.logodds
        else:
            weight, start = np.float32(1.0), grid_lib.empty_grid(c.grid_spec)
        logodds = start if pose is None else c.grid_step(
            start, out.uv, out.hit, points, valid, weight, np.asarray(pose, np.float32))
        return out, points, valid, ranges, logodds, dropped, pipeline_s

    def fused_grid_for(self, x: float, y: float) -> None:
        """Centre the fused grid on the first odometry pose (call before the first frame)."""
        if self.fused_spec is None:
            self.fused_spec = grid_lib.GridSpec.around(x, y, self.grid_size_m,
                                                       self.grid_resolution_m)
            self.compiled = None  # recompile with the grid spec

    def process(self, frame: np.ndarray, stamp_ns: int, camera: CameraConfig,
                image_frame_id: str = "camera", pose=(0.0, 0.0, 0.0),
                grid_frame_id: str | None = None) -> Result:
        """One RGB frame ``(H, W, 3) uint8`` (camera.width x camera.height) -> its messages.

        Args:
          stamp_ns: the image's stamp, put on every message.
          image_frame_id: frame of the freespace / overlay images (the camera's).
          pose: robot (x, y, yaw) in the odometry frame at the image's stamp, when fusing;
            None: no pose for this frame, so it is not fused (the grid is published unchanged).
          grid_frame_id: frame of the grid (the odometry frame when fusing; else frame_id).
        """
        c = self.prepare(camera)
        undistorted = frame if c.undistort is None else c.undistort(frame)
        out, points, valid, ranges, logodds, dropped, pipeline_s = self._outputs(undistorted,
                                                                                   pose)
        if self.fuse:
            self.logodds = logodds
        intensity = out.intensity
        msgs = [("points", messages.cloud_message(points, intensity, valid, stamp_ns,
                                                  self.frame_id))]
        if ranges is not None:
            lo, hi = c.scan_view.angle_min, c.scan_view.angle_max
            msgs.append(("scan", messages.scan_message(
                ranges, lo, hi, messages.scan_increment(lo, hi, self.n_points), stamp_ns, 0.0,
                camera.max_range_m, float(out.blur) * self.blur_scale, frame_id=self.frame_id)))
        free = np.asarray(c.free_frame(out.margin))
        msgs.append(("freespace", messages.image_message(np.where(free, 255, 0).astype(np.uint8),
                                                         stamp_ns, image_frame_id)))
        msgs.append(("grid", messages.grid_message(logodds, c.grid_spec, stamp_ns,
                                                   grid_frame_id or self.frame_id,
                                                   self.thresholds)))
        if self.overlay:
            picture = visualize.overlay(frame, out.margin, out.uv, out.border_valid, out.hit,
                                        self.model_config.keep, size=self.model_config.size)
            msgs.append(("overlay", messages.image_message(picture, stamp_ns, image_frame_id)))
        return Result(msgs, int(valid.sum()), dropped, pipeline_s)
