"""The ``fsjax`` command: info (and, as they land: train, eval, infer, bench, demo, export).

Mistakes a user can make (bad file, bad flag value) print one line naming the file or field
and exit with status 2; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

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


def _progress_bar(total: int, initial: int, description: str):
    from tqdm import tqdm
    return tqdm(total=total, initial=initial, desc=description, unit="step", dynamic_ncols=True,
                file=sys.stderr, smoothing=0.1)


def _check_writable(out: Path) -> None:
    """Fail before any work when the output folder cannot be created or written."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".fsjax-write-test"
        probe.write_bytes(b"0" * 4096)
        probe.unlink()
    except OSError as error:
        raise FsjaxError(f"{out}: output folder is not writable ({error.strerror or error})") from None


def cmd_train(args) -> int:
    """Train FreespaceNet on a dataset spec, with validation, logs and checkpoints."""
    import jax

    from fsjax import checkpoint, model, pretrained, train
    from fsjax.config import TrainConfig, to_dict
    from fsjax.data.batches import prepare, random_batches
    from fsjax.data.spec import load_dataset

    out = Path(args.out)
    model_config = _model_config_from_args(args, args.size)
    train_config = TrainConfig(epochs=args.epochs, samples_per_epoch=args.samples_per_epoch,
                               batch_size=args.batch_size, learning_rate=args.lr, loss=args.loss,
                               seed=args.seed, augment=not args.no_augment,
                               checkpoint_every=args.checkpoint_every, keep=args.keep,
                               eval_every=args.eval_every)
    if args.pretrained and not Path(args.pretrained).is_file():
        raise FsjaxError(f"{args.pretrained}: --pretrained file not found")
    _check_writable(out)
    resuming = args.resume and (out / checkpoint.LAST).is_dir()
    if not args.resume and (out / checkpoint.LAST).is_dir() and any((out / checkpoint.LAST).iterdir()):
        raise FsjaxError(f"{out}: already holds a training run; pass --resume to continue it, "
                         f"or choose another --out")

    train_set = load_dataset(args.data, "train")
    val_spec = args.val_data or args.data
    try:
        val_set = load_dataset(val_spec, args.val_split)
    except FsjaxError as error:
        if args.val_data:
            raise
        print(f"fsjax: warning: no validation set ({error}); training without validation", file=sys.stderr)
        val_set = None
    images, labels = prepare(train_set, model_config.size)

    initial = None
    if not resuming:
        initial = model.init_variables(model_config, jax.random.PRNGKey(args.seed))
        if args.pretrained:
            initial = pretrained.load_into(initial, args.pretrained)
        else:
            print("fsjax: warning: no --pretrained TFLITE given; training the backbone from scratch "
                  "(see README, 'Pretrained weights')", file=sys.stderr)

    print(f"fsjax train: {len(images)} training frames from {args.data}"
          + (f", {len(val_set.frames)} validation frames ({args.val_split})" if val_set else "")
          + f"; {train_config.epochs} epochs x {train_config.steps_per_epoch} steps of "
          f"{train_config.batch_size}; devices: {', '.join(str(d) for d in jax.devices())}", file=sys.stderr)
    log_path = out / "metrics.jsonl"
    from tensorboardX import SummaryWriter
    board = SummaryWriter(str(out / "tensorboard"))
    bar = None
    timing = {"t": time.perf_counter(), "step": None}

    def on_step(step, values):
        nonlocal bar
        if bar is None:
            bar = _progress_bar(train_config.total_steps, step - 1, "train")
        now = time.perf_counter()
        images_per_s = train_config.batch_size / max(now - timing["t"], 1e-9)
        timing["t"] = now
        bar.update(1)
        bar.set_postfix(loss=f"{values['loss']:.4f}", lr=f"{values['lr']:.2e}", img_s=f"{images_per_s:.1f}")
        record = {"step": step, "epoch": step / train_config.steps_per_epoch, **values,
                  "images_per_s": images_per_s}
        with log_path.open("a") as log:
            log.write(json.dumps(record) + "\n")
        for key in ("loss", "lr", "grad_norm"):
            board.add_scalar(f"train/{key}", values[key], step)

    def on_epoch(epoch, metrics):
        line = "  ".join(f"{k} {v:.4f}" for k, v in metrics.items() if k != "n_images")
        (bar.write if bar else print)(f"epoch {epoch}: val {line}")
        with log_path.open("a") as log:
            log.write(json.dumps({"epoch": epoch, "val": metrics}) + "\n")
        for key, value in metrics.items():
            board.add_scalar(f"val/{key}", value, epoch)

    started = time.perf_counter()
    result = train.fit(
        model_config, train_config, images, labels, out,
        batches=lambda start: random_batches(images, labels, train_config.batch_size, train_config.seed,
                                             start_step=start),
        val=(val_set.frames, val_set.labels) if val_set else None, initial_variables=initial,
        resume=resuming, meta={"data": args.data, "val_data": val_spec if val_set else None,
                               "pretrained": args.pretrained},
        stop_at_step=args.stop_at_step, on_step=on_step, on_epoch=on_epoch)
    if bar is not None:
        bar.close()
    board.close()
    summary = {"out": str(out), "steps": int(result.state.step), "best_val_miou": result.best_miou,
               "wall_s": round(time.perf_counter() - started, 1)}
    print(json.dumps(summary))
    return 0


