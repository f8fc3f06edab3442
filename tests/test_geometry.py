"""Tests for fsjax.geometry and fsjax.config.CameraConfig: camera mounting, (un)distortion,
model-frame mapping, ground projection, calibration files."""

import dataclasses
import warnings

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsjax import calibration, geometry, preprocess
from fsjax.config import DISTORTION_MODELS, DISTORTION_TABLE, CameraConfig, from_dict, to_dict
from fsjax.errors import FsjaxError

PLUMB_BOB = (-0.28, 0.07, 1e-3, -5e-4, 0.01)
RATIONAL = (0.5, -0.1, 5e-4, -1e-3, 0.02, 0.8, -0.05, 0.01)
FISHEYE = (-0.0115, 0.0389, -0.0426, 0.0157)  # a real cv2.fisheye calibration's order of size

CAMERAS = {
    "none": CameraConfig(),
    "plumb_bob": CameraConfig(distortion_model="plumb_bob", distortion=PLUMB_BOB,
                              roll_deg=4.0, yaw_deg=-10.0, x_m=0.2, y_m=-0.1),
    "rational": CameraConfig(distortion_model="rational_polynomial", distortion=RATIONAL,
                             height_m=1.2, pitch_deg=35.0),
    # 640 px wide at fx = 200: about 185 deg across, so some ground is seen beyond 90 deg.
    "fisheye": CameraConfig(fx=200.0, fy=200.0, distortion_model="equidistant",
                            distortion=FISHEYE, pitch_deg=30.0, max_range_m=8.0),
}

# One compilation per distortion model (static) and shape; cameras go in as pytrees.
to_ground = jax.jit(geometry.pixels_to_ground, static_argnames="distorted")
to_pixels = jax.jit(geometry.ground_to_pixels)


def ground_points(seed, n=400, x=(-3.0, 9.0), y=(-5.0, 5.0)):
    """``(2n, 3)`` random ground points: n over the region, n close to the robot."""
    rng = np.random.default_rng(seed)
    near_x, near_y = (x[0] / 4, x[1] / 4), (y[0] / 4, y[1] / 4)
    xs = np.concatenate([rng.uniform(*x, n), rng.uniform(*near_x, n)])
    ys = np.concatenate([rng.uniform(*y, n), rng.uniform(*near_y, n)])
    return np.stack([xs, ys, np.zeros(2 * n)], -1).astype(np.float32)


def visible(points, uv, ok, config, margin_m=0.05):
    """Points in front of the camera, on the image and safely within max range."""
    offset = points[:, :2] - np.asarray(geometry.camera_to_base(config))[:2, 3]
    near = np.hypot(offset[:, 0], offset[:, 1]) < config.max_range_m - margin_m
    return np.asarray(ok & geometry.inside_image(uv, config.width, config.height)) & near


# --------------------------------------------------------------------------- mounting

def test_camera_to_base_axes_follow_rep103_and_the_mounting_angles():
    level = np.asarray(geometry.camera_to_base(CameraConfig(pitch_deg=0.0, x_m=0.3, y_m=-0.2)))
    rotation = level[:3, :3]
    np.testing.assert_allclose(rotation @ [0, 0, 1], [1, 0, 0], atol=1e-6)   # forward
    np.testing.assert_allclose(rotation @ [1, 0, 0], [0, -1, 0], atol=1e-6)  # right = -left
    np.testing.assert_allclose(rotation @ [0, 1, 0], [0, 0, -1], atol=1e-6)  # down
    np.testing.assert_allclose(level[:, 3], [0.3, -0.2, 0.5, 1.0], atol=1e-6)

    angle = np.deg2rad(30.0)
    pitched = np.asarray(geometry.camera_to_base(CameraConfig(pitch_deg=30.0)))[:3, :3]
    np.testing.assert_allclose(pitched @ [0, 0, 1], [np.cos(angle), 0, -np.sin(angle)], atol=1e-6)
    yawed = np.asarray(geometry.camera_to_base(CameraConfig(pitch_deg=0.0, yaw_deg=90.0)))[:3, :3]
    np.testing.assert_allclose(yawed @ [0, 0, 1], [0, 1, 0], atol=1e-6)  # turned left
    rolled = np.asarray(geometry.camera_to_base(CameraConfig(pitch_deg=0.0, roll_deg=30.0)))
    np.testing.assert_allclose(rolled[:3, :3] @ [1, 0, 0],
                               [0, -np.cos(angle), -np.sin(angle)], atol=1e-6)  # right side down

    for config in CAMERAS.values():
        r = np.asarray(geometry.camera_to_base(config))[:3, :3]
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-6)
        assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-6)


