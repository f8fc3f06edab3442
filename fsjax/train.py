"""Training: train state, the paper's loss and poly schedule, the jitted step, the fit loop.

Everything that decides the result is a pure function of (configs, seed, step): the batch
at step k, its augmentation key and the learning rate. So ``--resume`` from a checkpoint
at step k continues exactly as the uninterrupted run would have.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import sys
from pathlib import Path
from typing import Any, Callable, Iterator

import jax
import jax.numpy as jnp
import flax
import flax.linen as nn
import numpy as np
import optax
from flax.training import train_state

from fsjax import checkpoint, distributed, evaluate, preprocess
from fsjax.config import ModelConfig, TrainConfig, to_dict
from fsjax.data.augment import AugmentConfig, augment_batch
from fsjax.data.batches import random_batches
from fsjax.data.dataset import IGNORE
from fsjax.checks import check_integer
from fsjax.errors import FsjaxError
from fsjax.model import FreespaceNet, init_variables
from fsjax.train_log import TrainLog

KERAS_EPSILON = 1e-7  # Keras clips probabilities to [eps, 1 - eps] in binary_crossentropy


class TrainState(train_state.TrainState):
    """Flax's TrainState plus the batch-norm statistics, and the weight EMA when
    ``TrainConfig.ema`` is on (``{'params', 'batch_stats'}``, else None)."""

    batch_stats: Any = None
    ema: Any = None


def ema_decay(decay: float, step) -> jax.Array:
    """The EMA decay at ``step``: ``min(decay, (1 + step) / (10 + step))`` (see TrainConfig.ema)."""
    step = jnp.asarray(step, jnp.float32)
    return jnp.minimum(decay, (1.0 + step) / (10.0 + step))


def eval_variables(state: TrainState) -> dict:
    """The weights to validate and infer with: the EMA when kept, else the trained ones."""
    if state.ema is not None:
        return state.ema
    return {"params": state.params, "batch_stats": state.batch_stats}


def poly_schedule(config: TrainConfig) -> optax.Schedule:
    """The paper's per-epoch poly decay as an optax schedule of the step.

    ``lr = learning_rate * ((E - epoch) / E) ** poly_power`` with ``epoch = step // steps_per_epoch``.
    """
    hyper = step_hyperparameters(config)
    return lambda step: scheduled_lr(step, hyper)


def step_hyperparameters(config: TrainConfig) -> dict:
    """The numbers of ``config`` that the train step computes with, as arrays: the compiled
    step takes them as an argument, so configs that differ only in them share one program."""
    return {"learning_rate": np.float32(config.learning_rate),
            "poly_power": np.float32(config.poly_power),
            "epochs": np.int32(config.epochs), "steps_per_epoch": np.int32(config.steps_per_epoch),
            "warmup_steps": np.int32(config.warmup_steps), "ema": np.float32(config.ema),
            "seed": np.uint32(config.seed)}


def scheduled_lr(step, hyper: dict) -> jax.Array:
    """:func:`poly_schedule`'s rule on :func:`step_hyperparameters`; a linear warm-up (step k
    gets ``(k + 1) / warmup_steps`` of it) when ``warmup_steps`` > 0."""
    epochs = hyper["epochs"]
    epoch = jnp.minimum(step // hyper["steps_per_epoch"], epochs)
    lr = hyper["learning_rate"] * ((epochs - epoch) / epochs).astype(jnp.float32) ** hyper["poly_power"]
    warmup = hyper["warmup_steps"]
    return jnp.where(warmup > 0, lr * jnp.minimum(1.0, (step + 1) / jnp.maximum(warmup, 1)), lr)


def _step_structure(config: TrainConfig) -> TrainConfig:
    """``config`` with every field that the compiled train step does not depend on, or takes
    as an argument (:func:`step_hyperparameters`), at its default: the step's cache key."""
    default = TrainConfig()
    return dataclasses.replace(
        default, batch_size=config.batch_size, loss=config.loss, augment=config.augment,
        freeze_backbone=config.freeze_backbone, ema=default.ema if not config.ema else 0.5)


