"""Pinhole camera geometry: model-frame pixels -> image pixels -> rays -> points on the ground.

Conventions:
- Pixels are ``(..., 2)`` float ``(u, v)`` = (column, row); the centre of the top-left pixel is
  (0, 0) (OpenCV), so a W-wide image spans u in [-0.5, W - 0.5].
- Camera optical frame: x right, y down, z forward. Base frame (REP 103): x forward, y left,
  z up, metres; the ground is the plane z = 0.
- Mounting: the camera sits at (x_m, y_m, height_m) and is turned by yaw (about z), then pitch
  (about the new y; positive looks down), then roll (about the viewing direction), the ROS
  roll-pitch-yaw convention; or a full ``camera_to_base`` transform replaces all that.

Every function of arrays is pure and composes under ``jit``/``vmap``/``grad``. It takes the
camera either as a :class:`~fsjax.config.CameraConfig` (then static under ``jit``:
``static_argnames="cam"``) or as a :class:`Camera`, the same camera as a pytree of arrays that
can be a traced argument, batched with ``vmap`` or differentiated. Outputs have fixed size and
come with a validity mask; invalid entries are 0, never NaN or inf.

Host-side edge: :func:`check_ground_visible`. Reading a calibration (camera_info YAML, mounting)
is :mod:`fsjax.calibration`'s job.
"""

from __future__ import annotations

import warnings
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from fsjax.config import CameraConfig
from fsjax.errors import FsjaxError
from fsjax.preprocess import DEFAULT_KEEP, crop_top

# Columns: the optical frame's x (right), y (down), z (forward) axes in the body frame
# (x forward, y left, z up) of a level camera looking forward.
_OPTICAL_TO_BODY = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], np.float32)

_NEWTON_STEPS = 20        # fixed count so the inverse jits; converges in ~5 for real lenses
_RESIDUAL_TOL_PX = 1e-2   # an undistorted point is kept only if it re-distorts this close
_HORIZON_EPS = 1e-6       # rays whose downward slope (dz / |d|) is smaller are "at the horizon"
_MAX_NORMALIZED = 100.0   # clamp for Newton iterates (89.4 deg off axis) so nothing overflows
_MAX_THETA = np.pi        # fisheye: angle between ray and optical axis, radians


@struct.dataclass
class Camera:
    """A calibrated, mounted camera as arrays: a pytree that can be traced, vmapped, differentiated.

    Attributes:
      fx, fy, cx, cy: ``()`` float32, camera matrix in pixels.
      distortion: ``(D,)`` float32 coefficients in OpenCV order, D fixed by the model
        (fsjax.config.DISTORTION_TABLE).
      camera_to_base: ``(4, 4)`` float32, takes optical-frame points to base-frame points.
      max_range_m: ``()`` float32.
      distortion_model: static, one of fsjax.config.DISTORTION_MODELS.
      width, height: static, size of the calibrated image in pixels.
    """

    fx: jax.Array
    fy: jax.Array
    cx: jax.Array
    cy: jax.Array
    distortion: jax.Array
    camera_to_base: jax.Array
    max_range_m: jax.Array
    distortion_model: str = struct.field(pytree_node=False)
    width: int = struct.field(pytree_node=False)
    height: int = struct.field(pytree_node=False)

    @classmethod
    def from_config(cls, config: CameraConfig) -> "Camera":
        """The arrays of a :class:`~fsjax.config.CameraConfig` (coefficients padded with 0)."""
        coefficients = config.coefficients
        f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        return cls(fx=f32(config.fx), fy=f32(config.fy), cx=f32(config.cx), cy=f32(config.cy),
                   distortion=jnp.asarray(coefficients, jnp.float32).reshape(len(coefficients)),
                   camera_to_base=camera_to_base(config), max_range_m=f32(config.max_range_m),
                   distortion_model=config.distortion_model, width=config.width,
                   height=config.height)


def _as_camera(cam: CameraConfig | Camera) -> Camera:
    return Camera.from_config(cam) if isinstance(cam, CameraConfig) else cam


# --------------------------------------------------------------------------- mounting