def test_full_camera_to_base_transform_replaces_the_mounting():
    mounted = CAMERAS["plumb_bob"]
    matrix = np.asarray(geometry.camera_to_base(mounted), np.float64)
    explicit = dataclasses.replace(mounted, camera_to_base=tuple(matrix.reshape(-1)),
                                   height_m=3.0, pitch_deg=-40.0)  # ignored
    uv = np.stack(np.meshgrid(np.linspace(0, 639, 9), np.linspace(200, 479, 7)), -1).reshape(-1, 2)
    points, ok = geometry.pixels_to_ground(uv, mounted)
    points_explicit, ok_explicit = geometry.pixels_to_ground(uv, explicit)
    assert np.asarray(ok).sum() > 20
    np.testing.assert_array_equal(ok, ok_explicit)
    np.testing.assert_allclose(points, points_explicit, atol=1e-5)


# --------------------------------------------------------------------------- distortion

@pytest.mark.parametrize("name", ["plumb_bob", "rational", "fisheye"])
def test_distortion_matches_opencv_both_ways(name):
    config = CAMERAS[name]
    k = np.array([[config.fx, 0, config.cx], [0, config.fy, config.cy], [0, 0, 1]])
    d = np.array(config.distortion)
    rng = np.random.default_rng(1)
    ideal = rng.uniform([40, 30], [600, 450], (200, 2))
    rays = np.concatenate([(ideal - [config.cx, config.cy]) / [config.fx, config.fy],
                           np.ones((200, 1))], -1)
    if name == "fisheye":
        expected = cv2.fisheye.projectPoints(rays[:, None], np.zeros(3), np.zeros(3), k, d)[0]
    else:
        expected = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), k, d)[0]
    distorted = np.asarray(geometry.distort_points(ideal, config))
    np.testing.assert_allclose(distorted, expected[:, 0], atol=2e-3)

    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
    if name == "fisheye":
        back = cv2.fisheye.undistortPoints(expected, k, d, P=k, criteria=criteria)[:, 0]
    else:
        back = cv2.undistortPoints(expected, k, d, P=k, criteria=criteria)[:, 0]
    undistorted, ok = geometry.undistort_points(expected[:, 0], config)
    assert np.asarray(ok).all()
    np.testing.assert_allclose(undistorted, back, atol=2e-3)
    np.testing.assert_allclose(undistorted, ideal, atol=2e-3)


# --------------------------------------------------------------------------- ground roundtrips

@pytest.mark.parametrize("name", list(CAMERAS))
def test_ground_pixel_ground_roundtrip_within_0_1_mm(name):
    config = CAMERAS[name]
    cam = geometry.Camera.from_config(config)
    points = ground_points(seed=2)
    uv, ok = to_pixels(points, cam)
    keep = visible(points, uv, ok, config)
    assert keep.sum() > 50
    back, valid = to_ground(uv, cam, jnp.asarray(keep))
    assert np.array_equal(np.asarray(valid), keep)
    error = np.linalg.norm(np.asarray(back) - points, axis=-1)[keep]
    assert error.max() < 1e-4
    if name == "fisheye":  # some of those rays are more than 90 deg off the optical axis
        rays = (points - np.asarray(geometry.camera_to_base(config))[:3, 3]) @ \
            np.asarray(geometry.camera_to_base(config))[:3, :3]
        assert (rays[keep, 2] < 0).any()