def cmd_eval(args) -> int:
    """Evaluate a checkpoint on a dataset split at the labels' native resolution."""
    from fsjax import checkpoint, evaluate
    from fsjax.data.spec import load_dataset
    from fsjax.model import FreespaceNet

    model_config, variables, meta = checkpoint.load_for_inference(Path(args.checkpoint))
    dataset = load_dataset(args.data, args.split)
    from tqdm import tqdm
    metrics = evaluate.evaluate(FreespaceNet(model_config), variables, dataset.frames, dataset.labels,
                                batch_size=args.batch_size,
                                progress=None if args.json else (lambda it: tqdm(it, desc="eval", file=sys.stderr)))
    if args.json:
        print(json.dumps(metrics))
    else:
        for key, value in metrics.items():
            print(f"{key:>15}  {value:.4f}" if isinstance(value, float) else f"{key:>15}  {value}")
    return 0


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def _non_negative(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {value}")
    return value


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

    tr = commands.add_parser("train", help="train on a dataset (checkpoints, logs, validation)")
    tr.add_argument("--data", required=True, help="dataset spec: folder:PATH, camvid:PATH[?free=3,4]")
    tr.add_argument("--out", required=True, help="output folder: checkpoints, metrics.jsonl, tensorboard/")
    tr.add_argument("--val-data", help="validation dataset spec (default: --data)")
    tr.add_argument("--val-split", default="val", choices=("train", "val", "test"),
                    help="split of the validation spec (default val)")
    tr.add_argument("--epochs", type=_positive, default=1000, help="epochs E of the poly schedule (paper 1000)")
    tr.add_argument("--samples-per-epoch", type=_positive, default=200, help="frames per epoch (paper 200)")
    tr.add_argument("--batch-size", type=_positive, default=16, help="batch size (paper 16)")
    tr.add_argument("--lr", type=float, default=6e-4, help="initial learning rate (paper 0.0006)")
    tr.add_argument("--loss", choices=("bce", "softmax_ce"), default="bce", help="loss (paper: bce)")
    tr.add_argument("--pretrained", metavar="TFLITE", help="ImageNet MobileNetV2 .tflite for the backbone")
    tr.add_argument("--resume", action="store_true", help="continue the run in --out where it stopped")
    tr.add_argument("--seed", type=_non_negative, default=0, help="seed of init, batch order, augmentation")
    tr.add_argument("--no-augment", action="store_true", help="train without augmentation")
    tr.add_argument("--checkpoint-every", type=_non_negative, default=0,
                    help="save every N steps (default 0: every epoch)")
    tr.add_argument("--keep", type=_positive, default=3, help="recent checkpoints kept (default 3)")
    tr.add_argument("--eval-every", type=_non_negative, default=1, help="validate every N epochs (0: never)")
    tr.add_argument("--stop-at-step", type=_positive, help=argparse.SUPPRESS)
    _add_model_flags(tr)
    tr.set_defaults(run=cmd_train)

    ev = commands.add_parser("eval", help="metrics of a checkpoint on a dataset split")
    ev.add_argument("--checkpoint", required=True, help="a `fsjax train --out` folder")
    ev.add_argument("--data", required=True, help="dataset spec")
    ev.add_argument("--split", default="val", choices=("train", "val", "test"), help="split (default val)")
    ev.add_argument("--batch-size", type=_positive, default=8, help="frames per batch (default 8)")
    ev.add_argument("--json", action="store_true", help="print one JSON object")
    ev.set_defaults(run=cmd_eval)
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