def _rotation_x(a):
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rotation_y(a):
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rotation_z(a):
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def mounting_transform(height_m, pitch_deg, roll_deg=0.0, yaw_deg=0.0, x_m=0.0, y_m=0.0):
    """Camera-optical-frame -> base-frame transform of a camera mounted at (x_m, y_m, height_m).

    Args: scalars (or ``()`` arrays, so the mounting can be traced or differentiated); angles
    in degrees, pitch positive looking down, roll positive lifting the camera's left side, yaw
    positive turning left (R = Rz(yaw) Ry(pitch) Rx(roll) on the level forward camera).

    Returns:
      ``(4, 4)`` float32 ``T`` with ``p_base = T[:3, :3] @ p_optical + T[:3, 3]``.
    """
    pitch, roll, yaw = (jnp.deg2rad(jnp.asarray(a, jnp.float32))
                        for a in (pitch_deg, roll_deg, yaw_deg))
    rotation = _rotation_z(yaw) @ _rotation_y(pitch) @ _rotation_x(roll) @ _OPTICAL_TO_BODY
    translation = jnp.stack([jnp.asarray(v, jnp.float32) for v in (x_m, y_m, height_m)])
    top = jnp.concatenate([rotation, translation[:, None]], axis=1)
    return jnp.concatenate([top, jnp.array([[0.0, 0.0, 0.0, 1.0]], jnp.float32)], axis=0)


def camera_to_base(cam: CameraConfig | Camera) -> jax.Array:
    """``(4, 4)`` float32 transform taking camera optical-frame points to base-frame points:
    the config's ``camera_to_base`` when given, else :func:`mounting_transform` of its mounting."""
    if isinstance(cam, Camera):
        return cam.camera_to_base
    if cam.camera_to_base:
        return jnp.asarray(cam.camera_to_base, jnp.float32).reshape(4, 4)
    return mounting_transform(cam.height_m, cam.pitch_deg, cam.roll_deg, cam.yaw_deg,
                              cam.x_m, cam.y_m)


# --------------------------------------------------------------------------- model frame

def model_to_image(uv_model: jax.Array, size: int, image_hw: tuple[int, int],
                   keep: float = DEFAULT_KEEP) -> jax.Array:
    """Model-frame pixels back through the resize and the bottom crop to original-image pixels.

    The model sees the bottom rows of the image (from row ``top = crop_top(H, keep)``, ``Hc =
    H - top`` rows) resized to ``size x size`` with half-pixel centres (as jax.image.resize and
    cv2.resize), so ``u_img = (u + 0.5) * W / size - 0.5`` and
    ``v_img = (v + 0.5) * Hc / size - 0.5 + top``.

    Args:
      uv_model: ``(..., 2)`` (u, v) in the model frame, any real or integer dtype.
      size: static model input size S.
      image_hw: static (H, W) of the original image.
      keep: static fraction of rows the crop kept (the paper: 2/3).

    Returns:
      ``(..., 2)`` float32 (u, v) in the original image.
    """
    height, width = image_hw
    top = crop_top(height, keep)
    scale = jnp.array([width / size, (height - top) / size], jnp.float32)
    offset = jnp.array([-0.5, top - 0.5], jnp.float32)
    return (jnp.asarray(uv_model, jnp.float32) + 0.5) * scale + offset


def image_to_model(uv_image: jax.Array, size: int, image_hw: tuple[int, int],
                   keep: float = DEFAULT_KEEP) -> jax.Array:
    """Inverse of :func:`model_to_image`: ``(..., 2)`` image pixels -> ``(..., 2)`` float32
    model-frame pixels (outside [-0.5, size - 0.5] when the point is outside the crop)."""
    height, width = image_hw
    top = crop_top(height, keep)
    scale = jnp.array([size / width, size / (height - top)], jnp.float32)
    offset = jnp.array([-0.5, top - 0.5], jnp.float32)
    return (jnp.asarray(uv_image, jnp.float32) - offset) * scale - 0.5


def inside_image(uv: jax.Array, width: int, height: int) -> jax.Array:
    """``(..., 2)`` pixels -> ``(...,)`` bool, True where the point lies on the image."""
    u, v = uv[..., 0], uv[..., 1]
    return (u >= -0.5) & (u <= width - 0.5) & (v >= -0.5) & (v <= height - 0.5)


# --------------------------------------------------------------------------- distortion

def _radial_tangential(xy: jax.Array, k: jax.Array, rational: bool) -> jax.Array:
    """OpenCV plumb_bob / rational_polynomial on ``(..., 2)`` normalised coordinates."""
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k[0] + r2 * (k[1] + r2 * k[4]))
    if rational:
        denominator = 1.0 + r2 * (k[5] + r2 * (k[6] + r2 * k[7]))
        radial = radial / jnp.where(jnp.abs(denominator) > 1e-12, denominator, 1e-12)
    p1, p2 = k[2], k[3]
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return jnp.stack([xd, yd], axis=-1)


def _fisheye_theta_d(theta: jax.Array, k: jax.Array) -> jax.Array:
    t2 = theta * theta
    return theta * (1.0 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))