@pytest.mark.parametrize("distorted", [True, False])
def test_roundtrip_through_the_model_frame_crop_and_resize(distorted):
    size = 64
    config = dataclasses.replace(CameraConfig.default_for(480, 360), pitch_deg=25.0, roll_deg=-3.0,
                                 distortion_model="plumb_bob", distortion=PLUMB_BOB)
    # The model sees raw frames (distorted=True) or frames undistorted with the same camera
    # matrix, whose pixels are those of the ideal camera.
    seen_by = config if distorted else dataclasses.replace(config, distortion_model="none",
                                                           distortion=())
    points = ground_points(seed=3, x=(0.0, 3.0), y=(-1.5, 1.5))
    uv, ok = geometry.ground_to_pixels(points, seen_by)
    uv_model = geometry.image_to_model(uv, size, (360, 480))
    keep = visible(points, uv, ok, config) & np.asarray(geometry.inside_image(uv_model, size, size))
    assert keep.sum() > 50
    back, valid = geometry.model_pixels_to_ground(uv_model, jnp.asarray(keep), config, size,
                                                  distorted=distorted)
    assert np.array_equal(np.asarray(valid), keep)
    assert np.linalg.norm(np.asarray(back) - points, axis=-1)[keep].max() < 1e-4


def test_model_to_image_matches_preprocess_crop_and_resize():
    for height in (360, 361, 480):
        frame = jnp.zeros((height, 8, 3))
        assert geometry.crop_top(height) == height - preprocess.crop_bottom(frame).shape[0]
    size, (height, width) = 32, (360, 480)
    # A frame whose channels hold each pixel's own (u, v); the linear resize of a linear ramp
    # is that ramp sampled where the model pixel centres fall in the image.
    v, u = np.mgrid[0:height, 0:width].astype(np.float32)
    frame = jnp.asarray(np.stack([u, v, np.zeros_like(u)], -1))
    resized = np.asarray(preprocess.resize(preprocess.crop_bottom(frame), size))
    rows, cols = np.mgrid[0:size, 0:size]
    mapped = np.asarray(geometry.model_to_image(np.stack([cols, rows], -1), size, (height, width)))
    interior = (slice(2, -2), slice(2, -2))  # the antialias filter is cut at the borders
    np.testing.assert_allclose(mapped[interior], resized[interior][..., :2], atol=1e-2)
    edges = np.array([[-0.5, -0.5], [size - 0.5, size - 0.5]])
    np.testing.assert_allclose(geometry.model_to_image(edges, size, (height, width)),
                               [[-0.5, geometry.crop_top(height) - 0.5],
                                [width - 0.5, height - 0.5]], atol=1e-4)
    random_uv = np.random.default_rng(4).uniform(-10, 40, (50, 2))
    np.testing.assert_allclose(geometry.image_to_model(
        geometry.model_to_image(random_uv, size, (height, width)), size, (height, width)),
        random_uv, atol=1e-4)


# --------------------------------------------------------------------------- validity

def test_rays_at_or_above_the_horizon_are_dropped():
    config = CameraConfig(max_range_m=1e6)
    horizon_v = config.cy - config.fy * np.tan(np.deg2rad(config.pitch_deg))
    rows = horizon_v + np.array([-200.0, -20.0, -1.0, 0.0, 1.0, 20.0])
    uv = np.stack([np.full(6, 100.0), rows], -1)
    points, ok = geometry.pixels_to_ground(uv, config)
    np.testing.assert_array_equal(ok, [False, False, False, False, True, True])
    np.testing.assert_array_equal(np.asarray(points)[:4], 0.0)
    # the default range limit drops the far ones just below the horizon as well
    _, ok_default = geometry.pixels_to_ground(uv, CameraConfig())
    np.testing.assert_array_equal(ok_default, [False] * 6)
    # a camera tilted up sees no ground at all
    up = CameraConfig(pitch_deg=-40.0)
    grid = np.stack(np.meshgrid(np.arange(0, 640, 20), np.arange(0, 480, 20)), -1).reshape(-1, 2)
    assert not np.asarray(geometry.pixels_to_ground(grid, up)[1]).any()


