"""Configurations as frozen dataclasses: model, training, camera.

Every config round-trips through a plain dict (``to_dict`` / ``from_dict``) so it can be
saved inside a checkpoint; ``from_dict`` rejects unknown or ill-typed fields with an
:class:`~fsjax.errors.FsjaxError` that names the field.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping, TypeVar

from fsjax.errors import FsjaxError

T = TypeVar("T")

DTYPES = ("float32", "bfloat16")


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
    """The FreespaceNet architecture (DESIGN.md, "Network").

    Attributes:
      size: input height = width in pixels; any multiple of 16 (the paper: 224).
      aux: use the auxiliary Sobel/Laplacian input branch (paper ablation).
      pyramid: use the atrous pyramid (paper ablation); off = a single 3x3 conv.
      relu6_as_relu: write ReLU6 as relu(x) - relu(x - 6), the paper's TensorRT rewrite.
      dtype: compute dtype, "float32" or "bfloat16" (parameters stay float32).
      fast_ops: use the fast layer formulations of fsjax.ops (numerically equal).
    """

    size: int = 224
    aux: bool = True
    pyramid: bool = True
    relu6_as_relu: bool = False
    dtype: str = "float32"
    fast_ops: bool = True

    def __post_init__(self):
        if self.size < 32 or self.size % 16:
            raise FsjaxError(f"model config: field 'size' must be a multiple of 16 and at least 32, "
                             f"got {self.size}")
        if self.dtype not in DTYPES:
            raise FsjaxError(f"model config: field 'dtype' must be one of {', '.join(DTYPES)}, "
                             f"got {self.dtype!r}")