def segmentation_loss(logits: jax.Array, labels: jax.Array, kind: str = "bce") -> jax.Array:
    """Mean loss over labelled pixels; label 255 (void) is masked out.

    Args:
      logits: ``(B, H, W, 2)`` float32.
      labels: ``(B, H, W)`` uint8 in {0, 1, 255}.
      kind: "bce" — the paper's binary cross-entropy between the softmax output and the
        one-hot mask, averaged over the two channels, probabilities clipped as Keras does;
        "softmax_ce" — the categorical cross-entropy of the logits; "lovasz" —
        :func:`lovasz_free` (over the whole batch); "ce_lovasz" — their sum.
    """
    if kind in ("lovasz", "ce_lovasz"):
        lovasz = lovasz_free(logits, labels)
        if kind == "lovasz":
            return lovasz
        return lovasz + segmentation_loss(logits, labels, "softmax_ce")
    valid = labels != IGNORE
    target = jnp.where(valid, labels, 0).astype(jnp.int32)
    one_hot = jax.nn.one_hot(target, 2, dtype=jnp.float32)
    if kind == "bce":
        p = jnp.clip(jax.nn.softmax(logits, axis=-1), KERAS_EPSILON, 1 - KERAS_EPSILON)
        per_pixel = -jnp.mean(one_hot * jnp.log(p) + (1 - one_hot) * jnp.log(1 - p), axis=-1)
    elif kind == "softmax_ce":
        per_pixel = optax.softmax_cross_entropy(logits, one_hot)
    else:
        raise FsjaxError(f"train config: field 'loss' must be one of bce, softmax_ce, lovasz, "
                         f"ce_lovasz, got {kind!r}")
    weights = valid.astype(jnp.float32)
    return jnp.sum(per_pixel * weights) / jnp.maximum(jnp.sum(weights), 1.0)


def lovasz_free(logits: jax.Array, labels: jax.Array) -> jax.Array:
    """Lovasz-softmax loss of the free class (Berman et al. 2018), void (255) ignored.

    The Lovasz extension of the Jaccard loss ``1 - IoU_free`` evaluated at the pixel errors
    ``|[label = free] - p_free|``: sort the errors in decreasing order and weight each by the
    increase of the Jaccard loss of the set of pixels up to it. At hard predictions (errors 0
    or 1) it equals ``1 - IoU_free``. Over all pixels of the batch together.
    """
    p_free = jax.nn.softmax(logits.astype(jnp.float32), axis=-1)[..., 1].reshape(-1)
    labels = labels.reshape(-1)
    valid = labels != IGNORE
    free = ((labels == 1) & valid).astype(jnp.float32)
    # void pixels get error 0: they sort after every real error, where they weigh nothing
    errors = jnp.where(valid, jnp.abs(free - p_free), 0.0)
    order = jnp.argsort(-errors)
    return jnp.dot(errors[order], jax.lax.stop_gradient(_lovasz_weights(free[order])))


def _lovasz_weights(sorted_free: jax.Array) -> jax.Array:
    """Increments of the Jaccard loss of the mistake set, pixels added in the given order."""
    total = jnp.sum(sorted_free)
    intersection = total - jnp.cumsum(sorted_free)
    union = total + jnp.cumsum(1.0 - sorted_free)
    jaccard = 1.0 - intersection / union
    return jnp.concatenate([jaccard[:1], jaccard[1:] - jaccard[:-1]])


def optimizer(schedule: optax.Schedule) -> optax.GradientTransformation:
    """The paper's optimizer: Adam at the learning rate ``schedule(step)``."""
    return optax.adam(schedule)


def create_train_state(model_config: ModelConfig, train_config: TrainConfig,
                       variables: dict | None = None) -> TrainState:
    """A fresh train state: random initialisation from the seed, unless ``variables`` given."""
    model = FreespaceNet(model_config)
    if variables is None:
        variables = init_variables(model_config, jax.random.PRNGKey(train_config.seed))
    variables = {"params": variables["params"], "batch_stats": variables["batch_stats"]}
    opt_state, ema = _fresh_optimizer_state(bool(train_config.ema))(variables)
    return TrainState(step=0, apply_fn=model.apply, params=variables["params"],
                      batch_stats=variables["batch_stats"], tx=optimizer(poly_schedule(train_config)),
                      opt_state=opt_state, ema=ema)


