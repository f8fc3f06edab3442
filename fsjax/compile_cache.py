"""JAX's persistent compilation cache for long-running commands (``fsjax ros2``), and a count of
its hits, so that a restarted process runs its first frame without compiling again.

The folder: ``$JAX_COMPILATION_CACHE_DIR`` when set (JAX reads it itself), else ``jax/`` under
``$FSJAX_CACHE`` (default ``~/.cache/fsjax``; ``off`` disables both caches). Call
:func:`enable` before the first compile: JAX decides once per process whether to use it.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

import jax
import jax.monitoring

from fsjax.data.decode import cache_dir

REQUESTS = "/jax/compilation_cache/compile_requests_use_cache"
HITS = "/jax/compilation_cache/cache_hits"
_counts = {REQUESTS: 0, HITS: 0}
_lock = threading.Lock()
_listening = [False]


def _count(event: str, **_) -> None:
    if event in _counts:
        with _lock:
            _counts[event] += 1


def enable() -> Path | None:
    """Turn the persistent cache on (every program, however fast it compiled); its folder, or
    None when ``$FSJAX_CACHE`` is off."""
    if not _listening[0]:
        jax.monitoring.register_event_listener(_count)
        _listening[0] = True
    folder = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    if folder:
        path = Path(folder)
    else:
        root = cache_dir()
        if root is None:
            return None
        path = root / "jax"
        jax.config.update("jax_compilation_cache_dir", str(path))
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    return path


def counts() -> tuple[int, int]:
    """(programs looked up in the cache, found there) so far in this process."""
    with _lock:
        return _counts[REQUESTS], _counts[HITS]


def describe(before: tuple[int, int], after: tuple[int, int], enabled: bool = True) -> str:
    """"from cache: yes|no|partly (...)" for the compiles between two :func:`counts`."""
    requests, hits = after[0] - before[0], after[1] - before[1]
    if not enabled:
        return "from cache: no (the cache is off)"
    if requests == 0:
        return "from cache: yes (all programs already in memory)"
    flag = "yes" if hits == requests else "no" if hits == 0 else "partly"
    return f"from cache: {flag} ({hits} of {requests} programs)"
