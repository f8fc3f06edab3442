"""Argument types shared by the command's parsers (``fsjax`` and ``fsjax ros2``): each turns a
flag's text into a value or raises ``argparse.ArgumentTypeError`` with the reason, which argparse
prints on one line with exit status 2. The rules themselves are :mod:`fsjax.checks`'."""

from __future__ import annotations

import argparse
import sys
from typing import Callable

from fsjax import checks
from fsjax.errors import FsjaxError


def _flag_type(parse: Callable, *rule) -> Callable[[str], object]:
    def convert(text: str):
        try:
            return parse(text, "", *rule)
        except FsjaxError as error:
            raise argparse.ArgumentTypeError(str(error)) from None
    return convert


def integer_at_least(minimum: int) -> Callable[[str], int]:
    """The type of a flag that takes a whole number of at least ``minimum``."""
    convert = _flag_type(checks.parse_integer, minimum)
    convert.__name__ = checks.integer_rule(minimum)
    return convert


positive_int = integer_at_least(1)
non_negative_int = integer_at_least(0)
positive_float = _flag_type(checks.parse_positive)
positive_float.__name__ = "positive number"
row_share = _flag_type(checks.parse_share)  # --crop-keep
row_share.__name__ = checks.SHARE_RULE


def model_size(text: str) -> int:
    """``--size``: a multiple of 16, at least 32."""
    value = positive_int(text)
    if value < 32 or value % 16:
        raise argparse.ArgumentTypeError(f"must be a multiple of 16 and at least 32, got {value}")
    return value


class _OldSpelling(argparse.Action):
    """A flag's former name: sets the new flag's value and says which name to use."""

    def __init__(self, option_strings, dest, new_name: str, **kwargs):
        super().__init__(option_strings, dest, **kwargs)
        self.new_name = new_name

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"fsjax: {option_string} is deprecated; use {self.new_name}", file=sys.stderr)
        setattr(namespace, self.dest, values)


def add_old_spelling(parser: argparse.ArgumentParser, old: str, new: argparse.Action) -> None:
    """Accept ``old`` (hidden from the help) as a deprecated spelling of the flag ``new``."""
    parser.add_argument(old, action=_OldSpelling, new_name=new.option_strings[0], dest=new.dest,
                        type=new.type, nargs=new.nargs, choices=new.choices,
                        metavar=new.metavar, default=argparse.SUPPRESS, help=argparse.SUPPRESS)
