"""Configurations as frozen dataclasses: model, training, camera.

Every config round-trips through a plain dict (``to_dict`` / ``from_dict``) so it can be
saved inside a checkpoint; ``from_dict`` rejects unknown or ill-typed fields with an
:class:`~fsjax.errors.FsjaxError` that names the field.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping, TypeVar

import numpy as np

from fsjax.checks import check_integer, check_share
from fsjax.errors import FsjaxError

# The share of a frame's rows the network sees, from the bottom: the paper's 2/3 (the rest is
# above the horizon of a driving camera). fsjax.preprocess.crop_top applies it.
DEFAULT_KEEP = 2 / 3

T = TypeVar("T")

DTYPES = ("float32", "bfloat16")
DECODERS = ("paper", "separable", "deeplab")
FEATURE_UPSAMPLES = ("transposed", "bilinear")
# Fields that older checkpoints store and that are no longer part of a config; read and dropped.
# ModelConfig.fast_ops: the kernel choice is now the machine's (fsjax.model.select_kernels).
RETIRED_FIELDS = {"ModelConfig": ("fast_ops",)}


def to_dict(config: Any) -> dict:
    """A config dataclass as a plain, JSON-serialisable dict."""
    return dataclasses.asdict(config)


def from_dict(cls: type[T], values: Mapping[str, Any], where: str = "config") -> T:
    """Build config ``cls`` from a dict, naming the offending field on any mistake.

    Args:
      cls: a config dataclass (e.g. :class:`ModelConfig`).
      values: field name -> value; missing fields take their defaults.
      where: what the dict came from (a file name), used in error messages.
    """
    fields = {f.name: f for f in dataclasses.fields(cls)}
    values = {k: v for k, v in values.items() if k not in RETIRED_FIELDS.get(cls.__name__, ())}
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise FsjaxError(f"{where}: unknown field(s) {', '.join(unknown)} for {cls.__name__}; "
                         f"known: {', '.join(fields)}")
    kwargs = {}
    for name, value in values.items():
        default = getattr(cls(), name)
        if isinstance(default, bool):
            if not isinstance(value, bool):
                raise FsjaxError(f"{where}: field '{name}' must be true or false, got {value!r}")
        elif isinstance(default, int) and not isinstance(default, bool):
            if isinstance(value, bool) or not isinstance(value, int):
                raise FsjaxError(f"{where}: field '{name}' must be an integer, got {value!r}")
        elif isinstance(default, float):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise FsjaxError(f"{where}: field '{name}' must be a number, got {value!r}")
            value = float(value)
        elif isinstance(default, tuple):
            value = tuple(value)
        kwargs[name] = value
    return cls(**kwargs)


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """The FreespaceNet architecture (docs/DESIGN.md, "Network").

    Attributes:
      size: input height = width in pixels; any multiple of 16 (the paper: 224).
      aux: use the auxiliary Sobel/Laplacian input branch (paper ablation).
      pyramid: use the atrous pyramid (paper ablation); off = a single 3x3 conv.
      relu6_as_relu: write ReLU6 as relu(x) - relu(x - 6), the paper's TensorRT rewrite.
      dtype: compute dtype, "float32" or "bfloat16" (parameters stay float32; batch norm and
        the sums of products accumulate in float32 either way).
      width: MobileNetV2's width multiplier, applied to every layer's channels (rounded to a
        multiple of 8, as Keras's MobileNetV2 rounds); 1.0 is the paper's network, and the
        pretrained MobileNetV2 files fit only it.
      blocks_per_stage: at most this many inverted residuals per MobileNetV2 stage, and in the
        head (0: MobileNetV2's own 1-2-3-4-3 blocks and the paper's 2 head blocks). 1 keeps
        the output stride with 5 backbone blocks and 1 head block: a small, fast-to-compile
        network for tests of the training machinery.
      decoder: the 3x3 decoder convolution at stride 4: "paper" (dense, 256 channels) or
        "separable" (3x3 depthwise + 1x1 256; about 1/9 of its multiply-adds); or "deeplab",
        the whole network of DeepLabV3+ MobileNetV2 (the ADE20K scene parser's, so all of its
        weights load: 17 blocks at output stride 16, a 1x1 + image-pooling pyramid, a 48-channel
        projection of the stride-4 features, two depthwise-separable 3x3 convolutions, bilinear
        upsampling); it has no aux input and ignores ``pyramid`` and ``feature_upsample``.
      feature_upsample: how the pyramid's features reach stride 4: "transposed" (the paper's
        learned 8x8/4 transposed convolution, 256 -> 256) or "bilinear" (fixed bilinear
        upsampling of each channel, no parameters).
      keep: the share of the frame's rows the network sees, from the bottom, in (0, 1]: the
        paper's 2/3, or 1.0, the whole frame (a scene parser's context, e.g. the walls that
        tell a floor from a table top). Training, inference, evaluation and the camera
        geometry all crop by it; rows above the crop are never free.
    """

    size: int = 224
    aux: bool = True
    pyramid: bool = True
    relu6_as_relu: bool = False
    dtype: str = "float32"
    width: float = 1.0
    blocks_per_stage: int = 0
    decoder: str = "paper"
    feature_upsample: str = "transposed"
    keep: float = DEFAULT_KEEP

    def __post_init__(self):
        if check_integer(self.size, "model config: field 'size'", 32) % 16:
            raise FsjaxError(f"model config: field 'size' must be a multiple of 16 and at least 32, "
                             f"got {self.size}")
        if self.dtype not in DTYPES:
            raise FsjaxError(f"model config: field 'dtype' must be one of {', '.join(DTYPES)}, "
                             f"got {self.dtype!r}")
        check_share(self.keep, "model config: field 'keep' (the share of rows the network sees)")
        if not 0 < self.width <= 4:
            raise FsjaxError(f"model config: field 'width' must be in (0, 4], got {self.width}")
        check_integer(self.blocks_per_stage, "model config: field 'blocks_per_stage' (0: all)", 0)
        if self.decoder == "deeplab" and self.aux:
            raise FsjaxError("model config: decoder 'deeplab' has no aux input; set field 'aux' "
                             "to false")
        for field, choices in (("decoder", DECODERS), ("feature_upsample", FEATURE_UPSAMPLES)):
            if getattr(self, field) not in choices:
                raise FsjaxError(f"model config: field '{field}' must be one of "
                                 f"{', '.join(choices)}, got {getattr(self, field)!r}")

    @property
    def is_paper_decoder(self) -> bool:
        """Whether the decoder is the paper's (dense 3x3 decoder conv, learned upsampling)."""
        return self.decoder == "paper" and self.feature_upsample == "transposed"

    @property
    def is_full_size(self) -> bool:
        """Whether this is the paper's full-size network (the one the pretrained files and the
        PyTorch transcription fit): full width and every MobileNetV2 block."""
        return self.width == 1.0 and self.blocks_per_stage == 0

    def require_full_size(self, what: str) -> None:
        """Raise FsjaxError naming ``what`` unless this is the full-size network."""
        if not self.is_full_size:
            raise FsjaxError(f"{what} fits the full-size network only (width 1.0, every block), "
                             f"not width {self.width}, blocks_per_stage {self.blocks_per_stage}")


