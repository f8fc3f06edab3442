"""The number rules that configs, loaders, option strings and flags share.

Each check returns the value (as ``int`` or ``float``) or raises :class:`FsjaxError` as
``"<subject> must be <rule>, got <value>"``; the subject names the field (``"prepare: field
'size'"``, ``"nyu: option 'n'"``), or is empty where the caller adds it (argparse puts the flag
in front).
"""

from __future__ import annotations

import math
import numbers

from fsjax.errors import FsjaxError


def integer_rule(minimum: int) -> str:
    """How a rule for whole numbers reads: "a positive integer", "an integer >= 0", ..."""
    return "a positive integer" if minimum == 1 else f"an integer >= {minimum}"


def _fail(subject: str, rule: str, value) -> FsjaxError:
    return FsjaxError(f"{subject + ' ' if subject else ''}must be {rule}, got {value!r}")


def check_integer(value, subject: str, minimum: int = 1) -> int:
    """``value`` as an ``int`` when it is a whole number (Python or NumPy, not a bool) of at
    least ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise _fail(subject, integer_rule(minimum), value)
    return int(value)


def parse_integer(text: str, subject: str, minimum: int = 1) -> int:
    """``text`` (a flag's or an option's string) as an ``int`` of at least ``minimum``."""
    try:
        value = int(text)
    except (TypeError, ValueError):
        value = None
    if value is None or value < minimum:
        raise _fail(subject, integer_rule(minimum), text)
    return value


def _positive(value: float) -> bool:
    return value > 0 and math.isfinite(value)


def check_positive(value, subject: str) -> float:
    """``value`` as a ``float`` when it is a finite number greater than 0 (not a bool)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not _positive(value):
        raise _fail(subject, "a positive number", value)
    return float(value)


def parse_positive(text: str, subject: str) -> float:
    """``text`` as a finite ``float`` greater than 0."""
    try:
        value = float(text)
    except (TypeError, ValueError):
        value = None
    if value is None or not _positive(value):
        raise _fail(subject, "a positive number", text)
    return value


SHARE_RULE = "a share in (0, 1]"


def _share(value: float) -> bool:
    return 0 < value <= 1


def check_share(value, subject: str) -> float:
    """``value`` as a ``float`` in (0, 1] (not a bool): a share of which some is kept."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not _share(value):
        raise _fail(subject, SHARE_RULE, value)
    return float(value)


def parse_share(text: str, subject: str) -> float:
    """``text`` (a flag's string) as a ``float`` in (0, 1]."""
    try:
        value = float(text)
    except (TypeError, ValueError):
        value = None
    if value is None or not _share(value):
        raise _fail(subject, SHARE_RULE, text)
    return value


def parse_fraction(text: str, subject: str) -> float:
    """``text`` (an option's string) as a ``float`` from 0 to 1."""
    try:
        value = float(text)
    except (TypeError, ValueError):
        value = math.nan
    if not 0.0 <= value <= 1.0:
        raise _fail(subject, "a number from 0 to 1", text)
    return value
