"""Where FreespaceNet's inference time goes: each stage of the network jitted on its own.

Every stage (backbone, head, pyramid, upsampling, aux branch, concatenation, decoder conv,
classifier + final upsampling) runs with its weights frozen in, on the previous stage's real
output, and all of them and the whole network are timed interleaved (fsjax.bench.time_fns,
median of ``--repeats``). Chaining the stages reproduces the network's output (checked here
before timing, and by tests/test_experiments.py).

    python experiments/stage_times.py                      # 224, float32
    python experiments/stage_times.py --size 512 --dtype bfloat16 --json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))  # fsjax from the checkout, also when loaded by path

import flax.linen as nn  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from fsjax import bench  # noqa: E402
from fsjax import model as fsmodel  # noqa: E402
from fsjax.config import ModelConfig  # noqa: E402
from fsjax.errors import FsjaxError  # noqa: E402


def stage_functions(config: ModelConfig, variables) -> list[tuple[str, callable]]:
    """``[(name, fn)]``: FreespaceNet's forward pass cut into stages; ``fn(state) -> state``
    where the state is a dict of the arrays computed so far (``image``, ``aux`` to start)."""
    params, stats = variables["params"], variables.get("batch_stats", {})
    dtype = jnp.bfloat16 if config.dtype == "bfloat16" else jnp.float32

    def sub(name):
        return {"params": params[name], **({"batch_stats": stats[name]} if name in stats else {})}

    kernels = fsmodel.select_kernels()

    def backbone(s):
        features = fsmodel.MobileNetV2Features(fsmodel.FEATURE_BLOCKS, config, kernels)
        return {**s, "x": features.apply(sub("backbone"), s["image"])}

    def head(s):
        x = s["x"]
        for name in ("head_block_0", "head_block_1"):
            x = fsmodel.InvertedResidual(6, 160, 1, config, kernels).apply(sub(name), x)
        return {**s, "x": fsmodel.ConvBN(256, 1, config=config, kernels=kernels).apply(sub("head_conv"), x)}

    def pyramid(s):
        return {**s, "x": fsmodel.AtrousPyramid(kernels=kernels, dtype=dtype).apply(sub("pyramid"), s["x"])}

    def upsample(s):
        return {**s, "x": fsmodel.Upsample4(256, kernels, dtype).apply(sub("upsample_features"), s["x"])}

    def aux(s):
        a = nn.relu(fsmodel.Conv(128, 3, 2, kernels=kernels, dtype=dtype).apply(sub("aux_conv"), s["aux"]))
        return {**s, "a": nn.relu(fsmodel.Conv(128, 1, kernels=kernels, dtype=dtype).apply(sub("aux_project"), a))}

    def concat(s):
        return {"x": jnp.concatenate([s["x"], s["a"].astype(s["x"].dtype)], axis=-1)}

    def decoder(s):
        conv = fsmodel.Conv(256, 3, kernels=kernels, dtype=dtype)
        return {"x": nn.relu(conv.apply(sub("decoder_conv"), s["x"]))}

    def tail(s):
        x = fsmodel.Conv(2, 1, kernels=kernels, dtype=dtype).apply(sub("classifier"), s["x"])
        return {"x": fsmodel.Upsample4(2, kernels, dtype).apply(sub("upsample_logits"), x).astype(jnp.float32)}

    stages = [("backbone", backbone), ("head", head)]
    if config.pyramid:
        stages.append(("pyramid", pyramid))
    stages.append(("upsample_features", upsample))
    if config.aux:
        stages += [("aux branch", aux), ("concatenate", concat)]
    return stages + [("decoder_conv", decoder), ("classifier+upsample", tail)]


def measure(config: ModelConfig, repeats: int, seed: int = 0) -> dict:
    """Median ms of every stage and of the whole network (timed interleaved), and the largest
    difference between the chained stages' logits and the network's."""
    variables = fsmodel.init_variables(ModelConfig(size=config.size, aux=config.aux, pyramid=config.pyramid),
                                       jax.random.PRNGKey(seed))
    image, aux = bench.random_inputs(config, 1, seed)
    state = {"image": jnp.asarray(image), **({"aux": jnp.asarray(aux)} if aux is not None else {})}
    runs = {}
    for name, fn in stage_functions(config, variables):
        jitted = jax.jit(fn)
        runs[name] = (lambda jitted=jitted, state=state: jitted(state))
        state = jitted(state)
    network = jax.jit(fsmodel.inference_fn(config, variables))
    logits = network(image, aux)
    runs["whole network"] = lambda: network(image, aux)
    timings = bench.time_fns(runs, repeats)
    return {"size": config.size, "dtype": config.dtype, "repeats": repeats,
            "max_abs_diff": float(jnp.max(jnp.abs(state["x"] - logits))),
            "ms": {name: 1e3 * t.median_s for name, t in timings.items()}}


def format_table(result: dict) -> str:
    stages = {k: v for k, v in result["ms"].items() if k != "whole network"}
    total = sum(stages.values())
    lines = [f"FreespaceNet {result['size']}x{result['size']} {result['dtype']}, batch 1, median of "
             f"{result['repeats']} interleaved runs", "", "| stage | ms | share |", "|---|---|---|"]
    lines += [f"| {name} | {ms:.2f} | {100 * ms / total:.0f} % |" for name, ms in stages.items()]
    lines += [f"| sum of stages | {total:.2f} | |", f"| whole network | {result['ms']['whole network']:.2f} | |"]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=224, help="input size, a multiple of 16 (default 224)")
    parser.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32")
    parser.add_argument("--repeats", type=int, default=20, help="timed rounds (default 20)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        print("stage_times: --repeats must be at least 1", file=sys.stderr)
        return 2
    try:
        config = ModelConfig(size=args.size, dtype=args.dtype)
    except FsjaxError as error:
        print(f"stage_times: {error}", file=sys.stderr)
        return 2
    result = measure(config, args.repeats)
    if result["max_abs_diff"] > (5e-2 if args.dtype == "bfloat16" else 1e-4):
        print(f"stage_times: the chained stages differ from the network by {result['max_abs_diff']:.3g}",
              file=sys.stderr)
        return 1
    print(json.dumps(result) if args.json else format_table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