@functools.lru_cache(maxsize=2)
def _fresh_optimizer_state(ema: bool) -> Callable:
    """Jitted ``variables -> (Adam's initial state, a copy of variables or None)``: one program
    where Flax's ``TrainState.create`` runs one eager ``zeros_like`` per leaf (each compiled
    on its own). Adam's state has the same structure for every schedule. The EMA is a copy:
    the step donates the state, so no buffer may appear twice."""
    tx = optimizer(lambda count: 0.0)

    def fresh(variables):
        copy = jax.tree_util.tree_map(jnp.copy, variables) if ema else None
        return tx.init(variables["params"]), copy

    return jax.jit(fresh)


BN_INIT_BATCHES = 4  # batches whose statistics bn_init="data" pools


def batch_norm_moments(model_config: ModelConfig, variables: dict, images,
                       train: bool = False, freeze_backbone: bool = False) -> dict:
    """``{layer path: (mean, mean of squares)}`` of every batch-norm layer's input, per channel
    (float64, host), averaged over the batches ``images`` (``(B, S, S, 3)`` float/uint8
    [0, 255] at model size), the network in eval mode or, with ``train``, in train mode
    (the backbone in eval mode with ``freeze_backbone``, as such a run trains it)."""
    moments = _moments_fn(model_config, train, freeze_backbone)
    totals = None
    for batch in images:  # summed on the host, in float64
        found = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), moments(variables, batch))
        totals = found if totals is None else jax.tree_util.tree_map(np.add, totals, found)
    return {path: tuple(total / len(images) for total in pair) for path, pair in totals.items()}


@functools.lru_cache(maxsize=8)
def _moments_fn(model_config: ModelConfig, train: bool, freeze_backbone: bool) -> Callable:
    """Jitted ``(variables, batch) -> {layer path: (mean, mean of squares)}`` of one batch."""
    model = FreespaceNet(model_config)

    @jax.jit
    def moments(variables, batch):
        found = {}

        def record(next_fun, args, kwargs, context):
            if isinstance(context.module, nn.BatchNorm) and context.method_name == "__call__":
                x = args[0].astype(jnp.float32)
                found[context.module.path] = (jnp.mean(x, axis=(0, 1, 2)),
                                              jnp.mean(jnp.square(x), axis=(0, 1, 2)))
            return next_fun(*args, **kwargs)

        image, aux = model_inputs(jnp.asarray(batch, jnp.float32), model_config)
        with nn.intercept_methods(record):
            model.apply(variables, image, aux, train=train, freeze_backbone=freeze_backbone,
                        mutable=["batch_stats"] if train else False)
        return found

    return moments


def _layer(tree: dict, path) -> dict:
    for name in path:
        tree = tree[name]
    return tree


def data_bn_init(model_config: ModelConfig, variables: dict, images,
                 scopes: tuple[str, ...] = ("backbone", "head")) -> dict:
    """``variables`` with each batch-norm layer under ``scopes`` rescaled so that its train mode
    (batch statistics) computes what its eval mode computed (TrainConfig.bn_init="data").

    A layer computing ``a * x + c`` in eval mode (``a = scale / sqrt(var + eps)``,
    ``c = bias - a * mean``) whose input has mean ``mu`` and variance ``s2`` on ``images``
    gets ``scale = a * sqrt(s2 + eps)``, ``bias = a * mu + c``, running ``mean = mu``,
    ``var = s2``: eval mode is unchanged, and train mode on batches with those statistics
    computes the loaded network's function (for the folded TFLite backbone: mean 0, var 1).
    The statistics are measured in one eval-mode pass, so every layer sees the input that the
    loaded network gives it.

    Args:
      variables: ``{'params', 'batch_stats'}`` (host or device arrays).
      images: a sequence of ``(B, S, S, 3)`` float/uint8 [0, 255] batches at model size.
      scopes: the top-level modules whose layers are changed (default the pretrained parts:
        the MobileNetV2 backbone, and the DeepLabV3+ head of decoder "deeplab").
    """
    from fsjax.model import BN_EPSILON

    params = flax.core.unfreeze(jax.tree_util.tree_map(np.asarray, variables["params"]))
    stats = flax.core.unfreeze(jax.tree_util.tree_map(np.asarray, variables["batch_stats"]))
    for path, (mu, square) in batch_norm_moments(model_config, variables, images).items():
        if path[0] not in scopes:
            continue
        s2 = np.maximum(square - mu ** 2, 0.0)
        p, b = _layer(params, path), _layer(stats, path)
        a = p["scale"] / np.sqrt(b["var"] + BN_EPSILON)
        c = p["bias"] - a * b["mean"]
        p["scale"] = (a * np.sqrt(s2 + BN_EPSILON)).astype(np.float32)
        p["bias"] = (a * mu + c).astype(np.float32)
        b["mean"], b["var"] = mu.astype(np.float32), s2.astype(np.float32)
    return {"params": params, "batch_stats": stats}