# --------------------------------------------------------------------------- camera

# The one table of distortion models, as ROS camera_info names them: how many coefficients each
# uses, in OpenCV order (plumb_bob k1 k2 p1 p2 k3; rational_polynomial k1 k2 p1 p2 k3 k4 k5 k6;
# equidistant k1 k2 k3 k4), and the OpenCV camera model that undistorts it.
DISTORTION_TABLE = {
    "none": (0, "pinhole"),
    "plumb_bob": (5, "pinhole"),
    "rational_polynomial": (8, "pinhole"),
    "equidistant": (4, "fisheye"),
}
DISTORTION_ALIASES = {"fisheye": "equidistant"}
DISTORTION_COEFFICIENTS = {name: count for name, (count, _) in DISTORTION_TABLE.items()}
DISTORTION_MODELS = tuple(DISTORTION_TABLE)
# OpenCV's own camera models and the coefficient counts it accepts for each.
OPENCV_COEFFICIENTS = {"pinhole": (4, 5, 8, 12, 14), "fisheye": (4,)}

# The documented default camera (see CameraConfig): a generic 640x480 camera with a 65 deg
# horizontal field of view, 0.5 m above the ground, tilted 20 deg down.
DEFAULT_CAMERA_WIDTH = 640
DEFAULT_CAMERA_HEIGHT = 480
DEFAULT_FOCAL_PX = 500.0