@pytest.mark.parametrize("name", ["none", "plumb_bob", "fisheye"])
def test_random_pixels_and_mountings_never_give_nan_or_inf(name):
    base = geometry.Camera.from_config(CAMERAS[name])
    rng = np.random.default_rng(5)
    batch, n = 16, 256
    height = rng.uniform(0.05, 3.0, batch)
    angles = rng.uniform(-1.0, 1.0, (batch, 3)) * [90.0, 180.0, 180.0]  # pitch, roll, yaw
    scale = np.array(PLUMB_BOB if name == "plumb_bob" else FISHEYE if name == "fisheye" else ())
    distortion = scale * rng.uniform(-2.0, 2.0, (batch, scale.size))
    uv = rng.uniform(-2000.0, 2000.0, (batch, n, 2))
    wild = rng.integers(0, 10, (batch, n))  # some NaN, inf and huge inputs
    uv[wild == 0] = np.nan
    uv[wild == 1] = np.inf
    uv[wild == 2] *= 1e30
    mask = rng.random((batch, n)) < 0.8

    @jax.jit
    @jax.vmap
    def project_and_back(h, a, d, uv, mask):
        cam = base.replace(camera_to_base=geometry.mounting_transform(h, a[0], a[1], a[2]),
                           distortion=d)
        points, ok = geometry.pixels_to_ground(uv, cam, mask)
        return points, ok, *geometry.ground_to_pixels(points, cam)

    points, ok, uv_back, seen = map(np.asarray, project_and_back(
        height, angles, distortion.astype(np.float32), uv.astype(np.float32), mask))
    assert np.isfinite(points).all()
    assert ok.sum() > 100  # the property is exercised on real points too
    assert not ok[~mask].any() and not ok[wild < 2].any()
    np.testing.assert_array_equal(points[~ok], 0.0)
    np.testing.assert_array_equal(points[ok][:, 2], 0.0)
    assert (np.hypot(points[..., 0], points[..., 1]) <= base.max_range_m * (1 + 1e-5)).all()
    # every kept point really is what its pixel sees
    assert seen[ok].all()
    np.testing.assert_allclose(uv_back[ok], uv[ok], atol=0.05)


# --------------------------------------------------------------------------- transformations

def test_jit_equals_plain():
    config = CAMERAS["plumb_bob"]
    uv = np.random.default_rng(6).uniform([0, 150], [640, 480], (300, 2)).astype(np.float32)
    mask = np.random.default_rng(7).random(300) < 0.9
    plain = geometry.pixels_to_ground(uv, config, mask)
    static = jax.jit(geometry.pixels_to_ground, static_argnames="cam")(uv, config, mask)
    traced = to_ground(uv, geometry.Camera.from_config(config), mask)
    assert np.asarray(plain[1]).sum() > 100
    for result in (static, traced):
        np.testing.assert_array_equal(result[1], plain[1])
        np.testing.assert_allclose(result[0], plain[0], atol=1e-5)


def test_vmap_over_frames_equals_loop():
    config, size = CameraConfig.default_for(480, 360), 32
    rng = np.random.default_rng(8)
    uv_model = rng.uniform(-0.5, size - 0.5, (3, 40, 2)).astype(np.float32)
    mask = rng.random((3, 40)) < 0.7
    batched = jax.vmap(lambda uv, m: geometry.model_pixels_to_ground(uv, m, config, size))(
        uv_model, mask)
    for b in range(3):
        points, ok = geometry.model_pixels_to_ground(uv_model[b], mask[b], config, size)
        np.testing.assert_array_equal(batched[1][b], ok)
        np.testing.assert_allclose(batched[0][b], points, atol=1e-5)
    assert np.asarray(batched[1]).sum() > 40


def test_grad_of_ground_points_with_respect_to_camera_height():
    # On flat ground every point's offset from the camera's foot scales with the height.
    cam = geometry.Camera.from_config(CameraConfig(max_range_m=1e3))
    uv = np.stack(np.meshgrid(np.linspace(0, 639, 5), np.linspace(300, 479, 4)), -1).reshape(-1, 2)

    def forward_sum(height):
        transform = cam.camera_to_base.at[2, 3].set(height)
        points, ok = geometry.pixels_to_ground(uv, cam.replace(camera_to_base=transform))
        return jnp.sum(jnp.where(ok, points[:, 0], 0.0))

    grad = jax.grad(forward_sum)(0.5)
    assert np.isfinite(grad) and grad == pytest.approx(float(forward_sum(0.5)) / 0.5, rel=1e-4)


# --------------------------------------------------------------------------- CameraConfig

