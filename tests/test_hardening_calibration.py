"""Bad calibrations: one clear error naming the file and field (through ``fsjax infer`` too:
exit status 2, one line), a warning where the camera works but sees nothing in range, and
never a NaN or infinite ground point, whatever the mounting and the freespace map."""

import warnings

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsjax import border, geometry, model, pointcloud
from fsjax import calibration as calibration_lib
from fsjax.cli import main
from fsjax.config import CameraConfig, ModelConfig
from fsjax.errors import FsjaxError
from helpers import write_checkpoint

K = "[500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0]"
FIELDS = {
    "image_width": "image_width: 640",
    "image_height": "image_height: 480",
    "camera_matrix": f"camera_matrix:\n  rows: 3\n  cols: 3\n  data: {K}",
    "distortion_model": "distortion_model: plumb_bob",
    "distortion_coefficients": "distortion_coefficients:\n  rows: 1\n  cols: 5\n"
                               "  data: [-0.2, 0.05, 0.0, 0.0, 0.0]",
}


def calibration(tmp_path, drop=(), k=K, mounting="", name="camera.yaml"):
    text = "\n".join(v for f, v in FIELDS.items() if f not in drop).replace(K, k)
    path = tmp_path / name
    path.write_text(text + "\n" + (f"mounting:\n{mounting}" if mounting else ""))
    return path


def load_error(path, **overrides) -> str:
    with pytest.raises(FsjaxError) as error:
        calibration_lib.load_camera_yaml(path, **overrides)
    message = str(error.value)
    assert message.startswith(f"{path}: ") and "\n" not in message
    return message


@pytest.mark.parametrize("field", list(FIELDS))
def test_each_missing_field_is_named(tmp_path, field):
    assert f"missing field '{field}'" in load_error(calibration(tmp_path, drop=[field]))


@pytest.mark.parametrize("index, value", [(0, 0.0), (0, -500.0), (4, 0.0), (4, -1e-3)])
def test_non_positive_focal_length(tmp_path, index, value):
    values = [500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0]
    values[index] = value
    message = load_error(calibration(tmp_path, k=str(values)))
    name = "fx" if index == 0 else "fy"
    assert f"'camera_matrix.data[{index}]' ({name}, the focal length) must be positive" in message


@pytest.mark.parametrize("fx", [float("nan"), float("inf")])
def test_non_finite_focal_length(tmp_path, fx):
    values = f"[{fx}, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0]".replace("nan", ".nan")
    message = load_error(calibration(tmp_path, k=values.replace("inf", ".inf")))
    assert "'camera_matrix.data[0]' must be a finite number" in message


@pytest.mark.parametrize("field, value", [("fx", 0.0), ("fy", -2.0), ("fx", float("nan"))])
def test_camera_config_rejects_bad_focal_length(field, value):
    with pytest.raises(FsjaxError, match=f"camera config: field '{field}'"):
        CameraConfig(**{field: value})


def looking_up_transform():
    """camera_to_base of a camera 0.5 m up, pitched 30 degrees up."""
    return ", ".join(f"{x:.6f}" for x in
                     np.asarray(geometry.mounting_transform(0.5, -30.0), np.float64).reshape(-1))


@pytest.mark.parametrize("mounting, fields", [
    ("  pitch_deg: -40\n", "pitch_deg"),
    ("  pitch_deg: -35\n  roll_deg: 10\n", "pitch_deg"),
    (f"  camera_to_base: [{looking_up_transform()}]\n", "camera_to_base"),
])
def test_a_mounting_that_sees_no_ground_is_an_error(tmp_path, mounting, fields):
    message = load_error(calibration(tmp_path, mounting=mounting))
    assert "no ground is visible" in message and fields in message


def test_a_mounting_override_that_sees_no_ground_is_an_error(tmp_path):
    path = calibration(tmp_path, mounting="  pitch_deg: 20\n")
    calibration_lib.load_camera_yaml(path)
    assert "no ground is visible" in load_error(path, pitch_deg=-40.0)


