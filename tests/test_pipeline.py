"""The jitted frame -> freespace -> border -> 3D pipeline: batch = per-frame loop, no NaN/inf,
points land back on their border pixels, intensity is the frame's blur factor."""

import cv2
import jax
import numpy as np
import pytest

from fsjax import geometry, model, pipeline
from fsjax.config import CameraConfig, ModelConfig
from fsjax.errors import FsjaxError

SIZE, HEIGHT, WIDTH, POINTS = 32, 48, 64, 24
MODEL = ModelConfig(size=SIZE)
# The default camera (0.5 m high, 20 deg down), with a short range so far points are dropped.
CAMERA = CameraConfig.default_for(WIDTH, HEIGHT, max_range_m=1.5)
TEXTURE_TOP = {1: 20, 2: 38}  # frame -> first image row of its untextured floor


def wired_variables(config: ModelConfig = MODEL) -> dict:
    """A FreespaceNet hand-wired (no training, no init compile) to call flat regions free.

    Every weight is 0 but one path: |Laplacian| (aux channel 2, -1 where flat) summed over
    aux_conv's 3x3 window, + 6, ReLU -> 0 on flat ground, > 0 on texture; passed through
    aux_project and the decoder's centre tap to the obstacle logit; the free logit is 0.5.
    Upsampling kernels are bilinear. Zero-padded frame edges stay free (6 taps: -6 + 6 = 0).
    """
    shapes = model.abstract_variables(config)
    variables = jax.tree_util.tree_map_with_path(
        lambda path, s: (np.ones if path[-1].key in ("scale", "var") else np.zeros)(
            s.shape, np.float32), shapes)
    p = variables["params"]
    p["aux_conv"]["kernel"][:, :, 2, 0] = 1.0
    p["aux_conv"]["bias"][0] = 6.0
    p["aux_project"]["kernel"][0, 0, 0, 0] = 1.0
    upsampled = p["upsample_features"]["kernel"].shape[-1]  # the aux features follow these
    p["decoder_conv"]["kernel"][1, 1, upsampled, 0] = 1.0
    p["classifier"]["kernel"][0, 0, 0, 0] = 1.0
    p["classifier"]["bias"][1] = 0.5
    for name in ("upsample_features", "upsample_logits"):
        p[name]["kernel"] = model.bilinear_kernel(*p[name]["kernel"].shape[1:])
    return variables


def sample_frames():
    """(5, 48, 64, 3) uint8 grey floors: all flat; textured above row 20 (far) / 38 (near);
    a textured left strip; pure noise."""
    rng = np.random.default_rng(1)
    frames = np.full((5, HEIGHT, WIDTH, 3), 120, np.uint8)
    for i, top in TEXTURE_TOP.items():
        frames[i, :top] = rng.integers(0, 256, (top, WIDTH, 3))
    frames[3, :, :20] = rng.integers(0, 256, (HEIGHT, 20, 3))
    frames[4] = rng.integers(0, 256, (HEIGHT, WIDTH, 3))
    return frames


@pytest.fixture(scope="module")
def run():
    """Compiled batch pipeline, the wired variables, the frames and the (numpy) output."""
    fn = pipeline.make_pipeline(MODEL, CAMERA, "polar", POINTS)
    variables, frames = wired_variables(), sample_frames()
    out = jax.tree_util.tree_map(np.asarray, fn(variables, frames))
    return fn, variables, frames, out


def test_shapes_and_dtypes(run):
    _, _, frames, out = run
    b = len(frames)
    expected = {"free": ((b, SIZE, SIZE), bool), "uv": ((b, POINTS, 2), np.float32),
                "border_valid": ((b, POINTS), bool), "hit": ((b, POINTS), bool),
                "points": ((b, POINTS, 3), np.float32), "point_valid": ((b, POINTS), bool),
                "intensity": ((b, POINTS), np.float32), "blur": ((b,), np.float32)}
    for name, (shape, dtype) in expected.items():
        value = getattr(out, name)
        assert value.shape == shape and value.dtype == dtype, name
    assert out.point_valid.sum() >= 20  # enough points for the checks below


def test_flat_floor_is_free_and_the_border_is_where_texture_starts(run):
    _, _, _, out = run
    assert out.free[0].mean() > 0.95 and out.free[4].mean() < 0.05
    for i, top in TEXTURE_TOP.items():
        model_row = top - geometry.crop_top(HEIGHT)  # same scale: 32 rows -> 32
        assert out.free[i][model_row + 2:, :24].all() and not out.free[i][:model_row - 2].any()
    # Rays pointing up (40..140 deg) end on the near wall's first rows.
    angles = np.degrees(np.linspace(0, np.pi, POINTS))
    up = (angles > 40) & (angles < 140)
    rows = out.uv[2][up & out.hit[2], 1]
    assert len(rows) == up.sum() and np.all(np.abs(rows - (38 - 16)) <= 3), rows
    # The flat floor gives no returns (but where the zero-padded corner looks textured).
    assert out.border_valid[0].sum() <= 4


def test_batch_equals_per_frame_loop(run):
    fn, variables, frames, out = run
    single = jax.jit(pipeline.make_frame_fn(MODEL, CAMERA, "polar", POINTS))
    for i, frame in enumerate(frames):
        one = single(variables, frame)
        for name in ("free", "uv", "border_valid", "hit", "point_valid"):
            np.testing.assert_array_equal(np.asarray(getattr(one, name)), getattr(out, name)[i],
                                          err_msg=f"{name}, frame {i}")
        for name in ("points", "intensity", "blur"):
            np.testing.assert_allclose(np.asarray(getattr(one, name)), getattr(out, name)[i],
                                       rtol=1e-5, atol=1e-5, err_msg=f"{name}, frame {i}")


