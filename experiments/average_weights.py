"""One network from several runs of the same architecture: their weights averaged.

    python experiments/average_weights.py OUT RUN RUN [RUN ...]

Each RUN is read as ``--checkpoint`` reads it (its ``best/`` or latest checkpoint, EMA weights
where it has them); every parameter and BatchNorm statistic of OUT is the mean of the runs'.
OUT is a run folder every command takes (``fsjax eval --checkpoint OUT``). Averaging only makes
sense for runs fine-tuned from the same start; runs of different model configs are refused.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import numpy as np

from fsjax.checkpoint import load_for_inference, write_model
from fsjax.config import ModelConfig
from fsjax.errors import FsjaxError


def average(variables: list[dict]) -> dict:
    """The element-wise mean of variable trees of one structure, in float32."""
    return jax.tree_util.tree_map(
        lambda *leaves: np.mean(np.stack([np.asarray(x, np.float32) for x in leaves]), axis=0),
        *variables)


def average_runs(runs: list[Path]) -> tuple[ModelConfig, dict]:
    """The runs' shared model config and their averaged variables."""
    loaded = [load_for_inference(run) for run in runs]
    config = loaded[0][0]
    for run, (other, _, _) in zip(runs[1:], loaded[1:]):
        if other != config:
            raise FsjaxError(f"{run}: its model config differs from {runs[0]}'s; only runs of one "
                             f"architecture can be averaged")
    return config, average([variables for _, variables, _ in loaded])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("out", type=Path, help="the run folder to write")
    parser.add_argument("runs", type=Path, nargs="+", help="two or more training runs")
    args = parser.parse_args(argv)
    if len(args.runs) < 2:
        parser.exit(2, "average_weights.py: error: runs: give two or more\n")
    if args.out.exists():
        parser.exit(2, f"average_weights.py: error: {args.out}: exists; give a new folder\n")
    try:
        config, variables = average_runs(args.runs)
    except FsjaxError as error:
        parser.exit(2, f"average_weights.py: error: {error}\n")
    write_model(args.out, config, variables)
    print(f"{args.out}: the mean of {len(args.runs)} runs' weights")
    return 0


if __name__ == "__main__":
    sys.exit(main())