def test_ground_beyond_max_range_warns_and_emits_no_point(tmp_path):
    path = calibration(tmp_path, mounting="  height_m: 2.0\n  pitch_deg: 5\n  max_range_m: 1.0\n")
    with pytest.warns(UserWarning, match="beyond field 'max_range_m'"):
        camera = calibration_lib.load_camera_yaml(path)
    uv = np.stack(np.meshgrid(np.arange(0, 640, 8.0), np.arange(0, 480, 8.0)), -1).reshape(-1, 2)
    points, valid = geometry.pixels_to_ground(uv, camera)
    assert not np.asarray(valid).any() and np.all(np.asarray(points) == 0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        calibration_lib.load_camera_yaml(path, max_range_m=20.0)


def random_maps(seed, count, size):
    """``(count, size, size)`` bool freespace maps: blobs, empty, full, stripes, noise."""
    rng = np.random.default_rng(seed)
    maps = np.zeros((count, size, size), bool)
    yy, xx = np.mgrid[:size, :size]
    for i in range(count):
        kind = i % 5
        if kind == 0:
            cy, cx, r = rng.uniform(0, size, 3)
            maps[i] = (yy - cy) ** 2 + (xx - cx) ** 2 < (r + 2) ** 2
        elif kind == 1:
            maps[i] = False
        elif kind == 2:
            maps[i] = True
        elif kind == 3:
            maps[i] = (xx // 3) % 2 == 0
        else:
            maps[i] = rng.random((size, size)) < 0.5
    return maps


@pytest.mark.parametrize("method", ["polar", "vertical", "contour"])
def test_no_nan_or_infinite_point_from_any_map_and_mounting(method, tmp_path):
    """Border points of odd maps, projected from mountings near and past the horizon and with
    strong distortion: every point is finite, invalid ones are 0 and are never written."""
    size, n = 32, 48
    maps = random_maps(1, 10, size)
    found = border.border_points(jnp.asarray(maps), method, n)
    rng = np.random.default_rng(2)
    base = CameraConfig(distortion_model="plumb_bob", distortion=(-0.45, 0.3, 0.002, -0.001, -0.1))
    cams = [base.scaled_to(640, 480)]
    for pitch in (-60.0, -5.0, 0.0, 0.01, 1.0, 45.0, 89.0):
        cams.append(CameraConfig(pitch_deg=pitch, roll_deg=float(rng.uniform(-30, 30)),
                                 height_m=float(rng.uniform(0.05, 2.0)), max_range_m=1e4))
    cams.append(CameraConfig(fx=80.0, fy=80.0, distortion_model="equidistant",
                             distortion=(0.3, -0.2, 0.1, -0.05), pitch_deg=10.0))
    total_valid = 0
    for cam in cams:
        for distorted in (False, True):
            points, valid = geometry.model_pixels_to_ground(found.uv, found.valid, cam, size,
                                                            distorted=distorted)
            points, valid = np.asarray(points), np.asarray(valid)
            assert np.isfinite(points).all(), (cam, distorted)
            assert not valid[~np.asarray(found.valid)].any()
            np.testing.assert_array_equal(points[~valid], 0.0)
            np.testing.assert_array_equal(points[valid][:, 2], 0.0)
            total_valid += int(valid.sum())
            written = pointcloud.write_pcd(tmp_path / "cloud.pcd", points.reshape(-1, 3), 1.0,
                                           valid.reshape(-1))
            back, _ = pointcloud.read_pcd(tmp_path / "cloud.pcd")
            assert written == valid.sum() and np.isfinite(back).all()
    assert total_valid > 100  # real points were projected, not only rejected ones


# --------------------------------------------------------------------------- through the CLI

@pytest.fixture(scope="module")
def infer_setup(tmp_path_factory):
    """A checkpoint of zero weights (loadable; no training needed) and one 64x48 frame."""
    root = tmp_path_factory.mktemp("infer")
    config = ModelConfig(size=32)
    shapes = model.abstract_variables(config)
    variables = jax.tree_util.tree_map(lambda s: np.zeros(s.shape, s.dtype), dict(shapes))
    write_checkpoint(root / "run", config, variables)
    assert cv2.imwrite(str(root / "frame.png"), np.full((48, 64, 3), 90, np.uint8))
    return root


def infer(capsys, setup, *flags):
    rc = main(["infer", "--checkpoint", str(setup / "run"), "--input", str(setup / "frame.png"),
               "--out", str(setup / "out"), *flags])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return rc, [line for line in err.splitlines() if line.startswith("fsjax: error:")], err


@pytest.mark.parametrize("make, flags, words", [
    (lambda p: calibration(p, drop=["camera_matrix"]), (), "missing field 'camera_matrix'"),
    (lambda p: calibration(p, drop=["image_height"]), (), "missing field 'image_height'"),
    (lambda p: calibration(p, k="[0.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0]"), (),
     "(fx, the focal length) must be positive"),
    (lambda p: calibration(p, mounting="  pitch_deg: -40\n"), (), "no ground is visible"),
    (lambda p: calibration(p), ("--pitch-deg", "-40"), "no ground is visible"),
    (lambda p: calibration(p), ("--height-m", "-1"), "field 'height_m'"),
    (lambda p: calibration(p), ("--max-range-m", "nan"), "field 'max_range_m'"),
])
def test_infer_with_a_bad_calibration(infer_setup, tmp_path, capsys, make, flags, words):
    path = make(tmp_path)
    rc, errors, _ = infer(capsys, infer_setup, "--camera", str(path), *flags)
    assert rc == 2 and len(errors) == 1, errors
    assert errors[0].startswith(f"fsjax: error: {path}: ") and words in errors[0]


def test_infer_default_camera_that_sees_no_ground(infer_setup, capsys):
    rc, errors, _ = infer(capsys, infer_setup, "--pitch-deg", "-45")
    assert rc == 2 and len(errors) == 1
    assert errors[0].startswith("fsjax: error: mounting flags: no ground is visible")


def test_infer_with_a_missing_calibration_file(infer_setup, tmp_path, capsys):
    rc, errors, _ = infer(capsys, infer_setup, "--camera", str(tmp_path / "none.yaml"))
    assert rc == 2 and errors == [f"fsjax: error: {tmp_path / 'none.yaml'}: cannot read camera "
                                  f"calibration (No such file or directory)"]
