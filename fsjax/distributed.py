"""Scale-out training on JAX's own SPMD machinery: a data-parallel mesh, shardings, multi-process start.

One mesh axis, ``data``, spans every device of every process. The batch is split along it;
parameters and optimizer state are replicated (or, with ``fsdp``, each leaf split along its
largest dimension that the device count divides). The train step is one *global* jitted
computation with explicit in/out shardings, so XLA inserts the collectives itself: the batch
norm mean, the loss mean and the gradients are over the whole global batch, and a run on N
devices computes what the one-device run computes (up to float summation order).

Multi-process runs (several GPU hosts, a TPU pod, SLURM) call :func:`initialize` first; each
process then draws the same global batch indices and transfers only the rows its own devices
hold (:func:`fsjax.sharding.process_local_batch`), so results do not depend on the process count.
"""

from __future__ import annotations

import os
from typing import Any, Callable

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from fsjax.checks import parse_integer
from fsjax.errors import FsjaxError
from fsjax.sharding import local_rows, process_local_batch  # re-exported, see __all__

DATA = "data"

# Environment read when the flags are not given (JAX itself reads only the first).
ENV_COORDINATOR = "JAX_COORDINATOR_ADDRESS"
ENV_NUM_PROCESSES = "JAX_NUM_PROCESSES"
ENV_PROCESS_ID = "JAX_PROCESS_ID"


def _env_int(name: str) -> int | None:
    text = os.environ.get(name)
    if text is None or text == "":
        return None
    return parse_integer(text, f"environment variable {name}", minimum=0)


def _in_managed_cluster() -> bool:
    """A launcher that jax.distributed detects by itself started several processes."""
    for name in ("SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE"):
        if (_env_int(name) or 1) > 1 and (name != "SLURM_NTASKS" or "SLURM_JOB_ID" in os.environ):
            return True
    return False


def initialize(coordinator: str | None = None, num_processes: int | None = None,
               process_id: int | None = None, force: bool = False,
               timeout_s: int = 300) -> bool:
    """Start ``jax.distributed`` when this is a multi-process run; a no-op otherwise.

    Settings come from the arguments, else from ``JAX_COORDINATOR_ADDRESS``,
    ``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID``, else from JAX's cluster auto-detection
    (SLURM, Open MPI, Kubernetes, Cloud TPU). It initializes when any setting is given, when
    SLURM or Open MPI launched more than one task, or when ``force`` (a TPU pod, where JAX
    finds everything from the TPU metadata). Call it before anything touches a device.

    Returns:
      True when ``jax.distributed`` was initialized.
    """
    if jax.distributed.is_initialized():  # e.g. by the user's own launcher script
        return True
    coordinator = coordinator or os.environ.get(ENV_COORDINATOR) or None
    num_processes = num_processes if num_processes is not None else _env_int(ENV_NUM_PROCESSES)
    process_id = process_id if process_id is not None else _env_int(ENV_PROCESS_ID)
    given = (coordinator, num_processes, process_id)
    if not force and all(v is None for v in given) and not _in_managed_cluster():
        return False
    if num_processes is not None and num_processes < 1:
        raise FsjaxError(f"distributed: field 'num_processes' must be >= 1, got {num_processes}")
    if process_id is not None and num_processes is not None and not 0 <= process_id < num_processes:
        raise FsjaxError(f"distributed: field 'process_id' must be in [0, {num_processes}), "
                         f"got {process_id}")
    if coordinator is not None and ":" not in coordinator:
        raise FsjaxError(f"distributed: field 'coordinator' must be HOST:PORT, got {coordinator!r}")
    try:
        jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                                   process_id=process_id, initialization_timeout=timeout_s)
    except (ValueError, RuntimeError) as error:
        first = str(error).splitlines()[0] if str(error) else type(error).__name__
        raise FsjaxError(f"jax.distributed could not start ({first}); give coordinator HOST:PORT, "
                         f"num_processes N and process_id I (or {ENV_COORDINATOR}, "
                         f"{ENV_NUM_PROCESSES}, {ENV_PROCESS_ID})") from error
    return True


def data_mesh(devices: list | None = None) -> Mesh:
    """A 1-D mesh with axis ``data`` over ``devices`` (default: all devices of all processes).

    Auto axis types (``jax.make_mesh`` now defaults to explicit ones), so jit propagates
    shardings as in plain SPMD code.
    """
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.array(devices), (DATA,))


