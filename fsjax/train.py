"""Training: train state, the paper's loss and poly schedule, the jitted step, the fit loop.

Everything that decides the result is a pure function of (configs, seed, step): the batch
at step k, its augmentation key and the learning rate. So ``--resume`` from a checkpoint
at step k continues exactly as the uninterrupted run would have.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path
from typing import Any, Callable, Iterator

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax.training import train_state

from fsjax import checkpoint, distributed, evaluate, preprocess
from fsjax.config import ModelConfig, TrainConfig, to_dict
from fsjax.data.augment import AugmentConfig, augment_batch
from fsjax.errors import FsjaxError
from fsjax.model import FreespaceNet, init_variables

IGNORE = 255
KERAS_EPSILON = 1e-7  # Keras clips probabilities to [eps, 1 - eps] in binary_crossentropy


class TrainState(train_state.TrainState):
    """Flax's TrainState plus the batch-norm statistics."""

    batch_stats: Any = None


def poly_schedule(config: TrainConfig) -> optax.Schedule:
    """The paper's per-epoch poly decay as an optax schedule of the step.

    ``lr = learning_rate * ((E - epoch) / E) ** poly_power`` with ``epoch = step // steps_per_epoch``.
    """
    steps_per_epoch, epochs = config.steps_per_epoch, config.epochs

    def schedule(step):
        epoch = jnp.minimum(step // steps_per_epoch, epochs)
        return config.learning_rate * ((epochs - epoch) / epochs) ** config.poly_power

    return schedule


def segmentation_loss(logits: jax.Array, labels: jax.Array, kind: str = "bce") -> jax.Array:
    """Mean loss over labelled pixels; label 255 (void) is masked out.

    Args:
      logits: ``(B, H, W, 2)`` float32.
      labels: ``(B, H, W)`` uint8 in {0, 1, 255}.
      kind: "bce" — the paper's binary cross-entropy between the softmax output and the
        one-hot mask, averaged over the two channels, probabilities clipped as Keras does;
        "softmax_ce" — the categorical cross-entropy of the logits.
    """
    valid = labels != IGNORE
    target = jnp.where(valid, labels, 0).astype(jnp.int32)
    one_hot = jax.nn.one_hot(target, 2, dtype=jnp.float32)
    if kind == "bce":
        p = jnp.clip(jax.nn.softmax(logits, axis=-1), KERAS_EPSILON, 1 - KERAS_EPSILON)
        per_pixel = -jnp.mean(one_hot * jnp.log(p) + (1 - one_hot) * jnp.log(1 - p), axis=-1)
    elif kind == "softmax_ce":
        per_pixel = optax.softmax_cross_entropy(logits, one_hot)
    else:
        raise FsjaxError(f"train config: field 'loss' must be bce or softmax_ce, got {kind!r}")
    weights = valid.astype(jnp.float32)
    return jnp.sum(per_pixel * weights) / jnp.maximum(jnp.sum(weights), 1.0)


def create_train_state(model_config: ModelConfig, train_config: TrainConfig,
                       variables: dict | None = None) -> TrainState:
    """A fresh train state: random initialisation from the seed, unless ``variables`` given."""
    model = FreespaceNet(model_config)
    if variables is None:
        variables = init_variables(model_config, jax.random.PRNGKey(train_config.seed))
    tx = optax.adam(poly_schedule(train_config))
    return TrainState.create(apply_fn=model.apply, params=variables["params"],
                             batch_stats=variables["batch_stats"], tx=tx)


def model_inputs(images: jax.Array, config: ModelConfig):
    """``(B,S,S,3)`` float32 [0,255] frames at model size -> (image, aux) network inputs."""
    image = preprocess.normalize(images)
    aux = preprocess.aux_input(images) if config.aux else None
    return image, aux


@functools.lru_cache(maxsize=8)
def make_train_step(model_config: ModelConfig, train_config: TrainConfig,
                    augment_config: AugmentConfig | None = None, mesh: Any = None,
                    fsdp: bool = False) -> Callable:
    """Jitted ``(state, images uint8|float (B,S,S,3), labels uint8 (B,S,S)) -> (state, metrics)``.

    Augmentation (when on) runs on device with a key that is a pure function of the seed
    and the step (one subkey per example of the global batch, whatever the sharding).

    With a ``mesh`` (:func:`fsjax.distributed.data_mesh`) the step is one global SPMD
    computation: the batch is split over the ``data`` axis, the state replicated (or FSDP
    sharded, :func:`fsjax.distributed.state_shardings`), metrics replicated. The state passed
    in must already have those shardings (:func:`shard_state`).
    """
    model = FreespaceNet(model_config)
    augment_config = augment_config or AugmentConfig()
    base_key = jax.random.PRNGKey(train_config.seed)
    schedule = poly_schedule(train_config)

    def step_fn(state: TrainState, images, labels):
        images = images.astype(jnp.float32)
        if train_config.augment:
            key = jax.random.fold_in(base_key, state.step)
            images, labels = augment_batch(key, images, labels, augment_config)
        image, aux = model_inputs(images, model_config)

        def loss_fn(params):
            logits, updates = model.apply({"params": params, "batch_stats": state.batch_stats},
                                          image, aux, train=True, mutable=["batch_stats"])
            return segmentation_loss(logits, labels, train_config.loss), updates

        (loss, updates), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        new_state = state.apply_gradients(grads=grads, batch_stats=updates["batch_stats"])
        metrics = {"loss": loss, "lr": schedule(state.step), "grad_norm": _global_norm(grads)}
        return new_state, metrics

    if mesh is None:
        return jax.jit(step_fn, donate_argnums=(0,))
    # The sharded step maps the state's arrays only (state_tree): a TrainState's static
    # fields (apply_fn, tx closures) differ between instances, shardings must match exactly.
    template = jax.eval_shape(lambda: create_train_state(model_config, train_config))
    shardings = train_state_shardings(model_config, train_config, mesh, fsdp)
    batch = distributed.batch_sharding(mesh)

    def tree_step(tree, images, labels):
        new_state, metrics = step_fn(with_tree(template, tree), images, labels)
        return state_tree(new_state), metrics

    jitted = jax.jit(tree_step, in_shardings=(shardings, batch, batch),
                     out_shardings=(shardings, distributed.replicated(mesh)), donate_argnums=(0,))

    def sharded_step(state: TrainState, images, labels):
        tree, metrics = jitted(state_tree(state), images, labels)
        return with_tree(state, tree), metrics

    return sharded_step


def train_state_shardings(model_config: ModelConfig, train_config: TrainConfig, mesh,
                          fsdp: bool = False) -> dict:
    """The shardings of a train state's arrays on ``mesh``, shaped like :func:`state_tree`."""
    abstract = jax.eval_shape(lambda: state_tree(create_train_state(model_config, train_config)))
    return distributed.state_shardings(abstract, mesh, fsdp)


def shard_state(state: TrainState, model_config: ModelConfig, train_config: TrainConfig, mesh,
                fsdp: bool = False) -> TrainState:
    """``state`` (the same in every process) placed on ``mesh`` for the sharded train step."""
    shardings = train_state_shardings(model_config, train_config, mesh, fsdp)
    tree = dict(state_tree(state), step=jnp.asarray(state.step, jnp.int32))
    return with_tree(state, distributed.put(tree, shardings))


def _global_norm(tree) -> jax.Array:
    return jnp.sqrt(sum(jnp.sum(jnp.square(leaf)) for leaf in jax.tree_util.tree_leaves(tree)))


def state_tree(state: TrainState) -> dict:
    """The arrays of a train state that a checkpoint stores."""
    return {"step": state.step, "params": state.params, "batch_stats": state.batch_stats,
            "opt_state": state.opt_state}


def with_tree(state: TrainState, tree: dict) -> TrainState:
    return state.replace(step=tree["step"], params=tree["params"], batch_stats=tree["batch_stats"],
                         opt_state=tree["opt_state"])


@dataclasses.dataclass
class FitResult:
    state: TrainState
    history: list
    best_miou: float


def fit(model_config: ModelConfig, train_config: TrainConfig, train_images: np.ndarray,
        train_labels: np.ndarray, out_dir: Path, *, batches: Callable[[int], Iterator],
        val: tuple[np.ndarray, np.ndarray] | None = None, initial_variables: dict | None = None,
        resume: bool = False, meta: dict | None = None, stop_at_step: int | None = None,
        on_step: Callable[[int, dict], None] | None = None,
        on_epoch: Callable[[int, dict], None] | None = None,
        augment_config: AugmentConfig | None = None, mesh: Any = None,
        fsdp: bool = False) -> FitResult:
    """Train ``FreespaceNet(model_config)``, checkpointing into ``out_dir``.

    Args:
      train_images / train_labels: the training set at model size (for shapes only here;
        the batches come from ``batches``).
      batches: ``start_step -> iterator`` of ``(images (B,S,S,3), labels (B,S,S))``; the
        batch at step k must depend only on k (so resuming is exact).
      val: ``(frames (N,H,W,3) uint8, labels (N,H,W) uint8)`` whole frames for validation.
      initial_variables: e.g. the ImageNet backbone merged in; ignored when resuming.
      resume: continue from the latest checkpoint in ``out_dir``.
      stop_at_step: end early at this step (checkpointing there), as if killed cleanly.
      on_step / on_epoch: callbacks for progress display and logging.
      mesh: a :func:`fsjax.distributed.data_mesh` to train data-parallel on (default: the
        plain one-device step). ``batches`` must then yield batches with
        :func:`fsjax.distributed.batch_sharding` (``random_batches(..., sharding=...)``);
        checkpoints restore onto the mesh whatever device count saved them.
      fsdp: shard parameters and optimizer state over the mesh instead of replicating them.
    """
    out_dir = Path(out_dir)
    last = checkpoint.manager(out_dir / checkpoint.LAST, keep=train_config.keep)
    best = checkpoint.manager(out_dir / checkpoint.BEST, keep=1)
    state = create_train_state(model_config, train_config, initial_variables)
    if mesh is not None:
        distributed.check_batch_size(train_config.batch_size, mesh, "train config: batch_size")
        state = shard_state(state, model_config, train_config, mesh, fsdp)  # restore lands sharded
    meta = dict(meta or {})
    meta.update(model_config=to_dict(model_config), train_config=to_dict(train_config))
    best_miou = -1.0
    if resume and last.latest_step() is not None:
        tree, saved_meta = checkpoint.restore(last, last.latest_step(), state_tree(state))
        if saved_meta.get("model_config") != meta["model_config"]:
            raise FsjaxError(f"{out_dir}: checkpoint model config {saved_meta.get('model_config')} "
                             f"differs from the requested {meta['model_config']}")
        if mesh is None:
            # as a fresh state holds them (uncommitted arrays, a Python step), so the train step
            # compiled for a fresh start (or cached from one) serves the resumed run too
            tree = dict(jax.device_put(jax.device_get(tree)), step=int(tree["step"]))
        state = with_tree(state, tree)
        best_miou = float(saved_meta.get("best_miou", -1.0))

    step_fn = make_train_step(model_config, train_config, augment_config, mesh, fsdp)
    model = FreespaceNet(model_config)
    eval_batch = min(8, train_config.batch_size)
    confusion_fn = None
    if val is not None and mesh is None:
        confusion_fn = evaluate.make_confusion_fn(model)
    elif val is not None:
        eval_batch = distributed.round_up(eval_batch, mesh)
        shardings = train_state_shardings(model_config, train_config, mesh, fsdp)
        confusion_fn = distributed.make_confusion_fn(
            model, mesh, {"params": shardings["params"], "batch_stats": shardings["batch_stats"]})
    spe = train_config.steps_per_epoch
    total = train_config.total_steps if stop_at_step is None else min(stop_at_step, train_config.total_steps)
    start = int(state.step)
    history = []

    def save(step, metrics=None):
        nonlocal best_miou
        record = dict(meta, step=step, epoch=step / spe, best_miou=best_miou)
        if metrics is not None and metrics.get("miou", -1) > best_miou:
            best_miou = metrics["miou"]
            record["best_miou"] = best_miou
            checkpoint.save(best, step, state_tree(state), dict(record, val=metrics))
        checkpoint.save(last, step, state_tree(state), record)

    iterator = batches(start)
    try:
        for step in range(start, total):
            images, labels = next(iterator)
            state, metrics = step_fn(state, images, labels)
            done = step + 1
            values = {k: float(v) for k, v in metrics.items()}
            if not math.isfinite(values["loss"]):
                raise FsjaxError(f"step {done}: the loss became {values['loss']}; training stopped, "
                                 f"the last good checkpoint in {out_dir / checkpoint.LAST} is kept")
            if on_step is not None:
                on_step(done, values)
            epoch_end = done % spe == 0
            val_metrics = None
            if epoch_end and val is not None and train_config.eval_every and (done // spe) % train_config.eval_every == 0:
                val_metrics = evaluate.evaluate(model, {"params": state.params, "batch_stats": state.batch_stats},
                                                val[0], val[1], batch_size=eval_batch,
                                                confusion_fn=confusion_fn)
                history.append(dict(step=done, epoch=done // spe, **val_metrics))
                if on_epoch is not None:
                    on_epoch(done // spe, val_metrics)
            periodic = train_config.checkpoint_every and done % train_config.checkpoint_every == 0
            if periodic or (epoch_end and not train_config.checkpoint_every) or done == total or val_metrics:
                save(done, val_metrics)
    finally:
        if hasattr(iterator, "close"):
            iterator.close()  # stop the prefetch thread before the interpreter exits
    last.close()
    best.close()
    return FitResult(state=state, history=history, best_miou=best_miou)
