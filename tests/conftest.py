"""Shared test fixtures: locating ../shared, and the skip-or-fail policy for it and for extras.

Tests that need ../shared (real CamVid frames, the TFLite files) or an optional package (the
dev extra: torch, onnxruntime, jax2onnx, ...) skip with a reason when it is absent, and *fail*
instead when FSJAX_REQUIRE_ASSETS=1 (as CI sets it), so CI cannot silently lose a suite.
"""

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
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "-1")
# XLA's optimisation passes off for the test session and its subprocesses (as Flax's own
# examples test their train loop): compiles take about half as long, and the tests' arrays are
# small enough that the slower code does not matter. Benchmarks and users keep them on.
os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")
# And XLA:CPU's loop emitters instead of its MLIR fusion emitters: they compile a train step
# 2-3x faster on one core (the MLIR emitters compile fusions in parallel threads, which a
# worker per core cannot use). `fsjax demo` (tests/test_demo.py) keeps the passes on.
TEST_XLA_FLAGS = "--xla_cpu_use_fusion_emitters=false"
# And each program's machine code generated in one piece rather than split for parallel
# threads: with the passes off, a train step's compile takes 12-21 % less CPU. (The demo's
# test drops it: with the passes on, it cost the demo 3 % more CPU and 20 % more wall time.)
ONE_PIECE_CODEGEN_FLAG = "--xla_cpu_parallel_codegen_split_count=1"
if "xla_cpu_use_fusion_emitters" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (f"{os.environ.get('XLA_FLAGS', '')} {TEST_XLA_FLAGS} "
                               f"{ONE_PIECE_CODEGEN_FLAG}").strip()


# The collector as fsjax's commands tune it (fsjax.collector): the workers trace for minutes.
from fsjax import collector  # noqa: E402 (after the environment above: it imports no jax)

collector.tune()


# Compile time per test (`--compile-report N`): JAX's tracing, lowering and XLA compile
# events, summed over each test's setup, call and teardown in the test's own process (the
# subprocesses a test starts compile on their own and are not counted).
_COMPILE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration",
                   "/jax/core/compile/jaxpr_to_mlir_module_duration",
                   "/jax/core/compile/backend_compile_duration")
_compile_seconds = [0.0]
_programs = [0, 0]  # backend compiles, of them answered by the persistent cache


def pytest_addoption(parser):
    parser.addoption("--compile-report", type=int, default=0, metavar="N",
                     help="list the N slowest tests: total seconds and, of them, JAX compile seconds")


def pytest_configure(config):
    # xdist sorts the files by their number of tests unless told not to, which would put the
    # one-test demo file last; keep the order of pytest_collection_modifyitems below.
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False
    if config.getoption("--compile-report"):
        import jax.monitoring

        def count(event, duration, **_):
            if event in _COMPILE_EVENTS:
                _compile_seconds[0] += duration
            if event == _COMPILE_EVENTS[-1]:
                _programs[0] += 1

        def hit(event, **_):
            if event == "/jax/compilation_cache/cache_hits":
                _programs[1] += 1

        jax.monitoring.register_event_duration_secs_listener(count)
        jax.monitoring.register_event_listener(hit)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    if item.config.getoption("--compile-report"):
        report = outcome.get_result()
        report.user_properties.append(("compile_s", _compile_seconds[0]))
        report.user_properties.append(("programs", tuple(_programs)))
        _compile_seconds[0] = 0.0
        _programs[:] = [0, 0]


def _compile_report(terminalreporter, count: int) -> None:
    totals = {}
    for reports in terminalreporter.stats.values():
        for report in reports:
            if getattr(report, "when", None) not in ("setup", "call", "teardown"):
                continue
            total, compile_s, programs, hits = totals.get(report.nodeid, (0.0, 0.0, 0, 0))
            properties = dict(report.user_properties)
            new_programs, new_hits = properties.get("programs", (0, 0))
            totals[report.nodeid] = (total + report.duration,
                                     compile_s + properties.get("compile_s", 0.0),
                                     programs + new_programs, hits + new_hits)
    slowest = sorted(totals.items(), key=lambda item: -item[1][0])[:count]
    terminalreporter.write_sep("=", f"slowest {len(slowest)} tests: total s, of it JAX compile s, "
                                    f"programs, of them from the persistent cache")
    for nodeid, (total, compile_s, programs, hits) in slowest:
        terminalreporter.write_line(f"{total:8.1f} {compile_s:8.1f} {programs:6d} {hits:6d}  {nodeid}")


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
    if terminalreporter.config.getoption("--compile-report"):
        _compile_report(terminalreporter, terminalreporter.config.getoption("--compile-report"))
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


@pytest.fixture(autouse=True)
def _environment_restored():
    """Each test leaves os.environ as it found it: a variable that a command sets for the rest
    of its process (``fsjax --kernels`` sets $FSJAX_KERNELS) must not reach later tests in the
    worker or the subprocesses they start (with XLA's own kernels the demo's first 6 training
    steps took 144 s instead of 27 s)."""
    before = dict(os.environ)
    yield
    if os.environ != before:
        os.environ.clear()
        os.environ.update(before)


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """One small trained run for the whole test session (read-only: copy it to change it):
    tests/helpers.SMALL trained 2 steps on rendered scenes, as `fsjax train --out` leaves it.
    ``.folder``, ``.data`` (its training scenes, 96x72), ``.variables`` (the trained ones)."""
    from types import SimpleNamespace

    from fsjax import train
    from fsjax.config import TrainConfig
    from fsjax.data.batches import prepare
    from fsjax.data.spec import load_dataset
    from helpers import SMALL

    data = load_dataset("synthetic:?n=8&width=96&height=72", "train")
    images, labels = prepare(data, SMALL.size)
    config = TrainConfig(epochs=1, samples_per_epoch=8, batch_size=4, augment=False)
    folder = tmp_path_factory.mktemp("tiny-run") / "run"
    result = train.fit(SMALL, config, images, labels, folder, progress=False)
    variables = {"params": result.state.params, "batch_stats": result.state.batch_stats}
    return SimpleNamespace(folder=folder, data=data, config=SMALL, variables=variables)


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
_SLOW_FIRST = ("test_distributed.py", "test_demo.py", "test_bench.py", "test_faults.py",
               "test_experiments.py", "test_model.py", "test_train.py", "test_recipe_train.py",
               "test_runtime.py", "test_few_shot.py")


def pytest_collection_modifyitems(session, config, items):
    def rank(item):
        name = item.path.name
        return _SLOW_FIRST.index(name) if name in _SLOW_FIRST else len(_SLOW_FIRST)

    items.sort(key=rank)  # stable: the order within and among the other files is kept