def test_camera_config_defaults_roundtrip_and_scaling():
    default = CameraConfig()
    assert from_dict(CameraConfig, to_dict(default)) == default
    camvid = CameraConfig.default_for(480, 360)
    assert (camvid.width, camvid.height) == (480, 360)
    assert camvid.fx / camvid.width == default.fx / default.width  # same field of view
    assert (camvid.cx, camvid.cy) == (239.5, 179.5)
    geometry.check_ground_visible(camvid)
    back = default.scaled_to(480, 360).scaled_to(640, 480)
    for field in ("fx", "fy", "cx", "cy"):
        assert getattr(back, field) == pytest.approx(getattr(default, field))
    # the same ray through the same scene point in both resolutions
    point = np.array([[2.0, 0.3, 0.0]], np.float32)
    uv_small = np.asarray(geometry.ground_to_pixels(point, default.scaled_to(320, 240))[0])
    uv_full = np.asarray(geometry.ground_to_pixels(point, default)[0])
    np.testing.assert_allclose((uv_small + 0.5) * 2 - 0.5, uv_full, atol=1e-3)


@pytest.mark.parametrize("field, value", [
    ("fx", 0.0), ("fy", -3.0), ("width", 0), ("height_m", -0.1), ("max_range_m", 0.0),
    ("pitch_deg", 95.0), ("cx", float("nan")), ("distortion_model", "kannala"),
    ("distortion", (0.1, 0.0, 0.0, 0.0, 0.0, 0.3)), ("frame_id", ""),
    ("camera_to_base", (1.0,) * 16),
])
def test_camera_config_rejects_bad_fields_by_name(field, value):
    if field == "distortion":
        kwargs = dict(distortion_model="plumb_bob", distortion=value)
    else:
        kwargs = {field: value}
    with pytest.raises(FsjaxError, match=f"'{field}'"):
        CameraConfig(**kwargs)


@pytest.mark.parametrize("model", DISTORTION_MODELS)
def test_one_distortion_table_for_config_geometry_and_undistorter(model):
    """CameraConfig, geometry.Camera and the OpenCV Undistorter take the same models with the
    same coefficient counts (DISTORTION_TABLE)."""
    count, opencv = DISTORTION_TABLE[model]
    coefficients = tuple(0.01 * (i + 1) for i in range(count))
    camera = CameraConfig(distortion_model=model, distortion=coefficients + (0.0,))
    assert camera.coefficients == coefficients
    assert geometry.Camera.from_config(camera).distortion.shape == (count,)
    undistort = preprocess.Undistorter(np.diag([300.0, 300.0, 1.0]), camera.distortion, model)
    assert undistort.model == opencv
    np.testing.assert_allclose(undistort.D[:count], coefficients)
    assert not undistort.D[count:].any()
    one_too_many = coefficients + (0.1,)
    with pytest.raises(FsjaxError, match=f"the {model} model uses {count}"):
        CameraConfig(distortion_model=model, distortion=one_too_many)
    with pytest.raises(FsjaxError, match=f"the {model} model uses {count}"):
        preprocess.Undistorter(np.diag([300.0, 300.0, 1.0]), one_too_many, model)


def test_unknown_distortion_model_is_refused_by_config_and_undistorter_alike():
    for make in (lambda: CameraConfig(distortion_model="kannala"),
                 lambda: preprocess.Undistorter(np.diag([300.0, 300.0, 1.0]), (), "kannala")):
        with pytest.raises(FsjaxError, match=", ".join(DISTORTION_MODELS)):
            make()


def test_camera_to_base_must_keep_the_camera_above_the_ground():
    below = np.asarray(geometry.camera_to_base(CameraConfig()), np.float64).copy()
    below[2, 3] = -0.5
    with pytest.raises(FsjaxError, match="camera_to_base.*above the ground"):
        CameraConfig(camera_to_base=tuple(below.reshape(-1)))


# --------------------------------------------------------------------------- calibration files

CAMERA_INFO = """\
image_width: 640
image_height: 480
camera_name: test_camera
camera_matrix:
  rows: 3
  cols: 3
  data: [{fx}, 0.0, 322.5, 0.0, 498.0, 241.0, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.28, 0.07, 0.001, -0.0005, 0.0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
projection_matrix:
  rows: 3
  cols: 4
  data: [500.0, 0.0, 322.5, 0.0, 0.0, 498.0, 241.0, 0.0, 0.0, 0.0, 1.0, 0.0]
"""
MOUNTING = """\
mounting:
  height_m: 0.8
  pitch_deg: {pitch}
  yaw_deg: 5
  frame_id: base_footprint
"""


