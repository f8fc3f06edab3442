"""Training throughput (images/s) of the data-parallel train step at 1, 2, 4 devices.

Each device count runs in its own subprocess. On CPU the devices are XLA host devices
(``--xla_force_host_platform_device_count=N``): they split the same cores, so the figures show
the mechanism and its overhead, not a speed-up. On a multi-GPU/TPU host pass ``--platform
gpu`` (or ``tpu``): the mesh then takes the first N real devices.

    python experiments/scaling.py --size 224 --batch-size 8 --devices 1 2 4

prints a markdown table (and, with ``--json``, one JSON object per line).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time


def measure(size: int, batch: int, steps: int, devices: int, fsdp: bool) -> dict:
    """In this process: compile, warm up, then time ``steps`` sharded train steps."""
    import jax
    import numpy as np

    from fsjax import distributed, train
    from fsjax.config import ModelConfig, TrainConfig

    mesh = distributed.data_mesh(jax.devices()[:devices])
    model_config = ModelConfig(size=size)
    train_config = TrainConfig(batch_size=batch, augment=True)
    state = train.create_train_state(model_config, train_config)
    state = train.shard_state(state, model_config, train_config, mesh, fsdp)
    step = train.make_train_step(model_config, train_config, None, mesh, fsdp)
    rng = np.random.default_rng(0)
    sharding = distributed.batch_sharding(mesh)
    images = jax.device_put(rng.integers(0, 256, (batch, size, size, 3), dtype=np.uint8), sharding)
    labels = jax.device_put(rng.integers(0, 2, (batch, size, size), dtype=np.uint8), sharding)
    started = time.perf_counter()
    state, metrics = step(state, images, labels)  # compiles
    jax.block_until_ready(metrics)
    compile_s = time.perf_counter() - started
    state, metrics = step(state, images, labels)
    jax.block_until_ready(metrics)
    started = time.perf_counter()
    for _ in range(steps):
        state, metrics = step(state, images, labels)
    jax.block_until_ready((state.params, metrics))
    elapsed = time.perf_counter() - started
    return {"devices": devices, "platform": jax.devices()[0].platform,
            "device_kind": jax.devices()[0].device_kind, "size": size, "batch": batch,
            "steps": steps, "fsdp": fsdp, "step_ms": 1000 * elapsed / steps,
            "images_per_s": batch * steps / elapsed, "compile_s": compile_s}


def run_child(args, devices: int) -> dict:
    env = dict(os.environ)
    if args.platform == "cpu":
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") +
                            f" --xla_force_host_platform_device_count={devices}").strip()
        env["JAX_PLATFORMS"] = "cpu"
    command = [sys.executable, __file__, "--child", str(devices), "--size", str(args.size),
               "--batch-size", str(args.batch_size), "--steps", str(args.steps)] + (["--fsdp"] if args.fsdp else [])
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=args.timeout)
    if done.returncode != 0:
        raise SystemExit(f"scaling: {devices} devices failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    from fsjax.argtypes import add_old_spelling, positive_int

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=224, help="input size (default 224)")
    add_old_spelling(parser, "--batch", parser.add_argument(
        "--batch-size", type=positive_int, default=8, help="global batch size (default 8)"))
    parser.add_argument("--steps", type=int, default=5, help="timed steps (default 5)")
    parser.add_argument("--devices", type=int, nargs="+", default=[1, 2, 4])
    parser.add_argument("--platform", default="cpu", choices=("cpu", "gpu", "tpu"))
    parser.add_argument("--fsdp", action="store_true", help="shard parameters and optimizer state")
    parser.add_argument("--timeout", type=int, default=3600, help="seconds per device count")
    parser.add_argument("--json", action="store_true", help="also print each row as JSON")
    parser.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(measure(args.size, args.batch_size, args.steps, args.child, args.fsdp)))
        return 0
    rows = [run_child(args, n) for n in args.devices]
    base = rows[0]["images_per_s"]
    print(f"| devices ({rows[0]['platform']}, {rows[0]['device_kind']}) | global batch | step ms "
          f"| images/s | vs {rows[0]['devices']} device(s) | compile s |")
    print("|---:|---:|---:|---:|---:|---:|")
    for row in rows:
        print(f"| {row['devices']} | {row['batch']} | {row['step_ms']:.0f} | {row['images_per_s']:.2f} "
              f"| {row['images_per_s'] / base:.2f}x | {row['compile_s']:.0f} |")
    if args.json:
        for row in rows:
            print(json.dumps(row))
    return 0


if __name__ == "__main__":
    sys.exit(main())