def check_camera_matrix(values, field: str, prefix: str = "camera calibration: ") -> tuple:
    """The one check of a camera matrix, wherever it comes from (a calibration YAML, a ROS
    CameraInfo's K, an OpenCV undistorter): 3x3 (or 9 numbers, row-major, as camera_info stores
    it), finite, positive focal lengths, no skew, last row ``0 0 1``.

    Returns ``(fx, fy, cx, cy)`` floats; raises FsjaxError ``"{prefix}field '{field}' ..."``.
    """
    try:
        k = np.asarray(values, np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise FsjaxError(f"{prefix}field '{field}' must be a 3x3 matrix of numbers") from None
    if k.size != 9:
        raise FsjaxError(f"{prefix}field '{field}' must be a 3x3 matrix (9 numbers), got "
                         f"shape {np.shape(values)}")
    for index, name in ((0, "fx"), (4, "fy")):
        if not k[index] > 0:  # NaN fails too
            raise FsjaxError(f"{prefix}field '{field}[{index}]' ({name}, the focal length) must "
                             f"be positive, got {k[index]}")
    if not np.all(np.isfinite(k)):
        raise FsjaxError(f"{prefix}field '{field}' has non-finite entries: {k.tolist()}")
    if k[1] != 0 or k[3] != 0 or k[6:].tolist() != [0.0, 0.0, 1.0]:
        raise FsjaxError(f"{prefix}field '{field}' must be [fx 0 cx; 0 fy cy; 0 0 1] (no skew), "
                         f"got {k.tolist()}")
    return float(k[0]), float(k[4]), float(k[2]), float(k[5])


def check_distortion(model, coefficients, field: str = "distortion",
                     prefix: str = "camera config: ") -> tuple[str, tuple[float, ...]]:
    """The one check of a distortion model and its coefficients (YAML, CameraInfo, config):
    a known model (``fisheye`` is read as ``equidistant``), finite numbers, and none beyond
    the model's count but zeros. Returns ``(model, coefficients)`` trimmed to the model's count."""
    model = DISTORTION_ALIASES.get(model, model) if isinstance(model, str) else model
    if not isinstance(model, str) or model not in DISTORTION_COEFFICIENTS:
        raise FsjaxError(f"{prefix}field 'distortion_model' must be one of "
                         f"{', '.join(DISTORTION_MODELS)}, got {model!r}")
    try:
        values = tuple(coefficients)
    except TypeError:
        values = None
    if values is None or not all(isinstance(c, (int, float, np.floating, np.integer))
                                 and not isinstance(c, bool) and _finite(c) for c in values):
        raise FsjaxError(f"{prefix}field '{field}' must be a list of finite numbers, "
                         f"got {coefficients!r}")
    used = DISTORTION_COEFFICIENTS[model]
    if any(c != 0 for c in values[used:]):
        raise FsjaxError(f"{prefix}field '{field}' has {len(values)} coefficients but the "
                         f"{model} model uses {used}; the extra ones must be 0, got {list(values)}")
    return model, tuple(float(c) for c in values[:used])


def opencv_distortion(model, coefficients, prefix: str = "camera calibration: "
                      ) -> tuple[str, tuple[float, ...]]:
    """The OpenCV camera model ("pinhole" or "fisheye") and coefficients that undistort with
    ``model``: OpenCV's own name with a count it accepts, or a name of DISTORTION_TABLE (or an
    alias) whose coefficients pass :func:`check_distortion`, padded to a count OpenCV accepts.
    Raises FsjaxError naming field 'model' or 'D'."""
    known = tuple(dict.fromkeys((*OPENCV_COEFFICIENTS, *DISTORTION_TABLE, *DISTORTION_ALIASES)))
    if not isinstance(model, str) or model not in known:
        raise FsjaxError(f"{prefix}field 'model' must be one of {', '.join(known)}, got {model!r}")
    if model in OPENCV_COEFFICIENTS:
        try:
            values = tuple(float(c) for c in np.asarray(coefficients, np.float64).reshape(-1))
        except (TypeError, ValueError):
            raise FsjaxError(f"{prefix}field 'D' must be a list of numbers") from None
        allowed = OPENCV_COEFFICIENTS[model]
        if len(values) not in allowed or not all(map(_finite, values)):
            raise FsjaxError(f"{prefix}field 'D' must hold {' or '.join(map(str, allowed))} "
                             f"finite numbers for the {model} model, got {len(values)}")
        return model, values
    model, values = check_distortion(model, coefficients, "D", prefix)
    opencv = DISTORTION_TABLE[model][1]
    count = min(c for c in OPENCV_COEFFICIENTS[opencv] if c >= len(values))
    return opencv, values + (0.0,) * (count - len(values))


def _finite(value: float) -> bool:
    return abs(value) < float("inf")  # False for inf and NaN


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """A calibrated camera and its mounting on the robot (fsjax.geometry uses it).

    Pixel coordinates follow OpenCV: the centre of the top-left pixel is (0, 0). The base frame
    is REP 103 (x forward, y left, z up, metres); the ground is its plane z = 0.

    The default is a documented generic camera, used when there is no calibration: 640x480,
    fx = fy = 500 px (65 deg horizontal field of view), principal point at the image centre,
    no distortion, 0.5 m above the ground on the robot's centre line, looking forward, tilted
    20 deg down. :meth:`default_for` gives the same camera for another image size (CamVid
    frames: ``CameraConfig.default_for(480, 360)``).

    Attributes:
      width, height: size in pixels of the images the intrinsics belong to.
      fx, fy, cx, cy: camera matrix, pixels.
      distortion_model: "none", "plumb_bob", "rational_polynomial" or "equidistant" (fisheye).
      distortion: coefficients in OpenCV order (see DISTORTION_COEFFICIENTS); missing
        trailing ones are 0, extra ones must be 0.
      height_m: camera height above the ground, metres, > 0.
      pitch_deg: tilt, positive looks down (rotation about base +y, REP 103), in [-90, 90].
      roll_deg: rotation about the viewing direction, positive lifts the camera's left side.
      yaw_deg: rotation about the vertical, positive turns the camera to the left.
      x_m, y_m: camera position in the base frame (forward, left), metres.
      max_range_m: ground points farther than this from the camera (horizontally) are dropped.
      frame_id: name of the base frame the points are expressed in.
      camera_to_base: instead of height_m / pitch / roll / yaw / x_m / y_m (then ignored), a
        full 4x4 transform, 16 numbers row-major (or 12: its top three rows), taking points in
        the camera optical frame (x right, y down, z forward) to the base frame. Empty: unused.
    """

    width: int = DEFAULT_CAMERA_WIDTH
    height: int = DEFAULT_CAMERA_HEIGHT
    fx: float = DEFAULT_FOCAL_PX
    fy: float = DEFAULT_FOCAL_PX
    cx: float = (DEFAULT_CAMERA_WIDTH - 1) / 2
    cy: float = (DEFAULT_CAMERA_HEIGHT - 1) / 2
    distortion_model: str = "none"
    distortion: tuple = ()
    height_m: float = 0.5
    pitch_deg: float = 20.0
    roll_deg: float = 0.0
    yaw_deg: float = 0.0
    x_m: float = 0.0
    y_m: float = 0.0
    max_range_m: float = 10.0
    frame_id: str = "base_link"
    camera_to_base: tuple = ()

    @classmethod
    def default_for(cls, width: int, height: int, **mounting: Any) -> "CameraConfig":
        """The default camera for ``width x height`` images: same horizontal field of view
        (fx = fy = 500 * width / 640), centred principal point, no distortion; ``mounting``
        overrides other fields (height_m=..., pitch_deg=...)."""
        focal = DEFAULT_FOCAL_PX * width / DEFAULT_CAMERA_WIDTH
        return cls(width=width, height=height, fx=focal, fy=focal, cx=(width - 1) / 2,
                   cy=(height - 1) / 2, **mounting)

    def scaled_to(self, width: int, height: int) -> "CameraConfig":
        """The same camera for images resized to ``width x height`` (intrinsics scaled,
        pixel-centre convention; distortion and mounting unchanged)."""
        sx, sy = width / self.width, height / self.height
        return dataclasses.replace(self, width=width, height=height, fx=self.fx * sx,
                                   fy=self.fy * sy, cx=(self.cx + 0.5) * sx - 0.5,
                                   cy=(self.cy + 0.5) * sy - 0.5)

    @property
    def coefficients(self) -> tuple[float, ...]:
        """The distortion coefficients, exactly as many as the model uses (missing ones 0)."""
        count = DISTORTION_COEFFICIENTS[self.distortion_model]
        return (tuple(self.distortion) + (0.0,) * count)[:count]

    def __post_init__(self):
        def fail(name, problem):
            value = getattr(self, name)
            raise FsjaxError(f"camera config: field '{name}' {problem}, got {value!r}")

        def number(name):  # coerce to float so equal configs compare and hash equal
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not _finite(value):
                fail(name, "must be a finite number")
            object.__setattr__(self, name, float(value))
            return float(value)

        for name in ("width", "height"):
            check_integer(getattr(self, name), f"camera config: field '{name}' (pixels)")
        for name in ("fx", "fy", "height_m", "max_range_m"):
            if number(name) <= 0:
                fail(name, "must be positive")
        for name in ("cx", "cy", "x_m", "y_m"):
            number(name)
        for name, limit in (("pitch_deg", 90.0), ("roll_deg", 180.0), ("yaw_deg", 180.0)):
            if abs(number(name)) > limit:
                fail(name, f"must be in [-{limit:g}, {limit:g}] degrees")
        if not isinstance(self.frame_id, str) or not self.frame_id:
            fail("frame_id", "must be a non-empty string")
        self._check_distortion()
        self._check_camera_to_base()

    def _check_distortion(self):
        if self.distortion_model == "fisheye":  # check_distortion reads it as equidistant
            raise FsjaxError("camera config: field 'distortion_model' must be one of "
                             f"{', '.join(DISTORTION_MODELS)}, got 'fisheye' (use 'equidistant')")
        model, coefficients = check_distortion(self.distortion_model, self.distortion)
        padding = (0.0,) * (len(tuple(self.distortion)) - len(coefficients))
        object.__setattr__(self, "distortion", coefficients + padding)

    def _check_camera_to_base(self):
        def fail(problem):
            raise FsjaxError(f"camera config: field 'camera_to_base' {problem}")

        try:
            values = tuple(self.camera_to_base)
        except TypeError:
            fail(f"must be 16 (or 12) numbers, got {self.camera_to_base!r}")
        if not values:
            object.__setattr__(self, "camera_to_base", ())
            return
        if len(values) not in (12, 16) or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and _finite(v)
                for v in values):
            fail(f"must be 16 (or 12) finite numbers, a row-major 4x4 transform, got {values!r}")
        values = tuple(float(v) for v in values[:12]) + (0.0, 0.0, 0.0, 1.0)
        if len(self.camera_to_base) == 16 and tuple(self.camera_to_base[12:]) != (0, 0, 0, 1):
            fail(f"must have last row 0 0 0 1, got {list(self.camera_to_base[12:])}")
        rotation = [values[0:3], values[4:7], values[8:11]]
        for i in range(3):
            for j in range(3):
                dot = sum(rotation[i][k] * rotation[j][k] for k in range(3))
                if abs(dot - (i == j)) > 1e-4:
                    fail("must have a rotation (orthonormal, det +1) as its top-left 3x3")
        (a, b, c), (d, e, f), (g, h, i) = rotation
        if a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g) < 0:
            fail("must have a rotation (orthonormal, det +1) as its top-left 3x3, not a reflection")
        if values[11] <= 0:
            fail(f"must put the camera above the ground: its z translation (row 3, column 4) "
                 f"must be positive, got {values[11]}")
        object.__setattr__(self, "camera_to_base", values)