def write(tmp_path, text, name="camera.yaml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_load_camera_yaml(tmp_path):
    path = write(tmp_path, CAMERA_INFO.format(fx=501.5) + MOUNTING.format(pitch=25))
    camera = calibration.load_camera_yaml(path)
    assert (camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy) == \
        (640, 480, 501.5, 498.0, 322.5, 241.0)
    assert camera.distortion_model == "plumb_bob"
    assert camera.distortion == (-0.28, 0.07, 0.001, -0.0005, 0.0)
    assert (camera.height_m, camera.pitch_deg, camera.yaw_deg, camera.frame_id) == \
        (0.8, 25.0, 5.0, "base_footprint")
    assert camera.max_range_m == CameraConfig().max_range_m  # not in the file: default
    overridden = calibration.load_camera_yaml(path, pitch_deg=10.0, max_range_m=4.0)
    assert (overridden.pitch_deg, overridden.max_range_m, overridden.height_m) == (10.0, 4.0, 0.8)
    bare = calibration.load_camera_yaml(write(tmp_path, CAMERA_INFO.format(fx=500), "bare.yaml"))
    assert (bare.height_m, bare.pitch_deg) == (CameraConfig().height_m, CameraConfig().pitch_deg)


def _drop_field(text, field):
    lines, out, skipping = text.splitlines(), [], False
    for line in lines:
        if line.startswith(field + ":"):
            skipping = True
            continue
        if skipping and line.startswith(" "):
            continue
        skipping = False
        out.append(line)
    return "\n".join(out) + "\n"


@pytest.mark.parametrize("text, field", [
    (_drop_field(CAMERA_INFO, "image_width").format(fx=500), "image_width"),
    (_drop_field(CAMERA_INFO, "camera_matrix").format(fx=500), "camera_matrix"),
    (_drop_field(CAMERA_INFO, "distortion_model").format(fx=500), "distortion_model"),
    (_drop_field(CAMERA_INFO, "distortion_coefficients").format(fx=500),
     "distortion_coefficients"),
    (CAMERA_INFO.format(fx=0.0), "camera_matrix.data[0]"),
    (CAMERA_INFO.format(fx=-500.0), "fx"),
    (CAMERA_INFO.format(fx='"wide"'), "camera_matrix.data[0]"),
    (CAMERA_INFO.format(fx=500).replace("image_height: 480", "image_height: -1"), "image_height"),
    (CAMERA_INFO.format(fx=500) + MOUNTING.format(pitch=-60), "pitch_deg"),
    (CAMERA_INFO.format(fx=500) + MOUNTING.format(pitch='"down"'), "pitch_deg"),
    (CAMERA_INFO.format(fx=500) + "mounting:\n  height_m: -1\n", "height_m"),
    (CAMERA_INFO.format(fx=500) + "mounting:\n  hieght_m: 1\n", "mounting.hieght_m"),
    ("image_width: [640\n", "YAML"),
    ("- just\n- a list\n", "mapping"),
])
def test_load_camera_yaml_errors_name_the_file_and_field(tmp_path, text, field):
    path = write(tmp_path, text)
    with pytest.raises(FsjaxError) as error:
        calibration.load_camera_yaml(path)
    message = str(error.value)
    assert str(path) in message and field in message and "\n" not in message


def test_load_camera_yaml_missing_file(tmp_path):
    with pytest.raises(FsjaxError, match="nothere.yaml"):
        calibration.load_camera_yaml(tmp_path / "nothere.yaml")


def test_load_camera_yaml_warns_when_all_ground_is_out_of_range(tmp_path):
    path = write(tmp_path, CAMERA_INFO.format(fx=500) + "mounting:\n  max_range_m: 0.2\n")
    with pytest.warns(UserWarning, match="max_range_m"):
        calibration.load_camera_yaml(path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        calibration.load_camera_yaml(path, max_range_m=5.0)