def describe(mesh: Mesh) -> str:
    """One line: ``mesh data=4 over 4 cpu devices, 1 process (4 local)``."""
    devices = mesh.devices.ravel()
    kinds = sorted({d.platform for d in devices})
    processes = len({d.process_index for d in devices})
    local = sum(d.process_index == jax.process_index() for d in devices)
    return (f"mesh {DATA}={mesh.shape[DATA]} over {devices.size} {'/'.join(kinds)} device"
            f"{'s' if devices.size > 1 else ''}, {processes} process{'es' if processes > 1 else ''} "
            f"({local} local)")


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (batch) axis split over ``data``; the rest whole."""
    return NamedSharding(mesh, P(DATA))


def replicated(mesh: Mesh) -> NamedSharding:
    """A full copy on every device."""
    return NamedSharding(mesh, P())


def check_batch_size(batch_size: int, mesh: Mesh, what: str = "--batch-size") -> None:
    """The global batch must split evenly over the devices."""
    n = mesh.shape[DATA]
    if batch_size % n:
        raise FsjaxError(f"{what} {batch_size} is not divisible by the {n} devices of the mesh; "
                         f"use a multiple of {n}")


def fsdp_spec(shape: tuple[int, ...], num_devices: int) -> P:
    """Split along the largest dimension that ``num_devices`` divides; replicate if none does."""
    candidates = [(size, -axis) for axis, size in enumerate(shape)
                  if size % num_devices == 0 and size >= num_devices]
    if num_devices == 1 or not candidates:
        return P()
    axis = -max(candidates)[1]  # largest size; the first such axis on ties
    return P(*([None] * axis + [DATA]))


def state_shardings(tree: Any, mesh: Mesh, fsdp: bool = False) -> Any:
    """A pytree of shardings like ``tree`` (arrays or ShapeDtypeStructs): replicated, or FSDP."""
    n = mesh.shape[DATA]

    def sharding(leaf):
        shape = np.shape(leaf)
        return NamedSharding(mesh, fsdp_spec(shape, n) if fsdp else P())

    return jax.tree_util.tree_map(sharding, tree)


def put(tree: Any, shardings: Any) -> Any:
    """Place a pytree whose values are the same in every process with ``shardings``.

    One process: ``jax.device_put``. Several: each process builds the shards its own devices
    hold from its (identical) copy.
    """
    if jax.process_count() == 1:
        return jax.device_put(tree, shardings)

    def place(leaf, sharding):
        host = np.asarray(leaf)
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    return jax.tree_util.tree_map(place, tree, shardings)


def to_global(array: np.ndarray, sharding: NamedSharding) -> jax.Array:
    """A host array that every process holds whole -> a global array with ``sharding``."""
    if jax.process_count() == 1:
        return jax.device_put(array, sharding)
    array = np.asarray(array)
    return jax.make_array_from_callback(array.shape, sharding, lambda index: array[index])


def make_confusion_fn(model, mesh: Mesh, variable_shardings: Any) -> Callable:
    """Like :func:`fsjax.evaluate.make_confusion_fn`, sharded over the batch.

    ``(variables, frames (B,H,W,3) uint8 host, labels (B,H,W) uint8 host) -> (2,2,2) int32``
    counts (replicated); B must be a multiple of the device count.
    """
    from fsjax import evaluate  # evaluate sits above this module in the data flow

    predict = evaluate.make_predict_fn(model)
    batch = batch_sharding(mesh)

    def confusion(variables, frames, labels):
        return evaluate.region_confusion(predict(variables, frames), labels)

    jitted = jax.jit(confusion, in_shardings=(variable_shardings, batch, batch),
                     out_shardings=replicated(mesh))

    def run(variables, frames, labels):
        return jitted(variables, to_global(frames, batch), to_global(labels, batch))

    return run


def round_up(value: int, mesh: Mesh) -> int:
    """The least multiple of the device count that is >= ``value``."""
    n = mesh.shape[DATA]
    return -(-value // n) * n


def host_copy(tree: Any) -> Any:
    """Pytree of fully replicated (or fully addressable) arrays -> numpy, in every process."""
    def fetch(leaf):
        if isinstance(leaf, jax.Array) and not leaf.is_fully_addressable:
            if not leaf.is_fully_replicated:
                leaf = jax.jit(lambda x: x, out_shardings=NamedSharding(leaf.sharding.mesh, P()))(leaf)
            return np.asarray(leaf.addressable_data(0))
        return np.asarray(leaf)

    return jax.tree_util.tree_map(fetch, tree)


__all__ = ["DATA", "initialize", "data_mesh", "describe", "batch_sharding", "replicated",
           "check_batch_size", "fsdp_spec", "state_shardings", "put", "local_rows",
           "process_local_batch", "to_global", "make_confusion_fn", "round_up", "host_copy"]