# --------------------------------------------------------------------------- training

LOSSES = ("bce", "softmax_ce", "lovasz", "ce_lovasz")
BN_INITS = ("identity", "data")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """How to train (docs/DESIGN.md, "Training"); the paper's recipe by default, but for the epochs.

    The learning rate follows the paper's "poly" decay per epoch:
    ``lr(epoch) = learning_rate * ((epochs - epoch) / epochs) ** poly_power``.

    Attributes:
      epochs: E in the schedule (paper: 1000).
      samples_per_epoch: frames drawn per epoch (reference code: 200).
      batch_size: per step, over all devices (paper: 16).
      learning_rate: initial Adam learning rate (paper: 0.0006).
      poly_power: exponent of the poly decay (paper: 0.9).
      loss: "bce" (the paper's binary cross-entropy of softmax vs one-hot), "softmax_ce",
        "lovasz" (Lovasz-softmax of the free class: a convex surrogate of 1 - freespace IoU) or
        "ce_lovasz" (softmax_ce + lovasz). Void is ignored by all.
      seed: drives initialisation, batch order and augmentation.
      augment: apply the paper's augmentation on device.
      checkpoint_every: save every N steps (0: at the end of every epoch).
      keep: how many recent checkpoints to keep (the best by val mIoU is kept apart).
      eval_every: evaluate on the validation set every N epochs (0: never).
      ema: decay of an exponential moving average of the weights (params and batch-norm
        statistics) used for validation, ``best/`` and inference; 0 = off. A decay d averages
        over about 1 / (1 - d) steps: 0.99 ~ the last 100 steps (two epochs of the README's
        46-step epochs, a sensible choice for a 552-step run), 0.999 ~ 1000 steps (longer runs).
        Early on the decay is min(d, (1 + step) / (10 + step)), so a short run's average is
        not dominated by the initial weights.
      bn_init: "identity" (the batch-norm layers as loaded: the TFLite backbone's are folded,
        mean 0, var 1, so train-mode batch statistics change the pretrained function at step 0)
        or "data" (before training, estimate each backbone batch-norm layer's input mean/var on
        a few batches and rescale the layer so that train mode computes what the loaded network
        computed; :func:`fsjax.train.data_bn_init`). Ignored when resuming.
      warmup_steps: linear learning-rate warm-up over the first N steps (0: none), multiplying
        the poly schedule.
      precise_bn: after the last step, replace the batch-norm running statistics by the
        population statistics of this many unaugmented training batches, measured with the
        final weights (0: off; :func:`fsjax.train.precise_batch_stats`). The running averages
        trail the weights by ~10 steps (momentum 0.9) and saw augmented frames, which a short
        run's eval mode shows (the quick demo's predicted every pixel free without it).
      freeze_backbone: keep the ImageNet backbone (``backbone/``: the stem and the first
        FEATURE_BLOCKS blocks) exactly as loaded: it runs in eval mode (its batch-norm
        statistics fixed) and no gradient reaches it, so only the head and decoder learn
        (tried for rendered training scenes, to keep the features learned on real photos: no
        gain on real rooms, experiments/RESULTS.md, section sim_to_real).
    """

    epochs: int = 1000
    samples_per_epoch: int = 200
    batch_size: int = 16
    learning_rate: float = 6e-4
    poly_power: float = 0.9
    loss: str = "bce"
    seed: int = 0
    augment: bool = True
    checkpoint_every: int = 0
    keep: int = 3
    eval_every: int = 1
    ema: float = 0.0
    bn_init: str = "identity"
    warmup_steps: int = 0
    precise_bn: int = 0
    freeze_backbone: bool = False

    def __post_init__(self):
        if not 0.0 <= self.ema < 1.0:
            raise FsjaxError(f"train config: field 'ema' must be in [0, 1) (0 = off), got {self.ema}")
        if self.bn_init not in BN_INITS:
            raise FsjaxError(f"train config: field 'bn_init' must be one of {', '.join(BN_INITS)}, "
                             f"got {self.bn_init!r}")
        for name, minimum in (("epochs", 1), ("samples_per_epoch", 1), ("batch_size", 1),
                              ("keep", 1), ("seed", 0), ("checkpoint_every", 0),
                              ("eval_every", 0), ("warmup_steps", 0), ("precise_bn", 0)):
            check_integer(getattr(self, name), f"train config: field '{name}'", minimum)
        if not self.learning_rate > 0:
            raise FsjaxError(f"train config: field 'learning_rate' must be positive, got {self.learning_rate}")
        if self.loss not in LOSSES:
            raise FsjaxError(f"train config: field 'loss' must be one of {', '.join(LOSSES)}, got {self.loss!r}")
        if not isinstance(self.freeze_backbone, bool):
            raise FsjaxError("train config: field 'freeze_backbone' must be true or false, "
                             f"got {self.freeze_backbone!r}")

    @property
    def steps_per_epoch(self) -> int:
        """Optimizer steps per epoch (at least one)."""
        return max(1, self.samples_per_epoch // self.batch_size)

    @property
    def total_steps(self) -> int:
        return self.epochs * self.steps_per_epoch
