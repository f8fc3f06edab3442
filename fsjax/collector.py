"""Python's garbage collector, tuned for processes that trace JAX programs.

Tracing a network allocates millions of short-lived objects. With the interpreter's default
thresholds (700, 10, 10) the collector runs thousands of times per trace, and its oldest-
generation passes walk every object that jax, flax and the rest imported. Collecting less
often frees the same garbage a little later, for about 5 % less CPU in the test suite
(RESULTS `tests`).
"""

from __future__ import annotations

import gc

THRESHOLDS = (100_000, 50, 1000)  # allocations before a young pass; young, middle passes before the next


def tune() -> None:
    """Collect less often; for processes fsjax runs (its commands, the test session)."""
    gc.set_threshold(*THRESHOLDS)