def test_no_nan_or_inf_and_zeros_where_invalid(run):
    _, _, _, out = run
    # The far wall (frame 1) is beyond the 1.5 m range: border points, but no 3D points.
    far = out.border_valid[1] & ~out.point_valid[1]
    assert far[8:16].all()  # the rays near straight ahead
    for name in ("uv", "points", "intensity", "blur"):
        assert np.all(np.isfinite(getattr(out, name))), name
    assert np.all(out.points[~out.point_valid] == 0)
    assert np.all(out.intensity[~out.point_valid] == 0)
    assert np.all(out.point_valid <= out.border_valid)  # a point needs a border point


def test_points_project_back_to_their_border_pixels(run):
    _, _, _, out = run
    valid = out.point_valid
    pixels, in_front = geometry.ground_to_pixels(out.points[valid], CAMERA)
    expected = geometry.model_to_image(out.uv[valid], SIZE, (HEIGHT, WIDTH))
    assert np.all(np.asarray(in_front))
    np.testing.assert_allclose(np.asarray(pixels), np.asarray(expected), atol=0.02)
    assert np.all(out.points[valid][:, 2] == 0)  # on the ground
    # Forward of the camera, within its range.
    assert np.all(out.points[valid][:, 0] > 0)
    # Independent pinhole check: a camera with pitch only maps each image row to a line of
    # constant forward distance, x = h / tan(pitch + atan((v - cy) / fy)).
    v_image = np.asarray(expected)[:, 1]
    x = CAMERA.height_m / np.tan(np.radians(CAMERA.pitch_deg)
                                 + np.arctan((v_image - CAMERA.cy) / CAMERA.fy))
    np.testing.assert_allclose(out.points[valid][:, 0], x, rtol=1e-4)
    assert np.all(np.hypot(out.points[valid][:, 0], out.points[valid][:, 1]) <= CAMERA.max_range_m)


def test_intensity_is_the_frames_blur_factor(run):
    _, _, frames, out = run
    for i, frame in enumerate(frames):
        grey = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY).astype(np.float64)
        blur = np.abs(cv2.Laplacian(grey, cv2.CV_64F, ksize=1)).var()  # reflect-101 borders
        assert out.blur[i] == pytest.approx(blur, rel=1e-4, abs=1e-3)
        np.testing.assert_allclose(out.intensity[i][out.point_valid[i]], out.blur[i], rtol=1e-6)
    assert out.blur[0] == 0 and out.blur[4] > 1000  # flat vs noise


def test_camera_of_another_size_is_refused(run):
    _, variables, frames, _ = run
    fn = pipeline.make_pipeline(MODEL, CameraConfig.default_for(640, 480), n_points=8)
    with pytest.raises(FsjaxError, match="frames are 64x48 .* 640x480.*scaled_to"):
        fn(variables, frames)


def test_bad_options_are_refused():
    with pytest.raises(FsjaxError, match="border method"):
        pipeline.make_pipeline(MODEL, CAMERA, "diagonal")
    with pytest.raises(FsjaxError, match="field 'n_points' \\(border points per frame\\) must be an integer >= 2"):
        pipeline.make_pipeline(MODEL, CAMERA, "polar", 1)
    with pytest.raises(FsjaxError, match="blur_scale"):
        pipeline.make_pipeline(MODEL, CAMERA, blur_scale=-1.0)


def test_undistorter_keeps_the_camera_matrix():
    assert pipeline.undistorter_for(CAMERA) is None
    lens = CameraConfig(distortion_model="plumb_bob", distortion=(-0.2, 0.05))
    undistort = pipeline.undistorter_for(lens)
    np.testing.assert_allclose(undistort.camera_matrix, [[lens.fx, 0, lens.cx],
                                                         [0, lens.fy, lens.cy], [0, 0, 1]])
    np.testing.assert_allclose(undistort.D, [-0.2, 0.05, 0, 0, 0])
    # The principal point is fixed by undistortion, so it keeps its pixel.
    frame = np.zeros((lens.height, lens.width, 3), np.uint8)
    frame[239:242, 318:322] = 255
    assert undistort(frame)[240, 320, 0] == 255


def test_the_network_sees_the_whole_batch(monkeypatch):
    """The pipeline runs the network on the batch (not under vmap, which would show it batch 1),
    so its kernel choices are those of `fsjax bench` at the same batch size."""
    from fsjax import model as model_lib
    seen = []

    def recording(fn):
        def wrapped(x, *args, **kwargs):
            seen.append(x.shape[0])
            return fn(x, *args, **kwargs)
        return wrapped

    variables = jax.eval_shape(lambda: model_lib.init_variables(MODEL, jax.random.PRNGKey(0)))
    kernels = model_lib.Kernels(*map(recording, model_lib.FAST_KERNELS))
    monkeypatch.setattr(model_lib, "select_kernels", lambda choice=None: kernels)
    frames = jax.ShapeDtypeStruct((8, CAMERA.height, CAMERA.width, 3), np.uint8)
    jax.eval_shape(pipeline.make_pipeline(MODEL, CAMERA, "polar", POINTS), variables, frames)
    assert seen and set(seen) == {8}, set(seen)
