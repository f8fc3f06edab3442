"""The ``fsjax`` command: info (and, as they land: train, eval, infer, bench, demo, export).

Mistakes a user can make (bad file, bad flag value) print one line naming the file or field
and exit with status 2; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys

from fsjax.errors import FsjaxError


def _model_config_from_args(args, size: int):
    from fsjax.config import ModelConfig
    return ModelConfig(size=size, aux=not args.no_aux, pyramid=not args.no_pyramid,
                       dtype=args.dtype, relu6_as_relu=args.relu6_as_relu)


def cmd_info(args) -> int:
    """Print the model configuration, parameter count and FLOPs per frame for each size."""
    import jax

    from fsjax import __version__, model
    from fsjax.config import to_dict

    rows = []
    for size in args.size:
        config = _model_config_from_args(args, size)
        variables = model.abstract_variables(config)
        rows.append({"config": to_dict(config),
                     "parameters": model.count_params(variables["params"]),
                     "flops_per_frame": model.count_flops(config)})
    if args.json:
        print(json.dumps({"fsjax": __version__, "jax": jax.__version__,
                          "devices": [str(d) for d in jax.devices()], "models": rows}, indent=2))
        return 0
    print(f"fsjax {__version__}  jax {jax.__version__}  python {platform.python_version()}")
    print(f"devices: {', '.join(str(d) for d in jax.devices())}")
    for row in rows:
        c = row["config"]
        print(f"\nFreespaceNet  size {c['size']}x{c['size']}  aux {'on' if c['aux'] else 'off'}  "
              f"pyramid {'on' if c['pyramid'] else 'off'}  dtype {c['dtype']}  "
              f"relu6 {'relu(x)-relu(x-6)' if c['relu6_as_relu'] else 'clip'}")
        print(f"  parameters       {row['parameters']:>14,d}  ({row['parameters'] / 1e6:.2f} M)")
        print(f"  FLOPs per frame  {row['flops_per_frame']:>14,d}  ({row['flops_per_frame'] / 1e9:.2f} G"
              f" = {row['flops_per_frame'] / 2e9:.2f} G multiply-adds)")
    return 0


def _size(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--size must be an integer, got {text!r}") from None
    if value < 32 or value % 16:
        raise argparse.ArgumentTypeError(f"--size must be a multiple of 16 and at least 32, got {value}")
    return value


def _add_model_flags(parser: argparse.ArgumentParser, multiple_sizes: bool = False) -> None:
    if multiple_sizes:
        parser.add_argument("--size", type=_size, nargs="+", default=[224],
                            help="input size(s) in pixels, multiples of 16 (default 224)")
    else:
        parser.add_argument("--size", type=_size, default=224, help="input size in pixels (default 224)")
    parser.add_argument("--no-aux", action="store_true", help="drop the Sobel/Laplacian input branch")
    parser.add_argument("--no-pyramid", action="store_true", help="drop the atrous pyramid")
    parser.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32",
                        help="compute dtype (default float32)")
    parser.add_argument("--relu6-as-relu", action="store_true",
                        help="write ReLU6 as relu(x) - relu(x - 6) (the paper's TensorRT rewrite)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fsjax", description="Real-time freespace segmentation (obstacles and drop-offs) in JAX.")
    parser.add_argument("--debug", action="store_true", help="show tracebacks for errors")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    info = commands.add_parser("info", help="model configuration, parameter count and FLOPs")
    _add_model_flags(info, multiple_sizes=True)
    info.add_argument("--json", action="store_true", help="print one JSON object")
    info.set_defaults(run=cmd_info)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.run(args)
    except FsjaxError as error:
        if args.debug:
            raise
        print(f"fsjax: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("fsjax: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
