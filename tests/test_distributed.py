"""Data-parallel training: 4 devices = 1 device, 2 processes train together, checkpoints move.

At the real learning rate (6e-4, 5 steps, :func:`test_each_step_on_four_devices_equals_one`):
from the same state, one step of the data-parallel and of the FSDP train step equals the
one-device step, leaf by leaf: in float64 in loss, gradients, batch-norm statistics and
parameter updates; in float32 in loss and batch-norm statistics as closely as the one-device
float32 step is to float64.
The free-running runs below check the rest of the machinery (batches, validation,
checkpoints, several processes) at the small rate explained next.

Each device count is a subprocess (tests/distributed_worker.py), since XLA's host device count
is fixed when jax is imported; the one-device runs go inside the 4-device processes. All runs:
the small network of tests/helpers.py (size 32, aux input), augmentation on, global batch 8,
3 steps, validation at the end; they share the test run's persistent compilation cache.

Why the learning rate here is 1e-6: Adam's first step is sign descent, ``lr * g / (|g| + eps)``,
so gradient elements that are zero up to float noise (biases feeding a batch norm, dead units)
move by +-lr in a direction that the summation order decides. Two correct runs can then agree
on parameters within 1e-5 only if ``lr * steps < 1e-5``. The gradients themselves are checked
through Adam's moments (``mu`` sums the gradients of the 3 steps), relative to each leaf's size,
along with the batch-norm statistics, the per-step loss and the validation mIoU — all of which a
per-device batch norm, a missing gradient all-reduce or a wrongly assembled batch would break.
"""

import functools
import json
import os
import re
import socket
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

WORKER = Path(__file__).with_name("distributed_worker.py")
TIMEOUT_S = 900  # a hang fails the test instead of blocking CI
COMMON = {"lr": 1e-6, "augment": True}
REL = 1e-5  # parameters, batch-norm statistics, per-step loss
GRAD_REL = 1e-2  # gradients (Adam moments), of their largest element; measured: 1e-4 to 1.5e-3


def _env(devices: int) -> dict:
    env = dict(os.environ)  # with conftest's XLA compilation cache
    env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={devices}"
    env["JAX_PLATFORMS"] = "cpu"
    for name in [k for k in env if k.startswith(("SLURM_", "OMPI_")) or k.startswith("JAX_COORD")]:
        del env[name]  # a test run inside a SLURM job must not become a cluster run
    return env


def _expendable() -> None:
    # If memory runs out, the kernel should kill a test worker before anything else.
    try:
        Path("/proc/self/oom_score_adj").write_text("1000")
    except OSError:
        pass


def _start(spec: dict, devices: int) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(WORKER), json.dumps(dict(COMMON, **spec))],
                            env=_env(devices), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, preexec_fn=_expendable)