def _undistort_radial_tangential(xy_d, k, rational, tol):
    """Newton's method on distort(xy) = xy_d: ``(..., 2)`` -> (``(..., 2)``, ``(...,)`` ok)."""
    distort = lambda p: _radial_tangential(p, k, rational)  # noqa: E731
    jacobian = jnp.vectorize(jax.jacfwd(distort), signature="(2)->(2,2)")

    def step(_, xy):
        residual = distort(xy) - xy_d
        j = jacobian(xy)
        a, b, c, d = j[..., 0, 0], j[..., 0, 1], j[..., 1, 0], j[..., 1, 1]
        det = a * d - b * c
        det = jnp.where(jnp.abs(det) > 1e-12, det, 1e-12)
        delta = jnp.stack([d * residual[..., 0] - b * residual[..., 1],
                           a * residual[..., 1] - c * residual[..., 0]], axis=-1) / det[..., None]
        return jnp.clip(xy - delta, -_MAX_NORMALIZED, _MAX_NORMALIZED)

    xy = jax.lax.fori_loop(0, _NEWTON_STEPS, step, xy_d)
    j = jacobian(xy)
    # det > 0: the lens map is locally orientation-preserving there, i.e. we are not past the
    # fold where strong barrel distortion turns back on itself.
    det = j[..., 0, 0] * j[..., 1, 1] - j[..., 0, 1] * j[..., 1, 0]
    error = jnp.max(jnp.abs(distort(xy) - xy_d), axis=-1)
    return xy, (error < tol) & (det > 0)


def _undistort_fisheye(xy_d, k, tol):
    """Newton on theta_d(theta) = |xy_d|: ``(..., 2)`` -> (unit rays ``(..., 3)``, ok)."""
    theta_d = jnp.sqrt(jnp.sum(xy_d * xy_d, axis=-1))

    def step(_, theta):
        t2 = theta * theta
        slope = 1.0 + t2 * (3 * k[0] + t2 * (5 * k[1] + t2 * (7 * k[2] + t2 * 9 * k[3])))
        slope = jnp.where(jnp.abs(slope) > 1e-12, slope, 1e-12)
        return jnp.clip(theta - (_fisheye_theta_d(theta, k) - theta_d) / slope, 0.0, _MAX_THETA)

    theta = jax.lax.fori_loop(0, _NEWTON_STEPS, step, jnp.clip(theta_d, 0.0, _MAX_THETA))
    t2 = theta * theta
    slope = 1.0 + t2 * (3 * k[0] + t2 * (5 * k[1] + t2 * (7 * k[2] + t2 * 9 * k[3])))
    ok = (jnp.abs(_fisheye_theta_d(theta, k) - theta_d) < tol) & (slope > 0) & (theta < _MAX_THETA)
    direction = xy_d / jnp.where(theta_d > 1e-12, theta_d, 1.0)[..., None]
    rays = jnp.concatenate([direction * jnp.sin(theta)[..., None],
                            jnp.cos(theta)[..., None]], axis=-1)
    return rays, ok


def _normalized(uv, cam: Camera):
    return jnp.stack([(uv[..., 0] - cam.cx) / cam.fx, (uv[..., 1] - cam.cy) / cam.fy], axis=-1)


def _pixels(xy, cam: Camera):
    return jnp.stack([xy[..., 0] * cam.fx + cam.cx, xy[..., 1] * cam.fy + cam.cy], axis=-1)


def _pixel_rays(uv, cam: Camera, distorted: bool):
    """``(..., 2)`` pixels -> (optical-frame rays ``(..., 3)`` float32, ``(...,)`` ok)."""
    xy_d = _normalized(uv, cam)
    ones = jnp.ones(xy_d.shape[:-1] + (1,), jnp.float32)
    if not distorted or cam.distortion_model == "none":
        return jnp.concatenate([xy_d, ones], axis=-1), jnp.ones(xy_d.shape[:-1], bool)
    tol = _RESIDUAL_TOL_PX / jnp.maximum(cam.fx, cam.fy)
    if cam.distortion_model == "equidistant":
        return _undistort_fisheye(xy_d, cam.distortion, tol)
    rational = cam.distortion_model == "rational_polynomial"
    xy, ok = _undistort_radial_tangential(xy_d, cam.distortion, rational, tol)
    return jnp.concatenate([xy, ones], axis=-1), ok


