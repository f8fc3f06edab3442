"""One small training run in its own process, for tests/test_distributed.py.

XLA's host device count must be set before jax is imported, so each device count (and each
process of a ``jax.distributed`` run) needs its own interpreter. Usage::

    XLA_FLAGS=--xla_force_host_platform_device_count=4 python tests/distributed_worker.py '{json}'

JSON keys: ``out`` (run folder), ``dump`` (.npz written with the final variables and metrics),
``mesh`` (train on the data mesh; else the plain one-device step), ``resume``, ``augment``,
``fsdp``, ``steps`` (default 3), ``lr`` (default 6e-4, the real rate), and for multi-process runs
``coordinator``, ``num_processes``, ``process_id``. ``replay``: instead of training, step along
the one-device trajectory (see :func:`replay`). ``from_step_2``: a finished run's folder, copied
to ``out`` without its step-3 checkpoint (to resume there, with ``resume``). ``first`` and
``then``: the keys of the other runs (lists) that this process makes before and after its own
(e.g. the one-device run and the replay inside a 4-device process: one start-up, and the train
steps they share compiled once).
"""

import json
import sys

import numpy as np

from helpers import SMALL, float64_network, tiny_dataset

BATCH = 8
STEPS = 3


def validation_set():
    """Whole 48x48 frames, no void pixel (so a folder dataset of them has the same labels)."""
    frames, labels = tiny_dataset(n=3, size=48, seed=1)
    return frames, np.where(labels == 255, 0, labels).astype(np.uint8)


def main(spec: dict) -> None:
    from fsjax import collector, distributed
    collector.tune()  # as fsjax's commands
    if spec.get("num_processes"):
        distributed.initialize(spec["coordinator"], spec["num_processes"], spec["process_id"],
                               timeout_s=60)
    first, then = spec.pop("first", []), spec.pop("then", [])
    for other in first:
        run(dict(spec, **other))
    run(spec)
    for other in then:
        run(dict(spec, **other))


def copy_to_step_2(source: str, target: str) -> None:
    """``source``'s run folder as it was after step 2: its step-3 and best checkpoints removed
    (the resumed run saves its own)."""
    import shutil
    from pathlib import Path

    shutil.copytree(source, target)
    shutil.rmtree(Path(target) / "checkpoints" / "3")
    shutil.rmtree(Path(target) / "best")


def run(spec: dict) -> None:
    import jax

    from fsjax import distributed, train
    from fsjax.config import TrainConfig
    from fsjax.data.batches import random_batches

    images, labels = tiny_dataset(n=12)
    val_frames, val_labels = validation_set()
    model_config = SMALL
    steps = spec.get("steps", STEPS)
    train_config = TrainConfig(epochs=1, samples_per_epoch=steps * BATCH, batch_size=BATCH,
                               learning_rate=spec.get("lr", 6e-4), augment=spec.get("augment", False),
                               checkpoint_every=1, keep=5)
    mesh = distributed.data_mesh() if spec.get("mesh") else None
    if spec.get("from_step_2"):
        copy_to_step_2(spec["from_step_2"], spec["out"])
    if spec.get("replay"):
        return replay(spec, model_config, train_config, images, labels, mesh)
    if spec.get("restored_dump"):  # the latest checkpoint as this device count restores it
        save_restored(spec, model_config, train_config, mesh)
    sharding = distributed.batch_sharding(mesh) if mesh is not None else None
    losses = []
    result = train.fit(
        model_config, train_config, images, labels, spec["out"],
        batches=lambda start: random_batches(images, labels, BATCH, train_config.seed,
                                             start_step=start, sharding=sharding),
        val=(val_frames, val_labels), resume=spec.get("resume", False), mesh=mesh,
        fsdp=spec.get("fsdp", False), on_step=lambda step, values: losses.append(
            (values["loss"], values["grad_norm"])))
    variables = distributed.host_copy({"params": result.state.params,
                                       "batch_stats": result.state.batch_stats,
                                       "opt_state": result.state.opt_state})
    flat = flatten(variables)
    flat["loss_grad_norm"] = np.asarray(losses, np.float64).reshape(-1, 2)
    flat["step"] = np.asarray(int(result.state.step))
    flat["miou"] = np.asarray(result.history[-1]["miou"] if result.history else np.nan)
    flat["devices"] = np.asarray(mesh.size if mesh is not None else 1)  # that the run trained on
    flat["local_devices"] = np.asarray(jax.local_device_count())
    np.savez(spec["dump"], **flat)


