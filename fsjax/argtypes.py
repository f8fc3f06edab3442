"""Argument types shared by the command's parsers (``fsjax`` and ``fsjax ros2``): each turns a
flag's text into a value or raises ``argparse.ArgumentTypeError`` with the reason, which argparse
prints on one line with exit status 2."""

from __future__ import annotations

import argparse
import math


def _integer(text: str, what: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None


def positive_int(text: str) -> int:
    value = _integer(text, "a positive integer")
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def non_negative_int(text: str) -> int:
    value = _integer(text, "an integer >= 0")
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {value}")
    return value


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def model_size(text: str) -> int:
    """``--size``: a multiple of 16, at least 32."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--size must be an integer, got {text!r}") from None
    if value < 32 or value % 16:
        raise argparse.ArgumentTypeError(f"--size must be a multiple of 16 and at least 32, got {value}")
    return value
