"""What ``fsjax infer`` writes per frame: overlays (PNGs or a video), PCD files, a rosbag2
(PointCloud2, LaserScan for polar, OccupancyGrid with the grid), a bird's-eye plot of all
frames' points, a contact sheet of the first frames (each overlay beside its own points) and
the fused occupancy grid (PNG + ``.npy`` + map_server YAML).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fsjax import grid as grid_lib, pointcloud, visualize
from fsjax.config import DEFAULT_KEEP
from fsjax.errors import FsjaxError
from fsjax.pointcloud import blur_weight
from fsjax.ros import messages

# rosbag2 names its bags as directories without the ROS 1 ".bag" suffix (readers such as
# rosbags.highlevel.AnyReader take a path ending in .bag for a ROS 1 bag file).
BAG_NAME = "points_bag"
GRID_NAME = "grid.png"
SHEET_NAME = "contact_sheet.png"
SHEET_FRAMES = 8   # frames on the contact sheet: the first ones of the input


class InferWriters:
    """Everything ``fsjax infer`` writes (see module doc).

    Args:
      out: output folder (exists).
      kind: the input kind of fsjax.frames.open_frames ("image", "folder", "video", "camera").
      camera: the frames' camera; model_size: the network's S; keep: the share of the rows
        it sees (``ModelConfig.keep``).
      pcd, bag, grid: write pcd/<frame>.pcd, points_bag/, grid.{png,npy,yaml}.
      n_points: border points per frame (LaserScan rays); blur_scale: intensity scale.
    """

    def __init__(self, out: Path, kind: str, camera, model_size: int, *, pcd: bool = False,
                 bag: bool = False, grid: bool = False, n_points: int = 64,
                 blur_scale: float = 1.0, keep: float = DEFAULT_KEEP):
        self.out, self.camera, self.size, self.keep = out, camera, model_size, keep
        self.blur_scale = blur_scale
        self.as_video = kind in ("video", "camera")
        self.video = None
        if not self.as_video:
            (out / "overlays").mkdir(exist_ok=True)
        self.pcd = out / "pcd" if pcd else None
        if self.pcd:
            self.pcd.mkdir(exist_ok=True)
        self.grid_spec = self.logodds = self.grid_step = None
        if grid:  # fused over frames in base_link: infer has no odometry (a still camera)
            self.grid_spec = grid_lib.GridSpec.ahead_of(camera)
            self.logodds = grid_lib.empty_grid(self.grid_spec)
            self.grid_step = grid_lib.make_grid_step(camera, model_size, self.grid_spec, keep)
        self.bag = self.scan = self.scan_fn = None
        if bag:
            self.bag = messages.BagWriter(out / BAG_NAME, frame_id=camera.frame_id)
            self.bag.__enter__()
            # LaserScan rays over the ground the camera sees (messages.scan_view); polar only.
            view, self.scan_fn = messages.make_camera_scan(camera, model_size, n_points, keep)
            self.scan = (view.angle_min, view.angle_max, n_points)
        self.birdseye = visualize.BirdsEye.for_camera(camera, model_size, keep)
        self.sheet = []   # (overlay, its own bird's-eye plot) of the first SHEET_FRAMES frames
        self.counts = {"frames": 0, "points": 0}

    @staticmethod
    def check_new(out: Path, bag: bool) -> None:
        """Refuse to start when the bag would overwrite an existing one."""
        if bag and (out / BAG_NAME).exists():
            raise FsjaxError(f"{out / BAG_NAME}: already exists; choose another --out or "
                             f"remove it")

    def _overlay(self, frame, result, index):
        image = visualize.overlay(frame.image, result.margin[index], result.uv[index],
                                  result.border_valid[index], result.hit[index], self.keep,
                                  size=self.size)
        if len(self.sheet) < SHEET_FRAMES:
            plot = visualize.BirdsEye.for_camera(self.camera, self.size, self.keep,
                                                 size_px=max(64, image.shape[0]))
            plot.add(result.points[index], result.point_valid[index])
            self.sheet.append((image, plot.image()))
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
        for i, frame in enumerate(frames):
            points, valid = result.points[i], result.point_valid[i]
            self._overlay(frame, result, i)
            self.birdseye.add(points, valid)
            if self.pcd:
                pointcloud.write_pcd(self.pcd / f"{frame.name}.pcd", points, result.intensity[i],
                                     valid)
            if self.grid_step is not None:
                self.logodds = self.grid_step(
                    self.logodds, result.uv[i], result.hit[i], points, valid,
                    blur_weight(result.blur[i], grid_lib.BLUR_REFERENCE), np.zeros(3, np.float32))
            if self.bag:
                self.bag.write_cloud(points, result.intensity[i], valid, frame.stamp_ns)
                if ranges is not None:
                    lo, hi, n = self.scan
                    self.bag.write_scan(ranges[i], lo, hi, messages.scan_increment(lo, hi, n),
                                        frame.stamp_ns, 0.0, self.camera.max_range_m,
                                        float(result.blur[i]) * self.blur_scale)
                if self.grid_step is not None:
                    self.bag.write_grid(self.logodds, self.grid_spec, frame.stamp_ns)
            self.counts["frames"] += 1
            self.counts["points"] += int(valid.sum())

    def close(self) -> None:
        if self.video is not None:
            self.video.release()
        if self.bag is not None:
            self.bag.__exit__(None, None, None)
        visualize.write_png(self.out / "birdseye.png", self.birdseye.image())
        if self.sheet:
            visualize.write_png(self.out / SHEET_NAME, visualize.contact_sheet(self.sheet))
        if self.grid_spec is not None:
            grid_lib.write_map(self.logodds, self.out / GRID_NAME, self.grid_spec)

    def where(self) -> str:
        parts = [f"overlays -> {self.out / ('overlay.mp4' if self.as_video else 'overlays')}",
                 f"bird's-eye -> {self.out / 'birdseye.png'}",
                 f"contact sheet -> {self.out / SHEET_NAME}"]
        if self.pcd:
            parts.append(f"pcd -> {self.pcd}")
        if self.bag:
            parts.append(f"bag -> {self.out / BAG_NAME}")
        if self.grid_spec is not None:
            parts.append(f"grid -> {self.out / 'grid.png'} (+ .npy, .yaml)")
        return ", ".join(parts)