def precise_batch_stats(model_config: ModelConfig, variables: dict, images,
                        freeze_backbone: bool = False) -> dict:
    """``variables`` with every batch-norm layer's running mean and variance replaced by the
    population statistics of its input over ``images``, the network in train mode with these
    weights (as training saw it). "Precise BN" (Wu & Johnson, "Rethinking 'Batch' in
    BatchNorm", 2021): the running averages kept during training trail the weights and saw
    augmented frames; these are what eval mode should use (TrainConfig.precise_bn).

    Args:
      variables: ``{'params', 'batch_stats'}``.
      images: a sequence of ``(B, S, S, 3)`` float/uint8 [0, 255] batches at model size.
      freeze_backbone: the backbone ran in eval mode in training; its statistics are kept.
    """
    stats = flax.core.unfreeze(jax.tree_util.tree_map(np.asarray, variables["batch_stats"]))
    moments = batch_norm_moments(model_config, variables, images, train=True,
                                 freeze_backbone=freeze_backbone)
    for path, (mean, square) in moments.items():
        if freeze_backbone and path[0] == "backbone":
            continue
        layer = _layer(stats, path)
        layer["mean"] = mean.astype(np.float32)
        layer["var"] = np.maximum(square - mean ** 2, 0.0).astype(np.float32)
    return {"params": variables["params"], "batch_stats": stats}


def _with_precise_batch_stats(model_config, train_config, state, batches) -> TrainState:
    """``state`` with :func:`precise_batch_stats` of its evaluated weights (the EMA when kept)
    on the first ``train_config.precise_bn`` batches of ``batches(0)``."""
    images = _first_batches(batches, train_config.precise_bn)
    variables = jax.device_get(eval_variables(state))
    precise = precise_batch_stats(model_config, variables, images, train_config.freeze_backbone)
    stats = jax.device_put(precise["batch_stats"])
    if state.ema is not None:
        return state.replace(ema=dict(state.ema, batch_stats=stats))
    return state.replace(batch_stats=stats)


def _first_batches(batches, count: int) -> list:
    """The images of the first ``count`` batches of ``batches(0)`` (unaugmented), on the host."""
    iterator = batches(0)
    try:
        return [np.asarray(jax.device_get(next(iterator)[0])) for _ in range(count)]
    finally:
        if hasattr(iterator, "close"):
            iterator.close()


def model_inputs(images: jax.Array, config: ModelConfig):
    """``(B,S,S,3)`` float32 [0,255] frames at model size -> (image, aux) network inputs."""
    image = preprocess.normalize(images)
    aux = preprocess.aux_input(images) if config.aux else None
    return image, aux


def make_train_step(model_config: ModelConfig, train_config: TrainConfig,
                    augment_config: AugmentConfig | None = None, mesh: Any = None,
                    fsdp: bool = False) -> Callable:
    """``(state, images uint8|float (B,S,S,3), labels uint8 (B,S,S)) -> (state, metrics)``.

    Augmentation (when on) runs on device with a key that is a pure function of the seed
    and the step (one subkey per example of the global batch, whatever the sharding).

    The compiled step is shared by every ``train_config`` with the same structure (loss,
    augmentation, EMA on or off, frozen backbone, batch size): the learning rate, schedule,
    seed and EMA decay reach it as arguments (:func:`step_hyperparameters`).

    With a ``mesh`` (:func:`fsjax.distributed.data_mesh`) the step is one global SPMD
    computation: the batch is split over the ``data`` axis, the state replicated (or FSDP
    sharded, :func:`fsjax.distributed.state_shardings`), metrics replicated. The state passed
    in must already have those shardings (:func:`shard_state`).
    """
    compiled = _compiled_step(model_config, _step_structure(train_config),
                              augment_config or AugmentConfig(), mesh, fsdp)
    hyper = step_hyperparameters(train_config)

    def step(state: TrainState, images, labels):
        tree, metrics = compiled(state_tree(state), images, labels, hyper)
        return with_tree(state, tree), metrics

    return step


