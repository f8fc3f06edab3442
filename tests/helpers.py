"""What several test modules share: the small network that tests of the training machinery
train, tiny datasets, writing a checkpoint, loading an experiment script, the float64 network.

Tests of the *machinery* (fit, resume, checkpoints, faults, locks, EMA, the CLI, several
devices) train :data:`SMALL`: the same code paths as the paper's network at a fraction of its
compile time. The full network stays where the network itself is under test (pretrained
import, fast forms, peers, export, runtimes).
"""

from __future__ import annotations

import contextlib
import functools
import importlib.util
from pathlib import Path

import numpy as np

from fsjax.config import ModelConfig

REPO = Path(__file__).resolve().parents[1]
EXPERIMENTS = REPO / "experiments"

# The machinery tests' network: width 0.25, one block per MobileNetV2 stage and in the head
# (5 + 1 blocks at the paper's output stride), every branch on; size 32.
SMALL = ModelConfig(size=32, width=0.25, blocks_per_stage=1)
# The command-line flags that build SMALL (`fsjax train ...`).
SMALL_FLAGS = ["--size", "32", "--width", "0.25", "--blocks-per-stage", "1"]


def tiny_dataset(n=6, size=32, seed=0):
    """Frames whose lower part (below a random horizon) is a bright textured floor = free;
    one void pixel per frame."""
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 90, (n, size, size, 3)).astype(np.uint8)
    labels = np.zeros((n, size, size), np.uint8)
    for i in range(n):
        row = int(rng.integers(size // 4, 3 * size // 4))
        images[i, row:] = rng.integers(160, 255, (size - row, size, 3))
        labels[i, row:] = 1
    labels[:, 0, 0] = 255
    return images, labels


def random_variables(config: ModelConfig, seed: int = 0, noise: float = 0.05,
                     stats_noise: float = 0.0) -> dict:
    """Initial variables moved off the initialisation by Gaussian ``noise`` (parameters) and
    ``stats_noise`` (batch-norm statistics, kept positive), as numpy float32."""
    import jax

    from fsjax import model

    initial = model.init_variables(config, jax.random.PRNGKey(seed))
    rng = np.random.default_rng(seed)
    params = jax.tree_util.tree_map(
        lambda x: np.asarray(x) + (noise * rng.standard_normal(x.shape)).astype(np.float32), initial["params"])
    stats = jax.tree_util.tree_map(
        lambda x: np.abs(np.asarray(x) + stats_noise * rng.standard_normal(x.shape)).astype(np.float32)
        if stats_noise else np.asarray(x, np.float32), initial["batch_stats"])
    return {"params": params, "batch_stats": stats}


def drawn_variables(config: ModelConfig, seed: int = 0) -> dict:
    """Variables of ``config``'s shapes drawn with NumPy, as numpy float32, with no
    initialisation program to compile (4-5 s for the full network): kernels N(0, 2/fan-in),
    batch-norm scales 1 +- 0.05, biases +- 0.05, running means +- 0.2 and variances |1 +- 0.2|.
    For tests that compare two implementations of one function at arbitrary weights."""
    import jax

    from fsjax import model

    rng = np.random.default_rng(seed)

    def draw(path, leaf):
        name, shape = path[-1].key, leaf.shape
        if name == "kernel":
            value = rng.standard_normal(shape) * np.sqrt(2.0 / np.prod(shape[:-1]))  # He
        elif name in ("scale", "var"):
            value = np.abs(1.0 + (0.05 if name == "scale" else 0.2) * rng.standard_normal(shape))
        else:  # bias, mean
            value = (0.05 if name == "bias" else 0.2) * rng.standard_normal(shape)
        return value.astype(np.float32)

    return jax.tree_util.tree_map_with_path(draw, model.abstract_variables(config))


def jitted_apply(net, **bound):
    """``net.apply`` jitted, with keyword arguments ``bound`` (``train``, ``mutable`` ...) fixed:
    one compiled program, where Flax run eagerly compiles one per operation."""
    import jax

    return jax.jit(functools.partial(net.apply, **bound))


def write_checkpoint(folder: Path, config: ModelConfig, variables: dict, step: int = 1) -> Path:
    """A `fsjax train --out` folder holding ``variables`` at ``step``."""
    from fsjax import checkpoint

    return checkpoint.write_model(Path(folder), config, variables, step)


def load_experiment(name: str):
    """The script ``experiments/<name>.py``, freshly loaded as a module."""
    spec = importlib.util.spec_from_file_location(f"experiments_{name}", EXPERIMENTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# XLA's own transposed convolution (the plain network, ``kernels="xla"``, that the fast forms are
# scored against) compiles to a naive loop when XLA's backend optimisation is off, as the test
# session compiles (tests/conftest.py): 1.6 s per 64x64 frame, 99 % of the plain network's time.
# Its float32 programs compile at backend level 1 instead (RESULTS `tests`); float64 ones stay
# at level 0, where the plain and the fast network's gradients agree to 1.6e-13 (at level 1,
# 3.9e-8: the last biases' nearly cancelling sums over every pixel, summed in another order,
# move past the fast-forms test's 1e-8 bound).
PLAIN_NETWORK_COMPILER_OPTIONS = {"xla_backend_optimization_level": 1}


def jit_plain(fn, **kwargs):
    """``jax.jit(fn)`` for a float32 program that runs the plain network (XLA's own convolutions)."""
    import jax

    return jax.jit(fn, compiler_options=PLAIN_NETWORK_COMPILER_OPTIONS, **kwargs)


@contextlib.contextmanager
def float64_network():
    """fsjax's network computing in float64 (x64 on, the compute dtype patched): the reference
    that float32 results are scored against. This network's float32 gradients at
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