def _project_rays(rays, cam: Camera):
    """Optical-frame points ``(..., 3)`` -> (distorted pixels ``(..., 2)``, ``(...,)`` ok)."""
    norm = jnp.sqrt(jnp.sum(rays * rays, axis=-1))
    z = rays[..., 2]
    if cam.distortion_model == "equidistant":  # sees beyond 90 deg: any direction but backwards
        r2 = jnp.sum(rays[..., :2] ** 2, axis=-1)
        r = jnp.sqrt(jnp.where(r2 > 1e-24, r2, 1.0))
        theta = jnp.arctan2(jnp.where(r2 > 1e-24, r, 0.0), z)
        scale = jnp.where(r2 > 1e-24, _fisheye_theta_d(theta, cam.distortion) / r, 0.0)
        ok = (norm > 0) & (theta < _MAX_THETA)
        return _pixels(rays[..., :2] * scale[..., None], cam), ok
    ok = z > _HORIZON_EPS * norm
    xy = rays[..., :2] / jnp.where(ok, z, 1.0)[..., None]
    if cam.distortion_model != "none":
        xy = _radial_tangential(xy, cam.distortion, cam.distortion_model == "rational_polynomial")
    return _pixels(xy, cam), ok


def distort_points(uv: jax.Array, cam: CameraConfig | Camera) -> jax.Array:
    """Ideal (undistorted) pixels -> the pixels the lens actually images them at.

    Args:
      uv: ``(..., 2)`` float pixels of the ideal pinhole camera with the same camera matrix.
      cam: the camera.

    Returns:
      ``(..., 2)`` float32 distorted pixels (as cv2.projectPoints / cv2.fisheye.distortPoints).
    """
    return _distort_points(jnp.asarray(uv, jnp.float32), _as_camera(cam))


@jax.jit
def _distort_points(uv, cam: Camera):
    xy = _normalized(uv, cam)
    ones = jnp.ones(xy.shape[:-1] + (1,), jnp.float32)
    return _project_rays(jnp.concatenate([xy, ones], axis=-1), cam)[0]


def undistort_points(uv: jax.Array, cam: CameraConfig | Camera) -> tuple[jax.Array, jax.Array]:
    """Distorted pixels -> ideal pixels (as cv2.undistortPoints with P = K), by Newton's method.

    Args:
      uv: ``(..., 2)`` float pixels of the real (distorted) image.
      cam: the camera.

    Returns:
      ``(..., 2)`` float32 ideal pixels (0 where invalid) and ``(...,)`` bool valid: the inverse
      converged (re-distorts within 0.01 px) and, for fisheye, the ray is in front of the camera.
    """
    return _undistort_points(jnp.asarray(uv, jnp.float32), _as_camera(cam))


@jax.jit
def _undistort_points(uv, cam: Camera):
    rays, ok = _pixel_rays(uv, cam, distorted=True)
    ok = ok & (rays[..., 2] > _HORIZON_EPS)
    xy = rays[..., :2] / jnp.where(ok, rays[..., 2], 1.0)[..., None]
    return jnp.where(ok[..., None], _pixels(xy, cam), 0.0), ok


# --------------------------------------------------------------------------- ground plane

def pixels_to_ground(uv_image: jax.Array, cam: CameraConfig | Camera,
                     valid: jax.Array | None = None, distorted: bool = True
                     ) -> tuple[jax.Array, jax.Array]:
    """Image pixels -> the points where their rays meet the ground, in the base frame.

    Args:
      uv_image: ``(..., 2)`` float (u, v) pixels of the original image.
      cam: the camera.
      valid: optional ``(...,)`` bool mask of the input points.
      distorted: static; True when ``uv_image`` are pixels of the raw camera image (they are
        undistorted here), False when the frame was already undistorted with the same camera
        matrix (fsjax.preprocess.Undistorter with its default new_K).

    Returns:
      points: ``(..., 3)`` float32 base-frame points on z = 0, metres; 0 where invalid.
      valid: ``(...,)`` bool: the input was valid and finite, the undistortion converged, the ray
        points below the horizon, and the point is within ``max_range_m`` (horizontal distance
        from the camera).
    """
    uv = jnp.asarray(uv_image, jnp.float32)
    valid = jnp.ones(uv.shape[:-1], bool) if valid is None else jnp.asarray(valid, bool)
    return _pixels_to_ground(uv, _as_camera(cam), valid, distorted)