def _finish(processes: list[subprocess.Popen]) -> None:
    try:
        outputs = [p.communicate(timeout=TIMEOUT_S)[0] for p in processes]
    finally:
        for p in processes:
            if p.poll() is None:
                p.kill()
    for p, output in zip(processes, outputs):
        assert p.returncode == 0, f"worker failed ({p.returncode}):\n{output[-4000:]}"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Uninterrupted runs: 1 device, the step-by-step replay (:func:`replayed`), 4 devices, then
    the runs resumed at step 2 on the other device count (one process with 4 devices), and 2
    processes x 2 devices."""
    root = tmp_path_factory.mktemp("distributed")
    one = {"out": str(root / "one"), "dump": str(root / "one.npz"), "mesh": False}
    replay = {"out": str(root / "unused"), "dump": str(root / "replay.npz"), "mesh": True,
              "replay": True, "steps": 5, "lr": 6e-4}
    resumed = [{"out": str(root / name), "from_step_2": str(root / source), "resume": True,
                "dump": str(root / f"{name}.npz"), "restored_dump": str(root / f"{name}-restored.npz"),
                "mesh": devices == 4} for source, name, devices in RESUMED]
    _finish([_start({"out": str(root / "four"), "dump": str(root / "four.npz"), "mesh": True,
                     "first": [one, replay], "then": resumed}, 4)])
    port = _free_port()
    _finish([_start({"out": str(root / "two"), "dump": str(root / f"two-{i}.npz"), "mesh": True,
                     "coordinator": f"localhost:{port}", "num_processes": 2, "process_id": i},
                    2) for i in range(2)])
    loaded = {name: dict(np.load(root / f"{name}.npz")) for name in ("one", "four", "two-0", "two-1")}
    return root, loaded


# Saved on one device count, resumed at step 2 on the other: (source run, resumed run, devices).
RESUMED = (("four", "four-to-one", 1), ("one", "one-to-four", 4))


# Step by step at lr 6e-4 (tests/distributed_worker.py's replay), per leaf, relative to the
# leaf's own scale (L2), each step measured against the exact (float64) one-device step from
# the same state. A per-device batch norm, a missing or doubled gradient all-reduce or a lost
# shard of the batch is off by 1e-1 or more.
# In float64 the data-parallel and FSDP steps must be within EXACT_REL of it in every category:
# what remains is float64 rounding amplified by batch norm and the loss's float32 arithmetic
# (measured: 2e-6 in the parameter updates, 5e-7 in the loss, 2e-8 in the gradients).
# In float32 the steps differ from it by summation order, which differs with the CPU, the device
# count and the sharding; batch norm over 8 samples amplifies that rounding. There the
# one-device float32 step sets the bound for the forward quantities (FORWARD): the sharded steps
# must be within STEP_FACTOR times its worst error (+ STEP_FLOOR, float32's own resolution).
# float32 gradients are not compared: a pre-activation that summation order puts on the other
# side of a ReLU6 kink changes a gradient discontinuously and the loss not at all (RESULTS
# `tests`: one step of five off by 3e-2 in one leaf, the loss equal to 2e-7); float64's
# rounding is 1e-9 of float32's, too small to move a pre-activation across a kink.
EXACT_REL = 1e-5
STEP_FACTOR = 4.0
STEP_FLOOR = 1e-6
CATEGORIES = ("loss", "grad_norm", "grads", "batch_stats", "params")
FORWARD = ("loss", "batch_stats")
# Biases of the batch norms that feed the residual stream: every consumer of that stream is a
# 1x1 convolution followed by a batch norm, which removes a per-channel constant, so their
# gradient is analytically zero and holds only float noise (|g| < 1e-6 of the largest).
NOISE_LEAF = re.compile(r"\['project'\]\['bn'\]\['bias'\]$")
# A running mean whose input is analytically zero-mean (a 1x1 convolution of a batch norm's
# output) holds float noise; below this it is not compared.
NOISE_MEAN = 1e-5


@pytest.fixture(scope="module")
def replayed(runs):
    """The replay's dump (made in the 4-device process of :func:`runs`)."""
    root, _ = runs
    return dict(np.load(root / "replay.npz"))


def step_errors(dump: dict, name: str, steps: int = 5) -> dict:
    """The worst error of train step ``name`` ("one", "mesh", "fsdp", or "mesh64" and "fsdp64"
    in float64) from the exact step, per category, over the steps and leaves.

    ``dump`` holds, per step and leaf, [|exact value|, |difference|, max |exact value|] (L2
    norms; parameters: the step's update), from distributed_worker.leaf_errors."""
    assert int(dump["devices"]) == 4
    keys = sorted(key.split(" ", 2)[2] for key in dump if key.startswith(f"1 {name} ['"))
    largest = max(dump[f"{k} {name} {key}"][2] for k in range(1, steps + 1) for key in keys
                  if key.startswith("['grads']"))
    noise = {key.split("]", 1)[1] for key in keys if key.startswith("['grads']")
             and max(dump[f"{k} {name} {key}"][2] for k in range(1, steps + 1)) < 1e-6 * largest}
    assert noise and all(NOISE_LEAF.search(key) for key in noise), sorted(noise)[:5]
    worst = dict.fromkeys(CATEGORIES, 0.0)
    for k in range(1, steps + 1):
        (loss, norm), (other_loss, other_norm) = (dump[f"{k} {n} loss_grad_norm"] for n in ("exact", name))
        worst["loss"] = max(worst["loss"], abs(other_loss / loss - 1))
        worst["grad_norm"] = max(worst["grad_norm"], abs(other_norm / norm - 1))
        for key in keys:
            collection, leaf = key.split("]", 1)
            size, difference, largest_element = dump[f"{k} {name} {key}"]
            if collection == "['batch_stats'" and largest_element < NOISE_MEAN:
                continue
            if collection != "['batch_stats'" and leaf in noise:
                continue
            what = collection.strip("['")
            worst[what] = max(worst[what], difference / max(size, 1e-30))
    return worst


