"""Python's garbage collector, tuned for processes that trace JAX programs.

Tracing a network allocates millions of short-lived objects. With the interpreter's default
thresholds (700, 10, 10) the collector runs thousands of times per trace, and its oldest-
generation passes walk every object that jax, flax and the rest imported. Collecting less
often frees the same garbage a little later, for about 5 % less CPU in the test suite
(RESULTS `tests`).
"""

from __future__ import annotations

import gc

# (allocations before a youngest-generation pass, such passes before a middle one, middle
# passes before an oldest one); the interpreter's own are (700, 10, 10)
THRESHOLDS = (100_000, 50, 1000)


def tune() -> None:
    """Collect less often; for processes fsjax runs (its commands, the test session)."""
    gc.set_threshold(*THRESHOLDS)