def replay(spec, model_config, train_config, images, labels, mesh) -> None:
    """Step by step along the one-device trajectory: from the one-device state after step k,
    one step of each of the one-device, the data-parallel and the FSDP train steps on batch k,
    in float32, and of each step in float64 (``exact``, ``mesh64``, ``fsdp64``).

    Free-running trajectories at the real learning rate part by float noise amplified ~100x a
    step (Adam's first steps are sign descent, and gradient elements near zero take their sign
    from the summation order), so two correct runs cannot be compared leaf by leaf after a few
    steps; the step from a common state can. Dumps, per step and step function, the loss,
    gradient norm, batch-norm statistics, parameters and the gradient (from Adam's ``mu``).
    """
    import jax

    from fsjax import distributed, train
    from fsjax.data.batches import random_batches

    steps = {"one": train.make_train_step(model_config, train_config),
             "mesh": train.make_train_step(model_config, train_config, mesh=mesh),
             "fsdp": train.make_train_step(model_config, train_config, mesh=mesh, fsdp=True)}
    template = train.create_train_state(model_config, train_config)
    current = distributed.host_copy(train.state_tree(template))
    batches = random_batches(images, labels, BATCH, train_config.seed)
    sharding = distributed.batch_sharding(mesh)

    def placement(name: str):
        """How step ``name`` takes its state and batch: on the mesh, or as they are (None)."""
        if name == "one":
            return None
        def place(state, images, labels):
            state = train.shard_state(state, model_config, train_config, mesh, fsdp=name == "fsdp")
            return (state, *(jax.device_put(x, sharding) for x in (images, labels)))
        return place

    dump = {}
    for k in range(spec.get("steps", STEPS)):
        batch = next(batches)
        results = {}
        for name, step_fn in steps.items():
            for exact in (False, True):
                results[f"{name}64" if exact else name] = one_step(
                    template, step_fn, current, *batch, placement(name), exact)
        results["exact"] = results.pop("one64")  # the reference
        for name, result in results.items():
            dump[f"{k + 1} {name} loss_grad_norm"] = result.pop("loss_grad_norm")
        before = flatten({"params": current["params"]})
        for name, result in results.items():
            if name != "exact":
                dump.update({f"{k + 1} {name} {key}": value
                             for key, value in leaf_errors(before, results["exact"], result).items()})
        current = results["one"]["state"]
    dump["devices"] = np.asarray(jax.device_count())
    np.savez(spec["dump"], **dump)


def one_step(template, step_fn, current: dict, images, labels, place=None,
             exact: bool = False) -> dict:
    """One step of ``step_fn`` from the host state ``current`` (:func:`step_tree`, with the
    loss and gradient norm); ``place(state, images, labels)`` puts them on a mesh first.
    ``exact``: computed in float64 (network, gradients, Adam); the one-device float64 step is
    the reference that each step is measured against (float32's own error depends on the
    CPU's summation order; float64's is ~1e-9 of it)."""
    import contextlib

    import jax

    from fsjax import distributed, train

    with float64_network() if exact else contextlib.nullcontext():
        if exact:
            as64 = lambda x: np.asarray(x, np.float64) if np.issubdtype(np.asarray(x).dtype, np.floating) else x
            current = jax.tree_util.tree_map(as64, current)
        # device_put copies the host arrays: the step donates its state
        state = train.with_tree(template, dict(jax.device_put(current), step=int(current["step"])))
        if place is not None:
            state, images, labels = place(state, images, labels)
        state, metrics = step_fn(state, images, labels)
        result = step_tree(current, distributed.host_copy(train.state_tree(state)))
    result["loss_grad_norm"] = np.asarray([float(metrics["loss"]), float(metrics["grad_norm"])], np.float64)
    return result


def step_tree(before: dict, after: dict) -> dict:
    """Flat params, batch stats and the step's gradient (from Adam's ``mu``, whose value before
    the step is common), plus the state itself to go on from."""
    import jax
    mu_in, mu_out = before["opt_state"][0].mu, after["opt_state"][0].mu
    grads = jax.tree_util.tree_map(lambda a, b: (b - 0.9 * a.astype(np.float64)) / 0.1, mu_in, mu_out)
    flat = flatten({"params": after["params"], "batch_stats": after["batch_stats"], "grads": grads})
    return dict(flat, state=after)


def leaf_errors(before: dict, one: dict, other: dict) -> dict:
    """Per leaf: [L2 norm of the reference value, L2 norm of the difference, largest |value|];
    for parameters, of the update the step made from the common state ``before``."""
    errors = {}
    for key, reference in one.items():
        if key == "state":
            continue
        reference, value = reference.astype(np.float64), other[key]
        if key.startswith("['params']"):
            reference, value = reference - before[key], value - before[key]
        errors[key] = np.asarray([np.linalg.norm(reference), np.linalg.norm(value - reference),
                                  np.abs(reference).max(initial=0)])
    return errors


def flatten(tree) -> dict:
    import jax
    return {jax.tree_util.keystr(path): np.asarray(leaf)
            for path, leaf in jax.tree_util.tree_leaves_with_path(tree)}


def save_restored(spec, model_config, train_config, mesh) -> None:
    from pathlib import Path

    from fsjax import checkpoint, distributed, train
    state = train.create_train_state(model_config, train_config)
    if mesh is not None:
        state = train.shard_state(state, model_config, train_config, mesh)
    mngr = checkpoint.manager(Path(spec["out"]) / checkpoint.LAST, keep=5)
    tree, _ = checkpoint.restore(mngr, mngr.latest_step(), train.state_tree(state))
    mngr.close()
    import jax
    spans = sorted({len(leaf.sharding.device_set) for leaf in jax.tree_util.tree_leaves(tree)
                    if isinstance(leaf, jax.Array)})
    np.savez(spec["restored_dump"], device_spans=np.asarray(spans),
             **flatten(distributed.host_copy(tree)))


if __name__ == "__main__":
    main(json.loads(sys.argv[1]))