def assert_same_steps(dump: dict, name: str) -> dict:
    """Each step of train step ``name`` equals the one-device step: in float64 within
    EXACT_REL, in float32 (forward quantities) as closely as the one-device float32 step."""
    exact = step_errors(dump, f"{name}64")
    reference, worst = step_errors(dump, "one"), step_errors(dump, name)
    print(name, "float64:", {k: f"{v:.2g}" for k, v in exact.items()},
          "float32:", {k: f"{v:.2g}" for k, v in worst.items()},
          "one device float32:", {k: f"{v:.2g}" for k, v in reference.items()})
    for what in CATEGORIES:
        assert exact[what] <= EXACT_REL, (f"{what}: {name} in float64 is {exact[what]:.3g} from "
                                          f"the one-device float64 step")
    for what in FORWARD:
        bound = STEP_FACTOR * reference[what] + STEP_FLOOR
        assert worst[what] <= bound, (f"{what}: {name} is {worst[what]:.3g} from the exact step, "
                                      f"the one-device float32 step {reference[what]:.3g}")
    return worst


def test_each_step_on_four_devices_equals_one(replayed):
    assert_same_steps(replayed, "mesh")


def test_each_fsdp_step_equals_one_device(replayed):
    assert_same_steps(replayed, "fsdp")


def _category(key: str) -> str:
    """Leaves compared on a common scale: params, each batch-norm statistic, each Adam moment."""
    if key.startswith("['batch_stats']"):
        return "batch_stats " + key.rsplit("[", 1)[-1]
    for part in (".mu", ".nu", ".count"):
        if part in key:
            return "adam " + part
    return key.split("]", 1)[0] + "]"


@functools.lru_cache(maxsize=1)
def state_keys() -> frozenset:
    """The leaves a worker dumps of its train state: params, batch stats, optimizer state."""
    import jax

    from fsjax import train
    from fsjax.config import TrainConfig
    from helpers import SMALL

    state = jax.eval_shape(lambda: train.state_tree(train.create_train_state(SMALL, TrainConfig())))
    return frozenset(jax.tree_util.keystr(path) for path, _ in jax.tree_util.tree_leaves_with_path(
        {name: state[name] for name in ("params", "batch_stats", "opt_state")}))


def assert_same_training(a: dict, b: dict) -> dict:
    """Equal within float error: losses, gradients (Adam moments), batch stats, parameters.

    Parameters: absolute 1e-5. Statistics: 1e-5 of the largest magnitude in their category (a
    leaf that is analytically zero, e.g. the mean of a channel right after a batch norm, holds
    only float noise, so a per-leaf relative test would compare noise). Gradients: 1e-2 of
    their largest element, as the early layers' gradients come through batch norms (variance
    as E[x^2] - E[x]^2) and sums whose order depends on the device and process count
    (observed: 1e-4 on 4 devices, 1.5e-3 on 2 processes with gloo; a per-device batch norm or
    a missing all-reduce is off by 1e-1 or more). The gradient norm: relative 1e-2 too, as a
    ReLU6 kink crossed by float noise moves it (observed: 1.2e-3). Returns the worst error /
    tolerance per category.
    """
    np.testing.assert_allclose(a["loss_grad_norm"][:, 0], b["loss_grad_norm"][:, 0], rtol=REL)
    np.testing.assert_allclose(a["loss_grad_norm"][:, 1], b["loss_grad_norm"][:, 1], rtol=GRAD_REL)
    assert float(a["miou"]) == pytest.approx(float(b["miou"]), abs=1e-4)
    assert int(a["step"]) == int(b["step"])
    keys = [key for key in a if key.startswith("['")]
    assert set(keys) == {key for key in b if key.startswith("['")} == state_keys()
    scale = {}
    for key in keys:
        category = _category(key)
        size = max(np.abs(a[key]).max(initial=0), np.abs(b[key]).max(initial=0))
        scale[category] = max(scale.get(category, 0.0), float(size))
    worst = {}
    for key in keys:
        category = _category(key)
        relative = GRAD_REL if category.startswith("adam") else REL
        tolerance = REL if category == "['params']" else relative * max(scale[category], 1e-30)
        error = float(np.abs(a[key].astype(np.float64) - b[key]).max(initial=0))
        worst[category] = max(worst.get(category, 0.0), error / tolerance)
        assert error <= tolerance, f"{key}: differs by {error:.3g} > {tolerance:.3g}"
    print("worst error / tolerance:", {k: round(v, 4) for k, v in sorted(worst.items())})
    return worst


def test_four_devices_train_as_one(runs):
    _, loaded = runs
    one, four = loaded["one"], loaded["four"]
    assert int(one["devices"]) == 1 and int(four["devices"]) == 4
    assert len(one["loss_grad_norm"]) == 3
    assert_same_training(one, four)


