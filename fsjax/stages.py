"""FreespaceNet cut into stages, for any ModelConfig: each stage's multiply-adds and, jitted
alone on the previous stage's output, its time (``fsjax info --layers [--time]``).

A stage is one unit of the network: the stem, each backbone block, each head block, the 1x1
after them, each pyramid branch and the pyramid's fuse, each upsampling, the aux convolutions,
the concatenation, the decoder conv and the classifier. Its multiply-adds are those of the
convolutions under its module path (:func:`fsjax.model.layer_macs`, the count behind
:func:`fsjax.model.count_flops`), so the stages' figures add up to the network's. Chained in
order, the stages compute the network's logits (tests/test_stages.py).
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from fsjax import model, ops
from fsjax.config import ModelConfig


class Stage(NamedTuple):
    """One stage: ``run(variables_at_path, *state[inputs]) -> state[output]``, where the state
    starts as ``{"image", "aux"}`` and ``path`` is where its variables (and its convolutions'
    module paths) live; ``()`` for a stage without weights."""

    name: str
    path: tuple[str, ...]
    inputs: tuple[str, ...]
    output: str | tuple[str, ...]  # a tuple: the run returns one array for each name
    run: Callable


def _module(module: nn.Module, after: Callable = lambda y: y) -> Callable:
    return lambda variables, x: after(module.apply(variables, x))


def stages(config: ModelConfig, kernels: Any = None) -> list[Stage]:
    """FreespaceNet(config)'s stages in the order it runs them (the structure of
    :class:`fsjax.model.FreespaceNet`, unit by unit); ``kernels`` as
    :func:`fsjax.model.select_kernels`."""
    kernels = model.select_kernels(kernels)
    dtype = jnp.bfloat16 if config.dtype == "bfloat16" else jnp.float32
    wide = functools.partial(model.channels, width=config.width)
    conv = functools.partial(model.Conv, kernels=kernels, dtype=dtype)
    unit = functools.partial(model.ConvBN, config=config, kernels=kernels)

    def stage(path, inputs, output, run):
        return Stage("/".join(path) or output, path, inputs, output, run)

    out = [stage(("backbone", "stem"), ("image",), "x", _module(unit(wide(32), 3, 2)))]
    if config.decoder == "deeplab":
        return out + _deeplab_stages(config, kernels, conv, stage)
    blocks = model.block_settings(model.FEATURE_BLOCKS, config.width, config.blocks_per_stage)
    for i, (expansion, filters, stride) in enumerate(blocks):
        block = model.InvertedResidual(expansion, filters, stride, config, kernels)
        out.append(stage(("backbone", f"block_{i}"), ("x",), "x", _module(block)))
    for i, (expansion, filters, stride) in enumerate(model.HEAD_BLOCKS[:config.blocks_per_stage or None]):
        block = model.InvertedResidual(expansion, wide(filters), stride, config, kernels)
        out.append(stage((f"head_block_{i}",), ("x",), "x", _module(block)))
    out.append(stage(("head_conv",), ("x",), "x", _module(unit(wide(256), 1))))
    if config.pyramid:
        branches = [("branch_1x1", conv(wide(256), 1))]
        branches += [(f"branch_d{rate}", conv(wide(256), 3, dilation=rate)) for rate in model.AtrousPyramid.rates]
        for name, layer in branches:
            out.append(stage(("pyramid", name), ("x",), name, _module(layer, nn.relu)))
        fuse = conv(wide(256), 1)
        out.append(stage(("pyramid", "fuse"), tuple(name for name, _ in branches), "x",
                         lambda variables, *ys: nn.relu(fuse.apply(variables, jnp.concatenate(ys, axis=-1)))))
    out.append(stage(("upsample_features",), ("x",), "x",
                     _module(model.feature_upsampler(config, kernels, dtype)())))
    if config.aux:
        out.append(stage(("aux_conv",), ("aux",), "a", _module(conv(wide(128), 3, 2), nn.relu)))
        out.append(stage(("aux_project",), ("a",), "a", _module(conv(wide(128), 1), nn.relu)))
        out.append(stage((), ("x", "a"), "concatenate",
                         lambda variables, x, a: jnp.concatenate([x, a.astype(x.dtype)], axis=-1)))
    # the concatenation's output is the main path again
    inputs = ("concatenate",) if config.aux else ("x",)
    for name, layer, relu in model.decoder_layers(config, kernels, dtype):
        out.append(stage((name,), inputs, "x", _module(layer(), nn.relu if relu else lambda y: y)))
        inputs = ("x",)
    out.append(stage(("classifier",), ("x",), "x", _module(conv(2, 1))))
    out.append(stage(("upsample_logits",), ("x",), "x",
                     _module(model.Upsample4(2, kernels, dtype), lambda y: y.astype(jnp.float32))))
    return out


def _deeplab_stages(config: ModelConfig, kernels, conv, stage) -> list[Stage]:
    """After the stem, decoder "deeplab"'s stages: each backbone block (the tapped one outputs
    the stride-4 features too, as ``("x", "low")``), the whole DeepLabV3+ head, the classifier and
    the resize to the input size."""
    out = []
    settings, tap_block = model.deeplab_blocks(config)
    for i, (expansion, filters, stride, dilation) in enumerate(settings):
        tap = i == tap_block
        block = model.InvertedResidual(expansion, filters, stride, config, kernels, dilation, tap=tap)
        out.append(stage(("backbone", f"block_{i}"), ("x",), ("x", "low") if tap else "x",
                         _module(block)))
    head = model.DeepLabHead(config, kernels)
    out.append(stage(("head",), ("x", "low"), "x", lambda variables, x, low: head.apply(variables, x, low)))
    out.append(stage(("classifier",), ("x",), "x", _module(conv(2, 1))))
    size = config.size
    out.append(Stage("resize_logits", (), ("x",), "x", lambda variables, x: ops.resize_asymmetric(
        x, size, size).astype(jnp.float32)))
    return out


def _owns(stage: Stage, layer: str) -> bool:
    prefix = "/".join(stage.path)
    return bool(prefix) and (layer == prefix or layer.startswith(prefix + "/"))


def stage_macs(config: ModelConfig) -> list[dict]:
    """``[{"stage", "macs", "layers": {module path: MACs}}]`` per stage, from
    :func:`fsjax.model.layer_macs` (shapes only)."""
    layers = model.layer_macs(config)
    rows = []
    for stage in stages(config, "xla"):
        own = {path: macs for path, macs in layers.items() if _owns(stage, path)}
        rows.append({"stage": stage.name, "macs": sum(own.values()), "layers": own})
    return rows


def _variables_at(variables, path: tuple[str, ...]) -> dict:
    if not path:
        return {}
    out = {}
    for collection, tree in variables.items():
        for key in path:
            tree = tree.get(key) if hasattr(tree, "get") else None
            if tree is None:
                break
        if tree is not None:
            out[collection] = tree
    return out


def chain(config: ModelConfig, variables, image, aux=None, kernels: Any = None):
    """``[(stage, jitted fn, its input arrays)]`` and the final logits: every stage jitted
    alone with its weights frozen in, run in order on the previous stages' real outputs."""
    state = jax.device_put({"image": image, **({"aux": aux} if config.aux else {})})
    runs = []
    for stage in stages(config, kernels):
        fn = jax.jit(functools.partial(stage.run, _variables_at(variables, stage.path)))
        args = tuple(state[name] for name in stage.inputs)
        runs.append((stage, fn, args))
        result = fn(*args)
        state.update(zip(stage.output, result) if isinstance(stage.output, tuple)
                     else [(stage.output, result)])
    return runs, state["x"]


def time_stages(config: ModelConfig, variables, repeats: int = 20, seed: int = 0) -> dict:
    """Median seconds of every stage and of the whole network on random inputs, timed in
    interleaved rounds (:func:`fsjax.bench.time_fns`), and the largest difference between the
    chained stages' logits and the network's: ``{"seconds": {stage: s}, "network_s",
    "max_abs_diff"}``."""
    from fsjax import bench

    image, aux = bench.random_inputs(config, 1, seed)
    runs, chained = chain(config, variables, image, aux)
    network = jax.jit(model.inference_fn(config, variables))
    logits = network(image, aux)
    fns = {stage.name: functools.partial(fn, *args) for stage, fn, args in runs}
    fns[" network"] = lambda: network(image, aux)  # no stage has a leading space
    timings = bench.time_fns(fns, repeats)
    return {"seconds": {name: t.median_s for name, t in timings.items() if name != " network"},
            "network_s": timings[" network"].median_s,
            "max_abs_diff": float(jnp.max(jnp.abs(chained - logits)))}