@functools.lru_cache(maxsize=16)
def _compiled_step(model_config: ModelConfig, structure: TrainConfig,
                   augment_config: AugmentConfig, mesh: Any, fsdp: bool) -> Callable:
    """The jitted ``(state tree, images, labels, hyperparameters) -> (state tree, metrics)``
    of :func:`make_train_step` for configs of this ``structure``."""
    model = FreespaceNet(model_config)

    def step_fn(tree, images, labels, hyper):
        images = images.astype(jnp.float32)
        if structure.augment:
            key = jax.random.fold_in(jax.random.PRNGKey(hyper["seed"]), tree["step"])
            images, labels = augment_batch(key, images, labels, augment_config)
        image, aux = model_inputs(images, model_config)

        def loss_fn(params):
            logits, updates = model.apply({"params": params, "batch_stats": tree["batch_stats"]},
                                          image, aux, train=True, mutable=["batch_stats"],
                                          freeze_backbone=structure.freeze_backbone)
            return segmentation_loss(logits, labels, structure.loss), updates

        (loss, updates), grads = jax.value_and_grad(loss_fn, has_aux=True)(tree["params"])
        tx = optimizer(lambda count: scheduled_lr(count, hyper))
        deltas, opt_state = tx.update(grads, tree["opt_state"], tree["params"])
        new = dict(tree, step=tree["step"] + 1, params=optax.apply_updates(tree["params"], deltas),
                   batch_stats=updates["batch_stats"], opt_state=opt_state)
        if structure.ema:
            decay = ema_decay(hyper["ema"], tree["step"])
            new["ema"] = jax.tree_util.tree_map(
                lambda average, value: decay * average + (1.0 - decay) * value, tree["ema"],
                {"params": new["params"], "batch_stats": new["batch_stats"]})
        metrics = {"loss": loss, "lr": scheduled_lr(tree["step"], hyper),
                   "grad_norm": _global_norm(grads)}
        return new, metrics

    if mesh is None:
        return jax.jit(step_fn, donate_argnums=(0,))
    shardings = train_state_shardings(model_config, structure, mesh, fsdp)
    batch = distributed.batch_sharding(mesh)
    return jax.jit(step_fn, in_shardings=(shardings, batch, batch, distributed.replicated(mesh)),
                   out_shardings=(shardings, distributed.replicated(mesh)), donate_argnums=(0,))


def train_state_shardings(model_config: ModelConfig, train_config: TrainConfig, mesh,
                          fsdp: bool = False) -> dict:
    """The shardings of a train state's arrays on ``mesh``, shaped like :func:`state_tree`."""
    abstract = _abstract_state(model_config, _step_structure(train_config), jax.config.jax_enable_x64)
    return distributed.state_shardings(abstract, mesh, fsdp)


@functools.lru_cache(maxsize=16)
def _abstract_state(model_config: ModelConfig, structure: TrainConfig, x64: bool) -> dict:
    """A train state's :func:`state_tree` as shapes and dtypes (ShapeDtypeStructs, immutable):
    one trace of the network's initialisation per structure, not one per call."""
    return jax.eval_shape(lambda: state_tree(create_train_state(model_config, structure)))


def shard_state(state: TrainState, model_config: ModelConfig, train_config: TrainConfig, mesh,
                fsdp: bool = False) -> TrainState:
    """``state`` (the same in every process) placed on ``mesh`` for the sharded train step."""
    shardings = train_state_shardings(model_config, train_config, mesh, fsdp)
    tree = dict(state_tree(state), step=jnp.asarray(state.step, jnp.int32))
    return with_tree(state, distributed.put(tree, shardings))


def _global_norm(tree) -> jax.Array:
    return jnp.sqrt(sum(jnp.sum(jnp.square(leaf)) for leaf in jax.tree_util.tree_leaves(tree)))


def state_tree(state: TrainState) -> dict:
    """The arrays of a train state that a checkpoint stores (``ema`` only when kept)."""
    tree = {"step": state.step, "params": state.params, "batch_stats": state.batch_stats,
            "opt_state": state.opt_state}
    if state.ema is not None:
        tree["ema"] = state.ema
    return tree