# Jitted once per shape and distortion model, so plain (eager) calls are fast too; under an
# outer jit or vmap it is simply inlined.
@partial(jax.jit, static_argnames="distorted")
def _pixels_to_ground(uv, cam: Camera, valid, distorted):
    ok = jnp.all(jnp.isfinite(uv), axis=-1) & valid
    uv = jnp.where(ok[..., None], uv, jnp.stack([cam.cx, cam.cy]))  # keep garbage out of the math
    rays, converged = _pixel_rays(uv, cam, distorted)
    transform = cam.camera_to_base
    rotation, origin = transform[:3, :3], transform[:3, 3]
    directions = rays @ rotation.T
    dz = directions[..., 2]
    below_horizon = dz < -_HORIZON_EPS * jnp.sqrt(jnp.sum(directions * directions, axis=-1))
    distance = origin[2] / -jnp.where(below_horizon, dz, -1.0)  # ray parameter to z = 0
    points = origin + distance[..., None] * directions
    points = points.at[..., 2].set(0.0)  # exactly on the ground, not origin_z - origin_z + eps
    offset = points[..., :2] - origin[:2]
    in_range = jnp.sum(offset * offset, axis=-1) <= cam.max_range_m ** 2
    ok = (ok & converged & below_horizon & in_range & (origin[2] > 0)
          & jnp.all(jnp.isfinite(points), axis=-1))
    return jnp.where(ok[..., None], points, 0.0), ok


def ground_to_pixels(points_base: jax.Array, cam: CameraConfig | Camera
                     ) -> tuple[jax.Array, jax.Array]:
    """Base-frame points -> pixels of the raw (distorted) image: the forward projection.

    Args:
      points_base: ``(..., 3)`` float base-frame points, metres (need not be on the ground).
      cam: the camera.

    Returns:
      ``(..., 2)`` float32 (u, v) pixels (0 where invalid) and ``(...,)`` bool valid: the point
      is in front of the camera (for fisheye: not straight behind it). Whether it falls on the
      image is :func:`inside_image`'s question.
    """
    return _ground_to_pixels(jnp.asarray(points_base, jnp.float32), _as_camera(cam))


@jax.jit
def _ground_to_pixels(points, cam: Camera):
    transform = cam.camera_to_base
    rays = (points - transform[:3, 3]) @ transform[:3, :3]  # R^T (p - t), row vectors
    uv, ok = _project_rays(rays, cam)
    ok = ok & jnp.all(jnp.isfinite(uv), axis=-1)
    return jnp.where(ok[..., None], uv, 0.0), ok


def model_pixels_to_ground(uv_model: jax.Array, valid: jax.Array | None,
                           cam: CameraConfig | Camera, size: int, keep: float = DEFAULT_KEEP,
                           distorted: bool = False) -> tuple[jax.Array, jax.Array]:
    """Model-frame pixels (e.g. border points) -> ground points: :func:`model_to_image` then
    :func:`pixels_to_ground`.

    Args:
      uv_model: ``(..., 2)`` (u, v) in the ``size x size`` model frame.
      valid: ``(...,)`` bool mask of the input points, or None.
      cam: the camera; its width x height must be the size of the frames fed to preprocess.
      size, keep: static, as given to fsjax.preprocess.preprocess.
      distorted: static; False (the paper's pipeline) when frames were undistorted before the
        crop, True when the raw frames went into the model.

    Returns:
      ``(..., 3)`` float32 base-frame points (0 where invalid) and ``(...,)`` bool valid.
    """
    uv_image = model_to_image(uv_model, size, (cam.height, cam.width), keep)
    return pixels_to_ground(uv_image, cam, valid, distorted)


# --------------------------------------------------------------------------- calibration files

def check_ground_visible(cam: CameraConfig, where: str = "camera config") -> None:
    """Raise FsjaxError if no pixel of the image sees the ground; warn if all of it is farther
    than max_range_m (then every point would be dropped). Host-side, for configs built by hand.
    """
    u = np.linspace(-0.5, cam.width - 0.5, 33)
    v = np.linspace(-0.5, cam.height - 0.5, 33)
    grid = np.stack(np.meshgrid(u, v), axis=-1).reshape(-1, 2)
    unlimited = Camera.from_config(cam).replace(max_range_m=jnp.float32(np.inf))
    points, hit = jax.device_get(pixels_to_ground(grid, unlimited))
    fields = ("camera_to_base" if cam.camera_to_base else "pitch_deg, roll_deg")
    if not hit.any():
        raise FsjaxError(f"{where}: no ground is visible from this mounting: every pixel looks "
                         f"at or above the horizon; check field(s) {fields} (pitch_deg is "
                         f"positive looking down)")
    offset = points[hit, :2] - np.asarray(camera_to_base(cam))[:2, 3]
    nearest = float(np.sqrt(np.min(np.sum(offset * offset, axis=-1))))
    if nearest > cam.max_range_m:
        warnings.warn(f"{where}: the nearest visible ground is {nearest:.2f} m away, beyond field "
                      f"'max_range_m' ({cam.max_range_m:g} m): every point will be dropped",
                      stacklevel=2)
