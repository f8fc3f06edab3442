"""Shared test fixtures: locating ../shared, and the skip-or-fail policy for it and for extras.

Tests that need ../shared (real CamVid frames, the TFLite files) or an optional package (the
dev extra: torch, onnxruntime, jax2onnx, ...) skip with a reason when it is absent, and *fail*
instead when FSJAX_REQUIRE_ASSETS=1 (as CI sets it), so CI cannot silently lose a suite.
"""

import contextlib
import importlib
import os
import shutil
import tempfile
from pathlib import Path

import pytest

# One persistent XLA compilation cache for the whole session, shared with the subprocesses the
# tests start (they inherit the environment): many tests build the same small networks afresh,
# and XLA:CPU compiles dominate the suite's time. It starts empty each session (no stale entries
# between versions) unless JAX_COMPILATION_CACHE_DIR is already set. Set before jax is imported.
_SESSION_CACHE = None
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _SESSION_CACHE = tempfile.mkdtemp(prefix="fsjax-test-xla-cache-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _SESSION_CACHE
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")


def pytest_sessionfinish(session, exitstatus):
    if _SESSION_CACHE:
        shutil.rmtree(_SESSION_CACHE, ignore_errors=True)
    # Under FSJAX_REQUIRE_ASSETS=1 (CI) a skipped test fails the run, whatever skipped it: a
    # passing CI run then means every test ran. xdist workers report to the controller.
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    if (os.environ.get("FSJAX_REQUIRE_ASSETS") == "1" and reporter is not None
            and reporter.stats.get("skipped") and session.exitstatus == pytest.ExitCode.OK):
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


def pytest_terminal_summary(terminalreporter):
    skipped = terminalreporter.stats.get("skipped", [])
    if os.environ.get("FSJAX_REQUIRE_ASSETS") == "1" and skipped:
        terminalreporter.write_line(f"FSJAX_REQUIRE_ASSETS=1: {len(skipped)} test(s) skipped, so this "
                                    f"run fails (CI must run every test):", red=True)
        for report in skipped:
            reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else report.longrepr
            terminalreporter.write_line(f"  {report.nodeid}: {reason}")


SHARED_DIR = Path(__file__).resolve().parents[1].parent / "shared"


def _missing(message: str):
    """Skip, or fail when FSJAX_REQUIRE_ASSETS=1 (CI: nothing may be silently left out)."""
    if os.environ.get("FSJAX_REQUIRE_ASSETS") == "1":
        pytest.fail(message + " and FSJAX_REQUIRE_ASSETS=1 is set")
    pytest.skip(message)


def require_shared(*relative: str) -> Path:
    """Path to ../shared (or a file/folder in it); skip, or fail under FSJAX_REQUIRE_ASSETS=1."""
    path = SHARED_DIR.joinpath(*relative)
    if path.exists():
        return path
    _missing(f"needs {path} (the project's ../shared folder)")


def require_module(name: str, extra: str = "dev"):
    """The imported module ``name`` (an optional dependency); skip when it is not installed, or
    fail under FSJAX_REQUIRE_ASSETS=1. Replaces ``pytest.importorskip``, which always skips."""
    try:
        return importlib.import_module(name)
    except ImportError as error:
        _missing(f"needs {name} (pip install -e \".[{extra}]\"): {error}")


@pytest.fixture
def shared_dir() -> Path:
    return require_shared()


@pytest.fixture
def camvid_dir() -> Path:
    return require_shared("data", "camvid")


@pytest.fixture
def assets_dir() -> Path:
    return require_shared("assets")


# The slowest test files (measured with --durations), scheduled first: with
# `--dist loadfile` each file runs whole on one worker, so starting the long ones early keeps a
# long file from being the last thing left running on one core while the other idles.
_SLOW_FIRST = ("test_distributed.py", "test_train.py", "test_demo.py", "test_faults.py", "test_experiments.py")


def pytest_collection_modifyitems(session, config, items):
    def rank(item):
        name = item.path.name
        return _SLOW_FIRST.index(name) if name in _SLOW_FIRST else len(_SLOW_FIRST)

    items.sort(key=rank)  # stable: the order within and among the other files is kept


@contextlib.contextmanager
def float64_network():
    """fsjax's network computing in float64 (x64 on, the compute dtype patched): the reference
    that float32 gradients are scored against. This network's float32 gradients at
    initialisation are ill-conditioned (batch norm over a few samples amplifies rounding to
    ~1 % per parameter, whichever convolutions compute them), so two float32 forms compared
    with each other say little; each compared with float64 says how far it is from exact."""
    import jax
    import jax.numpy as jnp

    from fsjax import model

    original = model._dtype
    with jax.enable_x64(True):
        model._dtype = lambda config: jnp.float64
        try:
            yield
        finally:
            model._dtype = original