def test_two_processes_train_together(runs):
    _, loaded = runs
    first, second = loaded["two-0"], loaded["two-1"]
    assert int(first["devices"]) == 4 and int(first["local_devices"]) == 2
    for key in first:  # replicated results: the very same numbers in both processes
        np.testing.assert_array_equal(first[key], second[key], err_msg=key)
    assert_same_training(loaded["one"], first)


def test_two_process_checkpoint_evaluates_on_one_device(runs, tmp_path):
    """`fsjax eval` in a plain one-device process reads the 2-process run's checkpoint and
    scores the validation frames as the run itself did at its last step."""
    import cv2

    from distributed_worker import validation_set

    root, loaded = runs
    frames, labels = validation_set()
    (tmp_path / "images").mkdir()
    (tmp_path / "masks").mkdir()
    for i, (frame, label) in enumerate(zip(frames, labels)):
        cv2.imwrite(str(tmp_path / "images" / f"{i}.png"), frame[..., ::-1])
        cv2.imwrite(str(tmp_path / "masks" / f"{i}.png"), label * 255)
    env = _env(1)
    env["PYTHONPATH"] = os.pathsep.join([str(WORKER.parents[1]), env.get("PYTHONPATH", "")])
    done = subprocess.run([sys.executable, "-m", "fsjax.cli", "eval", "--checkpoint", str(root / "two"),
                           "--data", f"folder:{tmp_path}", "--json"], env=env, capture_output=True,
                          text=True, timeout=TIMEOUT_S)
    assert done.returncode == 0, done.stderr[-3000:]
    metrics = json.loads(done.stdout.strip().splitlines()[-1])
    assert metrics["n_images"] == 3
    assert metrics["miou"] == pytest.approx(float(loaded["two-0"]["miou"]), abs=1e-4)


def _path(key: str) -> str:
    """``"['opt_state'][0].mu['x']"`` and ``"['opt_state']['0']['mu']['x']"`` -> ``opt_state/0/mu/x``."""
    return re.sub(r"[\[\]'.]+", "/", key).strip("/")


def test_checkpoints_restore_across_device_counts(runs):
    """Saved on 4 devices, resumed on 1 at step 2 (and the reverse): the same step 3."""
    import jax

    from fsjax import checkpoint

    root, loaded = runs
    for source, name, devices in RESUMED:
        # the restored step-2 state is the saved one, bit for bit, placed on this device count
        restored = dict(np.load(root / f"{name}-restored.npz"))
        assert list(restored.pop("device_spans")) == [devices]
        with checkpoint.manager(root / source / checkpoint.LAST, keep=5, read_only=True) as mngr:
            saved = checkpoint.read_state(mngr, 2)
        saved = {_path(jax.tree_util.keystr(p)): np.asarray(v)
                 for p, v in jax.tree_util.tree_leaves_with_path(saved)}
        restored = {_path(key): value for key, value in restored.items()}
        assert set(saved) == set(restored) and int(restored["step"]) == 2
        for key in saved:
            np.testing.assert_array_equal(saved[key], restored[key], err_msg=key)
        # and training goes on from there as the uninterrupted run did
        resumed = dict(np.load(root / f"{name}.npz"))
        assert len(resumed["loss_grad_norm"]) == 1  # only step 3 ran
        uninterrupted = dict(loaded[source])
        uninterrupted["loss_grad_norm"] = uninterrupted["loss_grad_norm"][2:]
        assert_same_training(uninterrupted, resumed)


def test_mesh_shardings_and_batch_checks():
    """In-process (one device): shardings, FSDP specs, the batch-size check, env handling."""
    from jax.sharding import PartitionSpec as P

    from fsjax import distributed
    from fsjax.errors import FsjaxError

    assert distributed.fsdp_spec((3, 3, 16, 96), 4) == P(None, None, None, "data")
    assert distributed.fsdp_spec((64, 3), 4) == P("data")
    assert distributed.fsdp_spec((3, 3), 4) == P()
    assert distributed.fsdp_spec((), 4) == P()
    mesh = distributed.data_mesh()
    assert "mesh data=1" in distributed.describe(mesh)
    distributed.check_batch_size(8, mesh)
    with pytest.raises(FsjaxError, match="not divisible by the 4 devices"):
        distributed.check_batch_size(6, SimpleNamespace(shape={"data": 4}))
    with pytest.raises(FsjaxError, match="'coordinator'"):
        distributed.initialize(coordinator="nohostport", num_processes=2, process_id=0)
    with pytest.raises(FsjaxError, match="'process_id'"):
        distributed.initialize(coordinator="localhost:1", num_processes=2, process_id=5)
    assert distributed.initialize() is False  # nothing asks for several processes
