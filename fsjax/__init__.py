"""fsjax: real-time freespace segmentation (obstacles and drop-offs) in JAX/Flax.

The public API, for the three ways fsjax is used (each name is imported on first use, so
``import fsjax`` stays light):

* run a trained model: :func:`load_predictor` (frames -> freespace maps),
  :func:`load_pipeline` (frames -> freespace, border points, 3D points on the ground);
* build and train: :class:`ModelConfig`, :class:`TrainConfig`, :class:`FreespaceNet`,
  :func:`create_train_state`, :func:`make_train_step`, :func:`fit`, :func:`train_and_evaluate`,
  :func:`load_dataset`, :func:`prepare`;
* preprocessing and geometry: :func:`crop_and_resize` (and the module ``fsjax.preprocess``),
  :class:`CameraConfig`, :func:`load_camera_yaml`, :func:`pixels_to_ground`,
  :func:`model_pixels_to_ground`, :func:`border_points`.
"""

import importlib

__version__ = "0.1.0"

_EXPORTS = {
    "load_predictor": "fsjax.api", "load_pipeline": "fsjax.api",
    "ModelConfig": "fsjax.config", "TrainConfig": "fsjax.config", "CameraConfig": "fsjax.config",
    "FreespaceNet": "fsjax.model", "create_train_state": "fsjax.train",
    "make_train_step": "fsjax.train", "fit": "fsjax.train",
    "train_and_evaluate": "fsjax.train", "load_dataset": "fsjax.data.spec",
    "prepare": "fsjax.data.batches",
    "crop_and_resize": "fsjax.preprocess", "load_camera_yaml": "fsjax.calibration",
    "pixels_to_ground": "fsjax.geometry", "model_pixels_to_ground": "fsjax.geometry",
    "border_points": "fsjax.border", "FsjaxError": "fsjax.errors",
}
__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'fsjax' has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value
    return value


def __dir__():
    return __all__
