"""`fsjax infer`: CamVid frames -> overlays, bird's-eye plot, PCD files, a rosbag2, fps."""

import shutil

import cv2
import numpy as np
import pytest
import yaml
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from fsjax import visualize
from fsjax.cli import main
from fsjax.grid import occupancy_values
from fsjax.pointcloud import read_pcd
from helpers import write_checkpoint
from test_pipeline import MODEL, wired_variables

TYPESTORE = get_typestore(Stores.ROS2_HUMBLE)
POINTS = 16


@pytest.fixture(scope="module")
def checkpoint_dir(tmp_path_factory):
    """A `fsjax train --out` folder holding the hand-wired size-32 network (flat = free)."""
    return write_checkpoint(tmp_path_factory.mktemp("run"), MODEL, wired_variables())


def read_bag(path):
    with Reader(path) as reader:
        return [(c.topic, c.msgtype, t, TYPESTORE.deserialize_cdr(raw, c.msgtype))
                for c, t, raw in reader.messages()]


def blur_factor(rgb):
    """Variance of |4-neighbour Laplacian| of the greyscale, computed with OpenCV."""
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float64)
    return np.abs(cv2.Laplacian(grey, cv2.CV_64F, ksize=1)).var()


def test_infer_on_camvid_frames(tmp_path, camvid_dir, checkpoint_dir, capsys):
    frames_dir = tmp_path / "frames"
    frames_dir.mkdir()
    sources = sorted((camvid_dir / "val").glob("*.png"))[:3]
    for path in sources:
        shutil.copy(path, frames_dir)
    out = tmp_path / "out"
    code = main(["infer", "--checkpoint", str(checkpoint_dir), "--input", str(frames_dir),
                 "--out", str(out), "--points", str(POINTS), "--batch-size", "2", "--pcd", "--bag", "--grid"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "3 frames" in captured.out and " fps " in captured.out
    assert "default camera for 480x360" in captured.err

    counts = []
    for path in sources:
        frame = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
        overlay = cv2.cvtColor(cv2.imread(str(out / "overlays" / f"{path.stem}.png")),
                               cv2.COLOR_BGR2RGB)
        assert overlay.shape == frame.shape
        assert np.array_equal(overlay[:100], frame[:100])  # above the crop: untouched
        assert not np.array_equal(overlay, frame)          # tint or border points drawn
        points, intensity = read_pcd(out / "pcd" / f"{path.stem}.pcd")
        assert 1 <= len(points) <= POINTS
        assert np.all(points[:, 2] == 0) and np.all(points[:, 0] > 0)
        assert np.all(np.hypot(points[:, 0], points[:, 1]) <= 10.0)
        np.testing.assert_allclose(intensity, blur_factor(frame), rtol=1e-4)
        counts.append(len(points))
    assert cv2.imread(str(out / "birdseye.png")).shape == (480, 480, 3)
    check_contact_sheet(out / "contact_sheet.png", out, sources)

    # rosbag2 bag directory named without the ROS 1 ".bag" suffix: both readers open it.
    messages = read_bag(out / "points_bag")
    with AnyReader([out / "points_bag"], default_typestore=TYPESTORE) as reader:
        assert [(c.topic, t) for c, t, _ in reader.messages()] == [(m[0], m[2]) for m in messages]
    clouds = [m for m in messages if m[1] == "sensor_msgs/msg/PointCloud2"]
    scans = [m for m in messages if m[1] == "sensor_msgs/msg/LaserScan"]
    grids = [m for m in messages if m[1] == "nav_msgs/msg/OccupancyGrid"]
    assert len(clouds) == 3 and len(scans) == 3 and len(grids) == 3 and len(messages) == 9
    assert {m[0] for m in grids} == {"/fsjax/grid"}
    assert [m[2] for m in clouds] == [0, 100_000_000, 200_000_000]
    assert [m[3].width for m in clouds] == counts
    assert all(m[3].header.frame_id == "base_link" for m in clouds + scans)
    for _, _, _, scan in scans:
        assert len(scan.ranges) == POINTS
        finite = np.isfinite(scan.ranges)
        assert finite.any() and np.all(scan.ranges[finite] <= scan.range_max)

    # The fused grid: the last OccupancyGrid in the bag is the grid written to grid.{png,npy,yaml}.
    meta = yaml.safe_load((out / "grid.yaml").read_text())
    logodds = np.load(out / "grid.npy")
    assert meta["image"] == "grid.png" and meta["mode"] == "trinary"
    assert cv2.imread(str(out / "grid.png"), cv2.IMREAD_UNCHANGED).shape == logodds.shape
    last = grids[-1][3]
    assert (last.info.height, last.info.width) == logodds.shape
    assert last.info.resolution == pytest.approx(meta["resolution"])
    cells = np.asarray(last.data).reshape(logodds.shape)
    np.testing.assert_array_equal(cells, occupancy_values(logodds))
    assert (cells[logodds == 0] == -1).all()  # never seen: unknown
    assert (cells == 100).any() and (cells == 0).any()  # occupied and free


def test_infer_on_a_video_with_a_calibration_of_another_resolution(tmp_path, checkpoint_dir,
                                                                   capsys):
    video = tmp_path / "clip.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (64, 48))
    rng = np.random.default_rng(0)
    for _ in range(3):
        frame = np.full((48, 64, 3), 120, np.uint8)
        frame[:24] = rng.integers(0, 256, (24, 64, 3))  # textured wall, flat floor
        writer.write(frame)
    writer.release()
    calibration = tmp_path / "camera.yaml"
    calibration.write_text(
        "image_width: 128\nimage_height: 96\n"
        "camera_matrix: {rows: 3, cols: 3, data: [100, 0, 63.5, 0, 100, 47.5, 0, 0, 1]}\n"
        "distortion_model: plumb_bob\n"
        "distortion_coefficients: {rows: 1, cols: 5, data: [-0.05, 0.01, 0, 0, 0]}\n"
        "mounting: {height_m: 0.4, pitch_deg: 25}\n")
    out = tmp_path / "out"
    code = main(["infer", "--checkpoint", str(checkpoint_dir), "--input", str(video),
                 "--out", str(out), "--camera", str(calibration), "--border", "vertical",
                 "--points", "8", "--pcd"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "scaled from 128x96" in captured.err and "3 frames" in captured.out
    capture = cv2.VideoCapture(str(out / "overlay.mp4"))
    assert capture.isOpened() and int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == 3
    assert (capture.get(cv2.CAP_PROP_FRAME_WIDTH), capture.get(cv2.CAP_PROP_FRAME_HEIGHT)) == (64, 48)
    capture.release()
    assert sorted(p.name for p in (out / "pcd").iterdir()) == [
        "frame_000000.pcd", "frame_000001.pcd", "frame_000002.pcd"]
    points, _ = read_pcd(out / "pcd" / "frame_000000.pcd")
    assert len(points) >= 4  # the vertical columns meet the wall


@pytest.mark.parametrize("flag, value, message", [
    ("--input", "does/not/exist", "does/not/exist: input not found"),
    ("--camera", "missing.yaml", "missing.yaml: cannot read camera calibration"),
    ("--pitch-deg", "-80", "no ground is visible"),
    ("--input", "9", "camera 9: cannot open camera index 9"),
])
def test_infer_user_errors_exit_2_with_one_line(tmp_path, checkpoint_dir, capsys, flag, value,
                                                message):
    image = tmp_path / "frame.png"
    cv2.imwrite(str(image), np.full((48, 64, 3), 100, np.uint8))
    args = {"--checkpoint": str(checkpoint_dir), "--input": str(image), "--out": str(tmp_path / "o")}
    args[flag] = value
    code = main(["infer"] + [item for pair in args.items() for item in pair])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and err[0].startswith("fsjax: error: ") and message in err[0], err


# ----------------------------------------------------------------------------- pictures


def test_free_to_frame_fills_the_crop_and_leaves_the_top_not_free():
    free = np.zeros((32, 32), bool)
    free[16:, :16] = True  # bottom-left quarter of the model frame
    full = visualize.free_to_frame(free, (48, 64))
    assert full.shape == (48, 64) and not full[:16].any()  # crop_top(48) = 16
    expected = np.zeros((48, 64), bool)
    expected[32:, :32] = True
    np.testing.assert_array_equal(full, expected)


def test_overlay_free_pixels_are_the_evaluation_s_free_pixels(tmp_path):
    """The overlay `fsjax infer` writes tints exactly the pixels evaluation scores as free."""
    import jax.numpy as jnp

    from fsjax import evaluate, frames as frames_lib, pipeline
    from fsjax.config import CameraConfig, ModelConfig
    from fsjax.model import FreespaceNet
    from fsjax.outputs import InferWriters

    def network(variables, image, aux):  # free where the frame is brighter than mid-grey
        return jnp.stack([jnp.zeros_like(image[..., 0]), image[..., 0]], axis=-1)

    rows, cols = np.mgrid[:48, :64]
    grey = np.clip(20 + 3 * cols + 2 * np.abs(rows - 30) - 2 * rows, 10, 245).astype(np.uint8)
    frames = np.repeat(grey[None, ..., None], 3, axis=-1)
    config, camera = ModelConfig(size=32, aux=False), CameraConfig.default_for(64, 48)
    result = pipeline.make_pipeline(config, camera, n_points=POINTS, network=network)({}, frames)
    result = type(result)(*(np.asarray(field) for field in result))
    scored = np.asarray(evaluate.make_predict_fn(FreespaceNet(config), network)({}, frames))[0]
    assert 0 < scored[16:].mean() < 1  # a boundary crossing the crop
    writers = InferWriters(tmp_path, "image", camera, config.size)
    writers.write([frames_lib.Frame("ramp", frames[0], 0)], result, None)
    written = cv2.cvtColor(cv2.imread(str(tmp_path / "overlays" / "ramp.png")), cv2.COLOR_BGR2RGB)
    tinted = np.any(written != frames[0], axis=-1)
    drawn = np.zeros_like(tinted)  # the border points' discs are drawn over the tint
    for u, v in visualize.border_to_frame(result.uv[0], config.size, (48, 64)):
        drawn[max(0, round(v) - 3): round(v) + 4, max(0, round(u) - 3): round(u) + 4] = True
    np.testing.assert_array_equal(tinted[~drawn], scored[~drawn] != 0)
    np.testing.assert_array_equal(visualize.free_to_frame(result.margin[0], (48, 64)), scored != 0)


def test_overlay_tints_free_space_and_draws_border_points():
    frame = np.full((48, 64, 3), 100, np.uint8)
    free = np.zeros((32, 32), bool)
    free[20:] = True
    uv = np.array([[16.0, 19.0], [5.0, 5.0]], np.float32)
    out = visualize.overlay(frame, free, uv, valid=np.array([True, False]),
                            hit=np.array([True, False]))
    assert out.shape == frame.shape and out.dtype == np.uint8
    np.testing.assert_array_equal(out[:16], frame[:16])
    green = out[46, 5]
    assert green[1] > 150 and green[0] < 100 and green[2] < 100   # free: tinted green
    u, v = visualize.border_to_frame(uv[:1], 32, (48, 64))[0]
    assert tuple(out[int(round(v)), int(round(u))]) == visualize.HIT_COLOR
    assert np.array_equal(out[20:24, 8:14], frame[20:24, 8:14])   # invalid point not drawn


def check_contact_sheet(path, out, sources) -> None:
    """Each frame's tile on the sheet is its own overlay beside a plot of its own points only."""
    from fsjax.config import CameraConfig

    sheet = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    camera = CameraConfig.default_for(480, 360)
    per_row = 2
    assert sheet.shape[0] == 240 * -(-len(sources) // per_row)
    pairs = []
    for source in sources:
        overlay = cv2.cvtColor(cv2.imread(str(out / "overlays" / f"{source.stem}.png")),
                               cv2.COLOR_BGR2RGB)
        plot = visualize.BirdsEye.for_camera(camera, MODEL.size, size_px=overlay.shape[0])
        plot.add(read_pcd(out / "pcd" / f"{source.stem}.pcd")[0])
        pairs.append((overlay, plot.image()))
    np.testing.assert_array_equal(sheet, visualize.contact_sheet(pairs, 240, per_row))
    # not the pile of every frame's points that birdseye.png is
    piled = [(overlay, visualize.birdseye(np.zeros((0, 3)))) for overlay, _ in pairs]
    assert not np.array_equal(sheet, visualize.contact_sheet(piled, 240, per_row))


def test_contact_sheet_puts_each_frame_beside_its_plot():
    red, blue = np.zeros((30, 40, 3), np.uint8), np.zeros((60, 60, 3), np.uint8)
    red[..., 0], blue[..., 2] = 255, 255
    sheet = visualize.contact_sheet([(red, blue)] * 3, tile_height=20, per_row=2)
    assert sheet.shape[0] == 40                                # 3 pairs, 2 to a row: 2 rows
    left, right = sheet[:20, :27], sheet[:20, 29:49]           # 40x30 -> 27x20, gap 2, 60 -> 20
    assert (left[..., 0] == 255).all() and (right[..., 2] == 255).all()
    assert (sheet[20:, sheet.shape[1] // 2 + 1:] == 255).all()  # the short last row: white
    with pytest.raises(Exception, match="at least one pair"):
        visualize.contact_sheet([])


def test_birdseye_puts_points_ahead_up_and_left_left():
    plot = visualize.BirdsEye(range_m=4.0, size_px=200)
    plot.add(np.array([[2.0, 1.0, 0.0], [9.0, 0.0, 0.0]]), np.array([True, True]))
    image = plot.image()
    assert image.shape == (200, 200, 3) and plot.count == 2
    col, row = plot.to_pixels(np.array([[2.0, 1.0]]))[0]
    assert col < 100 and row < plot.origin[1]  # left of centre, above the robot
    assert tuple(image[int(round(row)), int(round(col))]) == visualize.POINT_COLOR


def test_input_panels_are_rgb_sobel_x_sobel_y_laplacian():
    rng = np.random.default_rng(2)
    frame = rng.integers(0, 256, (40, 50, 3), dtype=np.uint8)
    panels = visualize.input_panels(frame)
    assert panels.shape == (40, 200, 3) and panels.dtype == np.uint8
    np.testing.assert_array_equal(panels[:, :50], frame)
    grey = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY)
    for k, (dx, dy) in enumerate([(1, 0), (0, 1)], start=1):
        sobel = cv2.convertScaleAbs(cv2.Sobel(grey, cv2.CV_64F, dx, dy, ksize=3))
        np.testing.assert_array_equal(panels[:, 50 * k:50 * (k + 1), 0], sobel)
    laplacian = cv2.convertScaleAbs(cv2.Laplacian(grey, cv2.CV_64F, ksize=1))
    np.testing.assert_array_equal(panels[:, 150:, 1], laplacian)