def with_tree(state: TrainState, tree: dict) -> TrainState:
    return state.replace(step=tree["step"], params=tree["params"], batch_stats=tree["batch_stats"],
                         opt_state=tree["opt_state"], ema=tree.get("ema"))


def _bn_init_from_batches(model_config, train_config, variables, batches) -> dict:
    """:func:`data_bn_init` on the first BN_INIT_BATCHES training batches (unaugmented)."""
    if variables is None:
        variables = init_variables(model_config, jax.random.PRNGKey(train_config.seed))
    return data_bn_init(model_config, variables, _first_batches(batches, BN_INIT_BATCHES))


@dataclasses.dataclass
class FitResult:
    state: TrainState
    history: list
    best_miou: float


def fit(model_config: ModelConfig, train_config: TrainConfig, train_images: np.ndarray,
        train_labels: np.ndarray, out_dir: Path, *, batches: Callable[[int], Iterator] | None = None,
        val: tuple[np.ndarray, np.ndarray] | None = None, initial_variables: dict | None = None,
        resume: bool = False, meta: dict | None = None, stop_at_step: int | None = None,
        on_step: Callable[[int, dict], None] | None = None,
        on_epoch: Callable[[int, dict], None] | None = None,
        augment_config: AugmentConfig | None = None, mesh: Any = None,
        fsdp: bool = False, log_every: int = 10, progress: bool = True,
        write_logs: bool = True) -> FitResult:
    """Train ``FreespaceNet(model_config)``, checkpointing and logging into ``out_dir``.

    Args:
      train_images / train_labels: the training set at model size, ``(N, S, S, 3)`` and
        ``(N, S, S) uint8`` (:func:`fsjax.data.prepare`); batches are drawn from them.
      batches: optional ``start_step -> iterator`` of ``(images (B,S,S,3), labels (B,S,S))``
        replacing the default :func:`fsjax.data.random_batches` of the arrays; the batch at
        step k must depend only on k (so resuming is exact).
      val: ``(frames (N,H,W,3) uint8, labels (N,H,W) uint8)`` whole frames for validation.
      initial_variables: e.g. the ImageNet backbone merged in; ignored when resuming.
      resume: continue from the latest checkpoint in ``out_dir``.
      stop_at_step: end early at this step (checkpointing there), as if killed cleanly.
      on_step / on_epoch: callbacks ``(step, {"loss","lr","grad_norm"})`` — called for every
        step, in groups every ``log_every`` steps — and ``(epoch, val metrics)``.
      mesh: a :func:`fsjax.distributed.data_mesh` to train data-parallel on (default: the
        plain one-device step); checkpoints restore onto the mesh whatever device count
        saved them.
      fsdp: shard parameters and optimizer state over the mesh instead of replicating them.
      log_every: fetch the step metrics from the device every this many steps (and before
        every checkpoint); between fetches the host does not wait for the device.
      progress / write_logs: the progress bar, and ``metrics.jsonl`` + TensorBoard
        (:class:`fsjax.train_log.TrainLog`), written by process 0 only.

    Raises:
      FsjaxError: the loss or the gradient became NaN or infinite; the last checkpoint (all
        finite, written before that step) is kept.
    """
    out_dir = Path(out_dir)
    check_integer(log_every, "fit: field 'log_every'")
    last = checkpoint.manager(out_dir / checkpoint.LAST, keep=train_config.keep)
    best = checkpoint.manager(out_dir / checkpoint.BEST, keep=1)
    augment = augment_config or AugmentConfig()
    resuming = resume and checkpoint.check_resume(out_dir / checkpoint.LAST, model_config,
                                                  train_config, augment) is not None
    if batches is None:
        sharding = None if mesh is None else distributed.batch_sharding(mesh)
        batches = functools.partial(random_batches, train_images, train_labels,
                                    train_config.batch_size, train_config.seed, sharding=sharding)
    if train_config.precise_bn and jax.process_count() > 1:
        raise FsjaxError("train config: field 'precise_bn' works in one process only "
                         "(set it to 0 for multi-process training)")
    if train_config.bn_init == "data" and not resuming:
        initial_variables = _bn_init_from_batches(model_config, train_config, initial_variables,
                                                  batches)
    state = create_train_state(model_config, train_config, initial_variables)
    if mesh is not None:
        distributed.check_batch_size(train_config.batch_size, mesh, "train config: batch_size")
        state = shard_state(state, model_config, train_config, mesh, fsdp)  # restore lands sharded
    meta = dict(meta or {})
    meta.update(model_config=to_dict(model_config), train_config=to_dict(train_config),
                augment_config=to_dict(augment))
    best_miou = -1.0
    if resuming:
        tree, saved_meta = checkpoint.restore(last, last.latest_step(), state_tree(state))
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
    lead = jax.process_index() == 0
    log = None
    if lead and (progress or write_logs):
        log = TrainLog(out_dir, train_config.total_steps, start, train_config.batch_size, spe,
                       progress=progress, files=write_logs)
    pending: list[tuple[int, dict]] = []  # step metrics still on the device

    def fetch() -> None:
        """Bring the pending step metrics to the host, stop on a non-finite one, log them."""
        records = [(done, {k: float(v) for k, v in values.items()})
                   for done, values in jax.device_get(pending)]
        pending.clear()
        bad = next(((i, key) for i, (_, values) in enumerate(records)
                    for key in ("loss", "grad_norm") if not math.isfinite(values[key])), None)
        good = records if bad is None else records[:bad[0]]
        if log is not None:
            log.steps(good)
        if on_step is not None:
            for done, values in good:
                on_step(done, values)
        if bad is not None:
            # raised before this step is saved: the last checkpoint keeps finite parameters
            done, values = records[bad[0]]
            what = {"loss": "loss", "grad_norm": "gradient"}[bad[1]]
            raise FsjaxError(f"step {done}: the {what} became {values[bad[1]]}; "
                             f"training stopped, the last good checkpoint in "
                             f"{out_dir / checkpoint.LAST} is kept")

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
            pending.append((done, metrics))
            epoch_end = done % spe == 0
            validate = (epoch_end and val is not None and train_config.eval_every
                        and (done // spe) % train_config.eval_every == 0)
            periodic = train_config.checkpoint_every and done % train_config.checkpoint_every == 0
            saving = validate or periodic or (epoch_end and not train_config.checkpoint_every) \
                or done == total
            if saving or len(pending) >= log_every:
                fetch()
            if done == train_config.total_steps and train_config.precise_bn:
                state = _with_precise_batch_stats(model_config, train_config, state, batches)
            val_metrics = None
            if validate:
                val_metrics = evaluate.evaluate(model, eval_variables(state),
                                                val[0], val[1], batch_size=eval_batch,
                                                confusion_fn=confusion_fn)
                history.append(dict(step=done, epoch=done // spe, **val_metrics))
                if log is not None:
                    log.validation(done // spe, val_metrics)
                if on_epoch is not None:
                    on_epoch(done // spe, val_metrics)
            if saving:
                save(done, val_metrics)
    finally:
        if hasattr(iterator, "close"):
            iterator.close()  # stop the prefetch thread before the interpreter exits
        if log is not None:
            log.close()
    last.close()
    best.close()
    return FitResult(state=state, history=history, best_miou=best_miou)


def train_and_evaluate(data: str, out_dir: Path, model_config: ModelConfig,
                       train_config: TrainConfig, *, val_data: str | None = None,
                       val_split: str = "val", pretrained: str | Path | None = None,
                       init: str | Path | None = None, resume: bool = False, fsdp: bool = False,
                       stop_at_step: int | None = None, log_every: int = 10,
                       progress: bool = True,
                       augment_config: AugmentConfig | None = None) -> FitResult:
    """What ``fsjax train`` does, from Python: datasets by spec -> :func:`fit` on every device.

    Args:
      data: dataset spec (``camvid:PATH``, ``folder:PATH``, ``synthetic:?...``); its train split
        is trained on.
      out_dir: the run's folder (checkpoints, ``best/``, metrics.jsonl, tensorboard/).
      val_data / val_split: the validation set (default: ``data``'s val split; none is fine
        when ``data`` has none and ``val_data`` is not given).
      pretrained: a MobileNetV2 ``.tflite`` for the backbone, ImageNet or DeepLabV3+ ADE20K
        (:func:`fsjax.pretrained.load_into`; else from scratch, with a warning).
      init: a checkpoint folder to start from (e.g. a model trained on synthetic scenes,
        fine-tuned here on a few real frames); its model config must match.
      resume: continue the run in ``out_dir`` exactly where it stopped.
    """
    from fsjax import pretrained as pretrained_lib
    from fsjax.data.batches import prepare
    from fsjax.data.spec import load_dataset

    out_dir = Path(out_dir)
    mesh = distributed.data_mesh()  # every device of every process, batch split over them
    distributed.check_batch_size(train_config.batch_size, mesh)
    lead = jax.process_index() == 0
    if pretrained and not Path(pretrained).is_file():
        raise FsjaxError(f"{pretrained}: pretrained file not found")
    if pretrained and init:
        raise FsjaxError("train: give either init (a checkpoint) or pretrained (a TFLite file), "
                         "not both")
    if pretrained:
        model_config.require_full_size(f"{pretrained}: the pretrained MobileNetV2")
    if train_config.freeze_backbone and not (pretrained or init or resume):
        raise FsjaxError("train config: field 'freeze_backbone' keeps the backbone as loaded: "
                         "give pretrained (a TFLite file) or init (a checkpoint), else it would "
                         "stay random")
    resuming = resume and checkpoint.check_resume(  # before any dataset is loaded
        out_dir / checkpoint.LAST, model_config, train_config,
        augment_config or AugmentConfig()) is not None
    if not resume and (out_dir / checkpoint.LAST).is_dir() and any((out_dir / checkpoint.LAST).iterdir()):
        raise FsjaxError(f"{out_dir}: already holds a training run; pass --resume to continue it, "
                         f"or choose another --out")
    train_set = load_dataset(data, "train")
    val_spec = val_data or data
    val_set = None
    if train_config.eval_every:  # with --eval-every 0 it is never scored: do not load (render) it
        try:
            val_set = load_dataset(val_spec, val_split)
        except FsjaxError as error:
            if val_data:
                raise
            _warn(f"no validation set ({error}); training without validation")
    images, labels = prepare(train_set, model_config.size, model_config.keep)

    initial = None
    if not resuming:
        initial = init_variables(model_config, jax.random.PRNGKey(train_config.seed))
        if init:
            initial = _variables_from(init, model_config)
        elif pretrained:
            initial = pretrained_lib.load_into(initial, pretrained)
        else:
            _warn("no --pretrained TFLITE given; training the backbone from scratch "
                  "(see README, 'Pretrained weights')")
    if lead:
        print(f"fsjax train: {len(images)} training frames from {data}"
              + (f", {len(val_set.frames)} validation frames ({val_split})" if val_set else "")
              + f"; {train_config.epochs} epochs x {train_config.steps_per_epoch} steps of "
              f"{train_config.batch_size}; {distributed.describe(mesh)}{', fsdp' if fsdp else ''}: "
              f"{', '.join(str(d) for d in jax.local_devices())}"
              + (f" (process {jax.process_index()} of {jax.process_count()})"
                 if jax.process_count() > 1 else ""), file=sys.stderr)
    return fit(model_config, train_config, images, labels, out_dir,
               val=(val_set.frames, val_set.labels) if val_set else None,
               initial_variables=initial, resume=resuming,
               meta={"data": data, "val_data": val_spec if val_set else None,
                     "pretrained": str(pretrained) if pretrained else None,
                     "init": str(init) if init else None},
               stop_at_step=stop_at_step, mesh=mesh, fsdp=fsdp, log_every=log_every,
               progress=progress, augment_config=augment_config)


def _variables_from(folder: str | Path, model_config: ModelConfig) -> dict:
    """A checkpoint's ``{'params', 'batch_stats'}`` to start a new run from (``--init``)."""
    saved_config, variables, _ = checkpoint.load_for_inference(Path(folder))
    differs = {k: (v, getattr(model_config, k)) for k, v in to_dict(saved_config).items()
               if k != "dtype" and getattr(model_config, k) != v}
    if differs:
        listed = ", ".join(f"{k}: checkpoint {a!r}, requested {b!r}" for k, (a, b) in differs.items())
        raise FsjaxError(f"{folder}: init checkpoint has another model ({listed})")
    return jax.device_put(variables)


def _warn(message: str) -> None:
    if jax.process_index() == 0:
        print(f"fsjax: warning: {message}", file=sys.stderr)
